"""The inequalities behind the margins of ftcjax.stability (docs/stability.md 2-3), each checked
against the true quantity it bounds at random states (float64): derivatives by forward-mode
autodiff of the controller's own building blocks (numerics.vsig, quaternion), never by the formula
under test. Where the derivation claims equality the two agree to 1e-6 relative (they are the
same real number; float64 round-off through a few powers is ~1e-14); an inequality must hold with
a relative slack of 1e-12 for round-off."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftcjax import quaternion as quat
from ftcjax.numerics import sign_pm, vsig
from ftcjax.stability import terms as T

N = 200
RNG = np.random.default_rng(7)
A1 = RNG.uniform(0.68, 1.0, N)          # alpha1 over the admissible (2/3, 1]
A1[:4] = (0.9, 1.0, 0.7, 0.8)


def _rand_vec(n=3, scale=None):
    s = np.exp(RNG.uniform(-6, 2)) if scale is None else scale
    return jnp.asarray(RNG.standard_normal(n) * s)


def _rand_quat():
    q = RNG.standard_normal(4)
    return jnp.asarray(q / np.linalg.norm(q))


def _rel(a, b):
    return abs(float(a) - float(b)) / max(abs(float(b)), 1e-300)


def test_omega_d_rate_radial_part_is_exact():
    """[2.2] The part of d omega_e,d/dt driven by omega_e,d itself through dq_e/dt = (1/2) q_e (x)
    V(omega_e,d) (Eq. 37-39) has norm (1/2) a K_q^2 |q_e,w| ||q_e,v||^(2a-1) exactly, which the
    margin bounds by omega_d_rate_coef * ||q_e,v||^(2a-1) (|q_e,w| <= 1)."""
    for i in range(N):
        a, K_q = A1[i], float(np.exp(RNG.uniform(-1, 4)))
        q_e = _rand_quat()

        def omega_ed(q, K_q=K_q, a=a):
            return -K_q * sign_pm(q[0]) * vsig(q[1:], a)

        w = omega_ed(q_e)
        qdot = 0.5 * quat.mul(q_e, jnp.concatenate([jnp.zeros(1), w]))
        _, d = jax.jvp(omega_ed, (q_e,), (qdot,))
        nv = float(jnp.linalg.norm(q_e[1:]))
        bound = float(T.omega_d_rate_coef(K_q, a)) * nv ** (2 * a - 1)
        assert _rel(jnp.linalg.norm(d), bound * abs(float(q_e[0]))) < 1e-6   # the equality
        assert float(jnp.linalg.norm(d)) <= bound * (1 + 1e-12)              # |q_e,w| <= 1


def test_omega_d_rate_remaining_part_bound():
    """[2.2] The rest of d omega_e,d/dt (driven by omega_ef + omega_e) is bounded by
    (1/2) K_q ||q_e,v||^(a-1) ||omega_ef + omega_e||: the Jacobian of vsig has norm ||x||^(a-1)
    and q_w I + S(q_v) has singular values 1, 1, |q_w| (hypothesis H1's term)."""
    for i in range(N):
        a, K_q = A1[i], float(np.exp(RNG.uniform(-1, 4)))
        q_e, v = _rand_quat(), _rand_vec()

        def omega_ed(q, K_q=K_q, a=a):
            return -K_q * sign_pm(q[0]) * vsig(q[1:], a)

        qdot = 0.5 * quat.mul(q_e, jnp.concatenate([jnp.zeros(1), v]))
        _, d = jax.jvp(omega_ed, (q_e,), (qdot,))
        nv = float(jnp.linalg.norm(q_e[1:]))
        assert float(jnp.linalg.norm(d)) <= 0.5 * K_q * nv ** (a - 1) * float(jnp.linalg.norm(v)) * (1 + 1e-12)


@pytest.mark.parametrize("which", ["V_d", "U_vd K_V", "U_vd K_Vf"])
def test_radial_rate_terms_are_exact(which):
    """[3.2] d V_d/dt through the part -K_P vsig(P_e, a) of dP_e/dt, and [3.5] d/dt of
    K vsig(x, alpha2) through the part -K vsig(x, alpha2) of dx/dt (x = V_e, K = K_V; x = V_t - V_d,
    K = K_Vf): radial, so the Jacobian's radial eigenvalue p ||x||^(p-1) gives exactly
    coef * ||x||^(2p-1)."""
    for i in range(N):
        a = A1[i]
        K = float(np.exp(RNG.uniform(-2, 4)))
        x = _rand_vec()
        p = a if which == "V_d" else 2 - 1 / a
        coef = T.V_d_rate_coef(K, a) if which == "V_d" else T.U_vd_rate_coef(K, p)

        def f(y, K=K, p=p):
            return -K * vsig(y, p)

        _, d = jax.jvp(f, (x,), (f(x),))
        nx = float(jnp.linalg.norm(x))
        assert _rel(jnp.linalg.norm(d), float(coef) * nx ** (2 * p - 1)) < 1e-6


def test_R3d_rate_bound():
    """[3.5] R3d = -U/||U|| (Eq. 29): ||dR3d/dt|| <= ||dU/dt|| / ||U|| <= C_U ||dU/dt|| for any
    C_U >= 1/||U|| (Eq. 31 keeps ||U_v,d|| >= T_bar, the full envelope's C_U = 1/T_bar); and
    dR3d/dt is orthogonal to R3d."""
    for _ in range(N):
        U, dU = _rand_vec(scale=10.0), _rand_vec(scale=50.0)
        f = lambda u: -u / jnp.linalg.norm(u)  # noqa: E731
        R, dR = jax.jvp(f, (U,), (dU,))
        C_U = 1.0 / float(jnp.linalg.norm(U))
        assert float(jnp.linalg.norm(dR)) <= C_U * float(jnp.linalg.norm(dU)) * (1 + 1e-12)
        assert abs(float(jnp.dot(R, dR))) < 1e-12 * float(jnp.linalg.norm(dR)) + 1e-15


def test_thrust_axis_projection_bound():
    """[3.5] |(R_t e3)^T dR3d/dt| <= ||gamma_e|| ||dR3d/dt|| with gamma = R_t^T R3d,
    gamma_e = e3 - gamma (dR3d/dt is orthogonal to the unit vector R3d)."""
    e3 = jnp.asarray([0.0, 0.0, 1.0])
    for _ in range(N):
        R_t = quat.to_rotmat(_rand_quat())
        R3d = _rand_vec(scale=1.0)
        R3d = R3d / jnp.linalg.norm(R3d)
        dR = _rand_vec(scale=5.0)
        dR = dR - jnp.dot(dR, R3d) * R3d
        g_e = e3 - R_t.T @ R3d
        lhs = abs(float(jnp.dot(R_t @ e3, dR)))
        assert lhs <= float(jnp.linalg.norm(g_e)) * float(jnp.linalg.norm(dR)) * (1 + 1e-12) + 1e-15


def test_K_gamma1_decay_bound():
    """[3.5] For a unit gamma with gamma_3 >= 0 (hypothesis H5):
    |g1|^(1+a3) + |g2|^(1+a3) >= 2^(-(1+a3)/2) ||e3 - gamma||^(1+a3) (Lemma 2)."""
    for i in range(N):
        a3 = float((3 * A1[i] - 2) / (2 * A1[i] - 1))
        g = RNG.standard_normal(3)
        g[2] = abs(g[2])
        g /= np.linalg.norm(g)
        lhs = abs(g[0]) ** (1 + a3) + abs(g[1]) ** (1 + a3)
        rhs = float(T.K_gamma1_factor(a3)) * np.linalg.norm(np.array([0, 0, 1.0]) - g) ** (1 + a3)
        assert lhs >= rhs * (1 - 1e-12)


def test_holder_constant_c_n():
    """[2.3] ||sig(xi, 2a-1)||_2 <= c_n (sum |xi_i|^(1+a))^((2a-1)/(1+a)), with equality when every
    |xi_i| is the same (c_n = 3^(1/2 - (2a-1)/(1+a)): 1.0906 at a = 0.9, 1 at a = 1)."""
    assert abs(float(T.c_n(0.9)) - 3 ** (0.5 - 0.8 / 1.9)) < 1e-15 and float(T.c_n(1.0)) == 1.0
    for i in range(N):
        a = A1[i]
        xi = np.asarray(_rand_vec())
        lhs = np.linalg.norm(np.abs(xi) ** (2 * a - 1))
        Xi = np.sum(np.abs(xi) ** (1 + a)) ** (1 / (1 + a))
        cn = float(T.c_n(a))
        assert lhs <= cn * Xi ** (2 * a - 1) * (1 + 1e-12)
        eq = np.full(3, abs(xi[0])) * np.sign(RNG.standard_normal(3))
        Xe = np.sum(np.abs(eq) ** (1 + a)) ** (1 / (1 + a))
        assert _rel(np.linalg.norm(np.abs(eq) ** (2 * a - 1)), cn * Xe ** (2 * a - 1)) < 1e-6


def test_young_split_and_its_equality_point():
    """Lemma 1 as the margins use it: k X^c Y^d <= k c/s w X^s + k d/s w^(-c/d) Y^s (s = c + d),
    with equality at w = (Y/X)^d."""
    for i in range(N):
        a = A1[i]
        c, d = RNG.choice([(1.0, a), (2 * a - 1, 2 - a), (2 - a, 2 * a - 1), (3 * a - 2, 3 - 2 * a)])
        s = c + d
        X, Y, k = np.exp(RNG.uniform(-3, 3, 3))
        w = np.exp(RNG.uniform(-5, 5))
        assert k * X ** c * Y ** d <= k * c / s * w * X ** s + k * d / s * w ** (-c / d) * Y ** s * (1 + 1e-12)
        w = (Y / X) ** d
        assert _rel(k * c / s * w * X ** s + k * d / s * w ** (-c / d) * Y ** s, k * X ** c * Y ** d) < 1e-6


def test_saturating_weight_uses_up_the_f_chi_term():
    """[2.4] gamma_xi,2: Lemma 1 on |xi| |U|^a / K_f (c = 1, d = a) with the forced weight leaves
    exactly the |U|^(1+a) of f_chi (coefficient 1) and gamma_xi,2 on |xi|^(1+a)."""
    for a, K_f in ((0.9, 0.1), (1.0, 0.3), (0.7, 2.0)):
        w = (a / ((1 + a) * K_f)) ** a
        assert abs(a / ((1 + a) * K_f) * w ** (-1 / a) - 1.0) < 1e-12
        assert abs(w / ((1 + a) * K_f) - float(T.sat_gamma(a, K_f))) < 1e-12
