"""Geometric tracking control on SE(3) (Lee, Leok & McClamroch, CDC 2010), the controller
DiffTune tunes, in the same harness: the plant's saturation (Eq. 10) and motor lag act after it.

Lee et al. use the plant's own frames (earth z down, thrust along -b3), so their law applies as
printed, written per unit mass and per unit inertia (the controller knows only k_t0 and K_omega0):

    A    = -k_x e_x - k_v e_v - g e3 + a_d                         (e_x = p - p_d, e_v = v - v_d)
    b3_d = -A / |A|,  b1_d from the heading,  R_d = [b2_d x b3_d, b2_d, b3_d]
    f/m  = -A . R e3                                                ->  u_t = (f/m) / k_t0
    e_R  = 1/2 vee(R_d^T R - R^T R_d),  e_W = W - R^T R_d W_d
    dW   = -k_R e_R - k_W e_W - (hat(W) R^T R_d W_d - R^T R_d dW_d)  ->  u_M = dW / K_omega0

The gyroscopic term W x J W needs the inertia ratios, which the controller is not told; it is
left out (it is second order in the rates). W_d and dW_d come from finite differences of R_d
(the paper's exact expressions need the derivative of A, i.e. of the measured acceleration).

Default gains: Lee et al.'s k_x = 16 m, k_v = 5.6 m, k_R = 8.81, k_W = 2.54 (their m = 4.34 kg,
J_yy = 0.0845 kg m^2) divided by their mass and pitch inertia, which fixes the closed-loop
error dynamics they designed: k_x = 16 s^-2, k_v = 5.6 s^-1, k_R = 104 s^-2, k_W = 30 s^-1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import quaternion as quat
from .registry import ControllerSpec, register_controller
from ..numerics import safe_norm
from ..params import _arr
from ..types import pytree
from .cascade import GainsIO, initial_yaw

__all__ = ["SE3Gains", "SE3State", "se3_init", "se3_step", "desired_rotation", "vee"]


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
        f = lambda v: _arr(v, dtype)  # noqa: E731
        return cls(k_x=f(16.0), k_v=f(5.6), k_R=f(8.81 / 0.0845), k_W=f(2.54 / 0.0845),
                   k_R_yaw=f(8.81 / 0.1377), k_W_yaw=f(2.54 / 0.1377), b3_min=f(0.1))


@pytree
class SE3State:
    """Heading, the last desired rotation and desired body rate (for the finite differences)."""

    psi_d: jax.Array
    R_d: jax.Array
    W_d: jax.Array


def vee(S):
    """(3,) vector of a skew-symmetric 3x3 matrix."""
    return jnp.stack([S[2, 1], S[0, 2], S[1, 0]])


def desired_rotation(A, psi, b3_min, g):
    """R_d of Lee et al. from the force direction -A and the heading psi."""
    dtype = A.dtype
    A = A.at[2].set(jnp.minimum(A[2], -b3_min * g))            # keep -A pointing up
    b3 = -A / safe_norm(A)
    b1c = jnp.stack([jnp.cos(psi), jnp.sin(psi), jnp.zeros((), dtype)])
    c = jnp.cross(b3, b1c)
    b2 = c / safe_norm(c)                                      # b3 never horizontal: c != 0
    b1 = jnp.cross(b2, b3)
    return jnp.stack([b1, b2, b3], -1), A


def _force(g, info, x, ref):
    """A of Lee et al. per unit mass (earth frame)."""
    e3 = jnp.array([0.0, 0.0, 1.0], x.vel_w.dtype)
    return -g.k_x * (x.pos_w - ref.pos) - g.k_v * (x.vel_w - ref.vel) - info.g * e3 + ref.acc


def se3_init(cfg, gains: SE3Gains, info, x0, ref0) -> SE3State:
    psi = initial_yaw(x0.quat)
    A = _force(gains, info, x0, ref0)
    R_d, _ = desired_rotation(A, psi, gains.b3_min, info.g)
    return SE3State(psi_d=psi, R_d=R_d, W_d=jnp.zeros_like(x0.omega_b))


def se3_step(cfg, g: SE3Gains, info, s: SE3State, x, ref, t):
    dt = cfg.dt
    dtype = x.vel_w.dtype
    e3 = jnp.array([0.0, 0.0, 1.0], dtype)
    A = _force(g, info, x, ref)
    R_d, A = desired_rotation(A, s.psi_d, g.b3_min, info.g)
    R = quat.to_rotmat(x.quat)
    f_m = -jnp.dot(A, R[:, 2])
    u_t = f_m / info.kt0

    # Desired body rate and its derivative by finite differences of R_d.
    D = s.R_d.T @ R_d
    W_d = vee(D - D.T) / (2.0 * dt)
    dW_d = (W_d - s.W_d) / dt
    RtRd = R.T @ R_d
    e_R = 0.5 * vee(R_d.T @ R - R.T @ R_d)
    W = x.omega_b
    e_W = W - RtRd @ W_d
    kR = jnp.stack([g.k_R, g.k_R, g.k_R_yaw])
    kW = jnp.stack([g.k_W, g.k_W, g.k_W_yaw])
    dW = -kR * e_R - kW * e_W - (jnp.cross(W, RtRd @ W_d) - RtRd @ dW_d)
    u = jnp.concatenate([u_t[None], dW / info.K_omega0])

    nxt = SE3State(psi_d=s.psi_d + dt * ref.yaw_rate, R_d=R_d, W_d=W_d)
    diag = {"R_d": R_d, "omega_d": W_d, "e_R": e_R, "a_cmd": A + info.g * e3}
    return u, nxt, diag


register_controller(ControllerSpec("se3", se3_init, se3_step, SE3Gains, default_gains=SE3Gains.default,
                                   tunable=SE3Gains.TUNABLE, description="geometric tracking on SE(3) (Lee, Leok & McClamroch 2010)"))
