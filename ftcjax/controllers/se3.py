"""Geometric tracking control on SE(3) (Lee, Leok & McClamroch, CDC 2010), the controller
DiffTune tunes, in the same harness: the plant's saturation (Eq. 10) and motor lag act after it.

Lee et al. use the plant's own frames (earth z down, thrust along -b3), so their law applies as
printed, written per unit mass and per unit inertia (the controller is told k_t0, K_omega0 and
the nominal inertia J0, never the plant's values):

    A    = -k_x e_x - k_v e_v - g e3 + a_d                         (e_x = p - p_d, e_v = v - v_d)
    b3_d = -A / |A|,  b1_d from the heading,  R_d = [b2_d x b3_d, b2_d, b3_d]
    f/m  = -A . R e3                                                ->  u_t = (f/m) / k_t0
    e_R  = 1/2 vee(R_d^T R - R^T R_d),  e_W = W - R^T R_d W_d
    dW   = -k_R e_R - k_W e_W + J0^-1 (W x J0 W) - (hat(W) R^T R_d W_d - R^T R_d dW_d)
                                                                    ->  u_M = dW / K_omega0

Desired rate and its derivative (``desired_attitude``): exact derivatives of R_d along the
flight, as Lee et al. (and Mellinger & Kumar's differential flatness) compute them, never a
difference of a measured signal. R_d is a function of A and the heading, so

    W_d  = vee(R_d^T dR_d),  dW_d = vee(R_d^T d2R_d)   (skew part; the symmetric hat(W_d)^2 drops)

with dR_d and d2R_d the first two derivatives of R_d(A + dA s + d2A s^2/2, psi + r s) at s = 0
(two nested forward-mode derivatives: the chain rule through b3_d, b2_d, b1_d done by JAX), and
A's derivatives from the reference's flat outputs and the measured velocity error:

    dA   = -k_x e_v + j_d          (the -k_v e_a term of the exact derivative dropped)
    d2A  = s_d                     (the -k_x e_a - k_v de_a terms dropped)

The acceleration error e_a is not measured. The nominal model's estimate of it (Eq. 12 with
Delta F = 0 and the commanded thrust) carries every unmodelled force as a bias, the wind's drag
and the 10 % thrust-coefficient error included, and that bias turns into a steady false desired
rate. With the model's e_a in dA and d2A, 3.1 % of 256 disturbed Case 2 flights miss the final
0.5 m tolerance (0 % without it; mean RMSE 0.259 against 0.248 m, float64, dt 2 ms). The law
needs the reference's jerk j_d and snap s_d (``RefSample``; exact for every built-in and user
reference), and the yaw rate r = omega_3d (the yaw acceleration is taken as zero). It needs no
measured acceleration and no difference of a measured signal: velocity noise reaches W_d through
k_x alone, so the law keeps working under motion-capture noise. This replaced one-step
differences of R_d, which amplified 2 cm/s of velocity noise into saturating moments (10 % of
those flights succeeded at ``ScenarioRanges.sensing(noise=1)``; now 100 %) and jumped the
desired rate at the first step of a flight that starts moving.

Default gains: Lee et al.'s k_x = 16 m, k_v = 5.6 m, k_R = 8.81, k_W = 2.54 (their m = 4.34 kg,
J_yy = 0.0845 kg m^2) divided by their mass and pitch inertia, which fixes the closed-loop
error dynamics they designed: k_x = 16 s^-2, k_v = 5.6 s^-1, k_R = 104 s^-2, k_W = 30 s^-1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import quaternion as quat
from ..numerics import safe_norm
from ..params import as_float
from ..types import pytree
from .cascade import GainsIO, initial_yaw
from .registry import ControllerSpec, register_controller

__all__ = ["SE3Gains", "SE3State", "se3_init", "se3_step", "desired_rotation", "desired_attitude", "upward",
           "force_derivatives", "gyroscopic", "vee"]


@pytree
class SE3Gains(GainsIO):
    """k_x, k_v (per unit mass), k_R, k_W (per unit inertia) of Lee et al. (2010);
    b3_min: the smallest vertical component of -A allowed, as a fraction of g (never ask for
    downward thrust)."""

    k_x: jax.Array
    k_v: jax.Array
    k_R: jax.Array
    k_W: jax.Array
    k_R_yaw: jax.Array
    k_W_yaw: jax.Array
    b3_min: jax.Array

    TUNABLE = ("k_x", "k_v", "k_R", "k_W", "k_R_yaw", "k_W_yaw")

    @classmethod
    def default(cls, dtype=None):
        f = lambda v: as_float(v, dtype)  # noqa: E731
        return cls(k_x=f(16.0), k_v=f(5.6), k_R=f(8.81 / 0.0845), k_W=f(2.54 / 0.0845),
                   k_R_yaw=f(8.81 / 0.1377), k_W_yaw=f(2.54 / 0.1377), b3_min=f(0.1))


@pytree
class SE3State:
    """The desired heading psi_d, integrated from the reference's yaw rate."""

    psi_d: jax.Array


