"""Quaternion functions against scipy.spatial.transform.Rotation (scalar-last, Hamilton)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ftcjax import quaternion as Q

N = 1000
TOL = 1e-12  # float64 round-off of a few products of unit-norm numbers: ~1e-15; 1e-12 is safe


def _rand(seed):
    r = Rotation.random(N, random_state=seed)
    xyzw = r.as_quat()
    return r, jnp.asarray(np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1))


def _wxyz(r):
    xyzw = r.as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1)


def _same_rotation(q1, q2):
    # q and -q are the same rotation
    d = np.minimum(np.abs(np.asarray(q1) - q2).max(-1), np.abs(np.asarray(q1) + q2).max(-1))
    assert d.max() < TOL, d.max()


def test_rotmat_matches_scipy():
    r, q = _rand(0)
    np.testing.assert_allclose(Q.to_rotmat(q), r.as_matrix(), atol=TOL)


def test_rotmat_is_eq3():
    _, q = _rand(1)
    S = np.asarray(Q.skew(q[:, 1:]))
    R = np.eye(3) + 2 * np.asarray(q)[:, :1, None] * S + 2 * S @ S            # Eq. (3)
    np.testing.assert_allclose(Q.to_rotmat(q), R, atol=TOL)


def test_product_matches_scipy_and_composes():
    r1, q1 = _rand(2)
    r2, q2 = _rand(3)
    _same_rotation(Q.mul(q1, q2), _wxyz(r1 * r2))
    # R(q1) R(q2) = R(q1 (x) q2) (Eq. 3-4)
    np.testing.assert_allclose(Q.to_rotmat(Q.mul(q1, q2)), Q.to_rotmat(q1) @ Q.to_rotmat(q2), atol=TOL)


def test_inverse_and_conjugate():
    r, q = _rand(4)
    _same_rotation(Q.inverse(q), _wxyz(r.inv()))
    np.testing.assert_allclose(Q.mul(Q.conj(q), q), np.tile([1.0, 0, 0, 0], (N, 1)), atol=TOL)
    q2 = 3.0 * q
    np.testing.assert_allclose(Q.mul(Q.inverse(q2), q2), np.tile([1.0, 0, 0, 0], (N, 1)), atol=TOL)


def test_rotate_vector_eq5():
    r, q = _rand(5)
    v = np.random.default_rng(0).normal(size=(N, 3))
    np.testing.assert_allclose(Q.rotate(q, v), r.apply(v), atol=TOL)
    np.testing.assert_allclose(Q.rotate_inv(q, v), r.inv().apply(v), atol=TOL)
    # Eq. (5): V(R l) = q (x) V(l) (x) q^-1
    lifted = Q.mul(Q.mul(q, Q.lift(v)), Q.conj(q))
    np.testing.assert_allclose(lifted[:, 1:], r.apply(v), atol=TOL)
    np.testing.assert_allclose(lifted[:, 0], 0.0, atol=TOL)


def test_from_euler_zyx_matches_scipy():
    rng = np.random.default_rng(6)
    e = np.stack([rng.uniform(-np.pi, np.pi, N), rng.uniform(-1.5, 1.5, N), rng.uniform(-np.pi, np.pi, N)], -1)
    q = Q.from_euler(jnp.asarray(e))
    r = Rotation.from_euler("ZYX", e[:, ::-1])  # intrinsic yaw, pitch, roll
    _same_rotation(q, _wxyz(r))
    np.testing.assert_allclose(Q.to_euler(q), e, atol=1e-9)  # arcsin near |pitch| = 1.5 amplifies


def test_from_euler_paper_is_yzx():
    rng = np.random.default_rng(7)
    e = rng.uniform(-np.pi, np.pi, (N, 3))
    q = Q.from_euler(jnp.asarray(e), convention="paper")
    # Eq. (7) as printed equals R = Ry(theta) Rz(psi) Rx(phi) (docs/readings.md, Euler angles)
    r = Rotation.from_euler("YZX", np.stack([e[:, 1], e[:, 2], e[:, 0]], -1))
    _same_rotation(q, _wxyz(r))
    with pytest.raises(ValueError, match="convention"):
        Q.from_euler(jnp.zeros(3), convention="xyz")


def test_kinematics_matches_exponential_map():
    # q(t) = q0 (x) exp(omega t / 2) for constant body rate; central difference of scipy's exact
    # rotation with h = 1e-5 has truncation error ~h^2 |omega|^3 ~ 1e-9.
    r0, q0 = _rand(8)
    w = np.random.default_rng(9).normal(size=(N, 3))
    h = 1e-5
    qp = _wxyz(r0 * Rotation.from_rotvec(w * h))
    qm = _wxyz(r0 * Rotation.from_rotvec(-w * h))
    sgn = np.sign(np.sum(qp * np.asarray(q0), -1, keepdims=True))
    sgm = np.sign(np.sum(qm * np.asarray(q0), -1, keepdims=True))
    fd = (qp * sgn - qm * sgm) / (2 * h)
    np.testing.assert_allclose(Q.kinematics(q0, jnp.asarray(w)), fd, atol=1e-8)


def test_normalize_unit_norm():
    q = jnp.asarray(np.random.default_rng(10).normal(size=(N, 4)))
    np.testing.assert_allclose(jnp.linalg.norm(Q.normalize(q), axis=-1), 1.0, atol=1e-15)


# -- the rotation's derivative rule (custom JVP, recomputed in reverse mode) ----------------------

def _rodrigues(q, l, s):
    """The rotation written out with neither jnp.cross nor a custom derivative rule:
    l + s 2w (v x l) + 2 v x (v x l); its autodiff is the reference for the hand-written tangent."""
    w, v = q[..., :1], q[..., 1:]
    c1 = jnp.stack([v[..., 1] * l[..., 2] - v[..., 2] * l[..., 1], v[..., 2] * l[..., 0] - v[..., 0] * l[..., 2],
                    v[..., 0] * l[..., 1] - v[..., 1] * l[..., 0]], -1)
    vv, vl = jnp.sum(v * v, -1, keepdims=True), jnp.sum(v * l, -1, keepdims=True)
    return l + s * 2.0 * w * c1 + 2.0 * (v * vl - l * vv)


@pytest.mark.parametrize("name, s", [("rotate", 1.0), ("rotate_inv", -1.0)])
def test_rotation_derivatives_equal_autodiff_and_finite_differences(name, s):
    """Forward and reverse mode of the hand-written rule equal the autodiff of the plain formula
    (float64 round-off of ~10 products of O(1) numbers: 1e-13) and central differences (step 1e-6,
    truncation ~1e-12 times the third derivative, O(1) here: 1e-8). q is deliberately not unit:
    inside an RK4 stage it is not, and the rule is exact for any q."""
    rng = np.random.default_rng(3)
    q = jnp.asarray(rng.normal(size=(6, 4)))
    l = jnp.asarray(rng.normal(size=(6, 3)))
    dq, dl = jnp.asarray(rng.normal(size=(6, 4))), jnp.asarray(rng.normal(size=(6, 3)))
    ct = jnp.asarray(rng.normal(size=(6, 3)))
    f = getattr(Q, name)
    ref = lambda q, l: _rodrigues(q, l, s)  # noqa: E731
    np.testing.assert_allclose(f(q, l), ref(q, l), atol=1e-13)
    np.testing.assert_allclose(jax.jvp(f, (q, l), (dq, dl))[1], jax.jvp(ref, (q, l), (dq, dl))[1], atol=1e-13)
    for got, want in zip(jax.vjp(f, q, l)[1](ct), jax.vjp(ref, q, l)[1](ct), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-13)
    h = 1e-6
    fd = (f(q + h * dq, l + h * dl) - f(q - h * dq, l - h * dl)) / (2 * h)
    np.testing.assert_allclose(jax.jvp(f, (q, l), (dq, dl))[1], fd, atol=1e-8)
    # second derivatives go through the rule's own tangent
    hq = jax.hessian(lambda q: jnp.sum(ct[0] * f(q, l[0])))(q[0])
    np.testing.assert_allclose(hq, jax.hessian(lambda q: jnp.sum(ct[0] * ref(q, l[0])))(q[0]), atol=1e-13)
    # one vector rotated by many quaternions (its cotangents summed) and vmap
    many = lambda g, l: jnp.sum(g(q, jnp.broadcast_to(l, q[..., 1:].shape)) ** 2)  # noqa: E731
    np.testing.assert_allclose(jax.grad(lambda l: many(f, l))(l[0]), jax.grad(lambda l: many(ref, l))(l[0]),
                               atol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.jacrev(f))(q, l), jax.vmap(jax.jacfwd(f))(q, l), atol=1e-13)


def test_rotate_inv_undoes_rotate_and_matches_scipy():
    r, q = _rand(7)
    l = np.random.default_rng(7).normal(size=(N, 3))
    np.testing.assert_allclose(Q.rotate(q, l), r.apply(l), atol=TOL)
    np.testing.assert_allclose(Q.rotate_inv(q, l), r.inv().apply(l), atol=TOL)
    np.testing.assert_allclose(Q.rotate_inv(q, Q.rotate(q, l)), l, atol=TOL)


def test_kinematics_is_half_the_product_with_the_lifted_rate():
    """Eq. (6), against scipy's quaternion product (scalar-last) of q and (0, omega)."""
    r, q = _rand(8)
    om = np.random.default_rng(8).normal(size=(N, 3))
    want = 0.5 * _wxyz(r * Rotation.from_quat(np.concatenate([om, np.zeros((N, 1))], -1), scalar_first=False))
    # scipy normalises what it is given: undo that for the non-unit (0, omega)
    want = want * np.linalg.norm(om, axis=-1, keepdims=True)
    np.testing.assert_allclose(Q.kinematics(q, om), want, atol=1e-12)
