"""The true plant: rigid body (Eq. 1, 8), X-quadrotor allocation (Eq. 9, 11), channel input
saturation (Eq. 10) and first-order motor lag (Eq. 68), plus the nominal model the controller
assumes (Eq. 12-14).

Frames (docs/readings.md, Frames): earth z down, body FRD (z down), thrust along -z_b. Motor 1
front-right, 2 front-left, 3 rear-left, 4 rear-right (inferred from A_a).
"""

from __future__ import annotations

import jax.numpy as jnp

from . import quaternion as quat
from .disturbances import disturbance_wrench_b
from .faults import effective_throttles
from .params import DisturbanceParams, PlantParams
from .types import PlantState

__all__ = ["A_a", "channels_to_motors", "motors_to_channels", "saturate", "plant_wrench_b",
           "plant_derivative", "hover_state"]


def A_a(dtype=None):
    """Allocation matrix of Eq. (11): (u_t, u_phi, u_theta, u_psi) = A_a (u_1 .. u_4)."""
    return jnp.array([[1.0, 1.0, 1.0, 1.0],
                      [-1.0, 1.0, 1.0, -1.0],
                      [1.0, 1.0, -1.0, -1.0],
                      [1.0, -1.0, 1.0, -1.0]], dtype=dtype)


def channels_to_motors(u_ch):
    """Motor throttles from channel inputs: A_a^-1 = A_a^T / 4 exactly (Eq. 11; exact, docs/readings.md, Allocation).
    Written out (A_a's entries are +-1): a 4 x 4 product per sample would be a library call."""
    t, p, q, r = u_ch[..., 0], u_ch[..., 1], u_ch[..., 2], u_ch[..., 3]
    return 0.25 * jnp.stack([t - p + q + r, t + p + q - r, t + p - q + r, t - p - q - r], -1)


def motors_to_channels(u_m):
    """Channel inputs from motor throttles, A_a u (Eq. 9), written out like ``channels_to_motors``."""
    a, b, c, d = u_m[..., 0], u_m[..., 1], u_m[..., 2], u_m[..., 3]
    return jnp.stack([a + b + c + d, -a + b + c - d, a + b - c - d, a - b + c - d], -1)


def saturate(u_c, u_min, u_max):
    """Channel input saturation (Eq. 10): clip each of (u_t, u_phi, u_theta, u_psi)."""
    return jnp.clip(u_c, u_min, u_max)


def plant_wrench_b(u_ch_actual, plant: PlantParams):
    """(T, M) of Eq. (9) with A_p of Eq. (11): thrust T = kf u_t (N), moments (N m) in the body frame."""
    T = plant.kf * u_ch_actual[0]
    M = jnp.stack([plant.kf * plant.l1 * u_ch_actual[1], plant.kf * plant.l2 * u_ch_actual[2],
                   plant.kq * u_ch_actual[3]])
    return T, M


def plant_derivative(t, x: PlantState, u_sat, plant: PlantParams, dist: DisturbanceParams,
                     com_model: str = "literal", motor_clip: bool = False, wind=None, faults=None) -> PlantState:
    """Time derivative of the true plant state (Eq. 1, 6, 8, 9, 64-68).

    Args:
      t: time, s.
      x: plant state.
      u_sat: (4,) saturated channel inputs (Eq. 10), held over the step.
      plant, dist: true plant and disturbance parameters.
      com_model: CoM-offset model of ``disturbances.com_moment_b``.
      motor_clip: clip motor commands to [0, 1] (not in the paper; off by default).
      wind: (3,) earth-frame wind at t, if the caller has evaluated it (the closed loop does so
        once per distinct RK4 stage time); else ``disturbances.wind_velocity(t, dist)``.
      faults: ``faults.FaultParams`` (motor loss of effectiveness) or None (healthy).
    Returns:
      PlantState of derivatives.
    """
    u_cmd_m = channels_to_motors(u_sat)
    if motor_clip:
        u_cmd_m = jnp.clip(u_cmd_m, 0.0, 1.0)
    du_a = (u_cmd_m - x.u_a) / plant.Tr                                   # Eq. (68)
    u_ch = motors_to_channels(effective_throttles(faults, t, x.u_a))
    T, M = plant_wrench_b(u_ch, plant)                                    # Eq. (9), (11)
    dF_e, dM_e = disturbance_wrench_b(t, x.vel_w, x.quat, u_ch, plant, dist, com_model, wind)  # (64)
    F_b = jnp.stack([jnp.zeros_like(T), jnp.zeros_like(T), -T]) + dF_e     # Eq. (8)
    e3g = jnp.stack([jnp.zeros_like(plant.g), jnp.zeros_like(plant.g), plant.g])
    dV = e3g + quat.rotate(x.quat, F_b) / plant.m                          # Eq. (1)
    w = x.omega_b
    dw = (M + dM_e - jnp.cross(w, plant.J * w)) / plant.J                  # Eq. (1), J diagonal (2)
    dq = quat.kinematics(x.quat, w)                                        # Eq. (6)
    return PlantState(pos_w=x.vel_w, vel_w=dV, quat=dq, omega_b=dw, u_a=du_a)


def hover_state(plant: PlantParams, pos_w=None):
    """Level, at rest, motors at the true hover throttle m g / (4 kf) (docs/readings.md, unspecified initial states)."""
    dtype = jnp.asarray(plant.m).dtype
    p = jnp.zeros(3, dtype) if pos_w is None else jnp.asarray(pos_w, dtype)
    return PlantState(pos_w=p, vel_w=jnp.zeros(3, dtype), quat=quat.identity(dtype),
                      omega_b=jnp.zeros(3, dtype),
                      u_a=jnp.full((4,), 0.25, dtype) * plant.hover_throttle)