def vee(S):
    """(3,) vector of a skew-symmetric 3x3 matrix."""
    return jnp.stack([S[2, 1], S[0, 2], S[1, 0]])


def upward(A, b3_min, g):
    """A with its vertical component capped at -b3_min g: -A, the thrust, never points down."""
    return A.at[2].set(jnp.minimum(A[2], -b3_min * g))


def desired_rotation(A, psi, b3_min, g):
    """R_d of Lee et al. from the force direction -A and the heading psi."""
    dtype = A.dtype
    A = upward(A, b3_min, g)
    b3 = -A / safe_norm(A)
    b1c = jnp.stack([jnp.cos(psi), jnp.sin(psi), jnp.zeros((), dtype)])
    c = jnp.cross(b3, b1c)
    b2 = c / safe_norm(c)                                      # b3 never horizontal: c != 0
    b1 = jnp.cross(b2, b3)
    return jnp.stack([b1, b2, b3], -1), A


def desired_attitude(A, dA, d2A, psi, psi_rate, b3_min, g):
    """(R_d, W_d, dW_d): R_d and the body-frame desired rate and its derivative, from A and its
    first two time derivatives and the heading and its rate (exact: two nested jvp's of
    ``desired_rotation`` along the second-order path of its inputs)."""
    one = jnp.ones((), A.dtype)

    def rot(s):
        return desired_rotation(A + s * dA + (0.5 * s * s) * d2A, psi + s * psi_rate, b3_min, g)[0]

    def rot_rate(s):
        return jax.jvp(rot, (s,), (one,))

    (R_d, dR), (_, d2R) = jax.jvp(rot_rate, (0.0 * one,), (one,))
    W_d = vee(R_d.T @ dR)
    M = R_d.T @ d2R
    dW_d = vee(0.5 * (M - M.T))
    return R_d, W_d, dW_d


def _force(g, info, x, ref):
    """A of Lee et al. per unit mass (earth frame)."""
    e3 = jnp.array([0.0, 0.0, 1.0], x.vel_w.dtype)
    return -g.k_x * (x.pos_w - ref.pos) - g.k_v * (x.vel_w - ref.vel) - info.g * e3 + ref.acc


def force_derivatives(g, x, ref):
    """(dA, d2A): A's first two derivatives from the flat outputs and the measured velocity
    error (module docstring: the unmeasured acceleration error is taken as zero)."""
    return -g.k_x * (x.vel_w - ref.vel) + ref.jerk, ref.snap


def gyroscopic(J0, W):
    """J0^-1 (W x J0 W) for the diagonal nominal inertia J0 (Eq. 8's term, the controller's
    model of it): what Lee et al.'s moment adds to cancel the plant's -J^-1 (W x J W)."""
    return jnp.cross(W, J0 * W) / J0


def se3_init(cfg, gains: SE3Gains, info, x0, ref0) -> SE3State:
    return SE3State(psi_d=initial_yaw(x0.quat))


def se3_step(cfg, g: SE3Gains, info, s: SE3State, x, ref, t):
    dtype = x.vel_w.dtype
    e3 = jnp.array([0.0, 0.0, 1.0], dtype)
    R = quat.to_rotmat(x.quat)
    A_raw = _force(g, info, x, ref)
    dA, d2A = force_derivatives(g, x, ref)
    R_d, W_d, dW_d = desired_attitude(A_raw, dA, d2A, s.psi_d, ref.yaw_rate, g.b3_min, info.g)
    A = upward(A_raw, g.b3_min, info.g)
    u_t = -jnp.dot(A, R[:, 2]) / info.kt0

    RtRd = R.T @ R_d
    e_R = 0.5 * vee(R_d.T @ R - R.T @ R_d)
    W = x.omega_b
    e_W = W - RtRd @ W_d
    kR = jnp.stack([g.k_R, g.k_R, g.k_R_yaw])
    kW = jnp.stack([g.k_W, g.k_W, g.k_W_yaw])
    dW = -kR * e_R - kW * e_W + gyroscopic(info.J0, W) - (jnp.cross(W, RtRd @ W_d) - RtRd @ dW_d)
    u = jnp.concatenate([u_t[None], dW / info.K_omega0])

    nxt = SE3State(psi_d=s.psi_d + cfg.dt * ref.yaw_rate)
    diag = {"R_d": R_d, "omega_d": W_d, "domega_d": dW_d, "e_R": e_R, "a_cmd": A + info.g * e3}
    return u, nxt, diag


register_controller(
    ControllerSpec(
        "se3",
        se3_init,
        se3_step,
        SE3Gains,
        tunable=SE3Gains.TUNABLE,
        description="geometric tracking on SE(3) (Lee, Leok & McClamroch 2010)",
    )
)
