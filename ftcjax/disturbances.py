"""External disturbances of Section V (Eq. 64-67) and a sinusoidal gust.

Both enter Eq. (8) in the **body** frame: ``Delta_F_e`` as a force (N) added to the thrust
force, ``Delta_M_e`` as a moment (N m) added to the actuator moments.

* Wind (Eq. 65): earth-frame wind ``V_w(t)``, a step to ``wind_w`` after ``t_wind`` plus an optional
  sinusoidal gust ``gust_amp * sin(gust_freq t + gust_phase)`` (active after onset too).
* Drag (Eq. 66): body-frame quadratic drag on the air-relative velocity
  ``v_b = R^T (V - V_w)``: ``Delta_F_w,i = -0.5 rho A_b,i v_b,i |v_b,i|`` (a force, body frame).
* Centre-of-mass offset (Eq. 67), a moment in the body frame, ``Delta F_M = 0``:
  ``"literal"`` (default, docs/readings.md, CoM offset): the printed matrix, ``[kf P_Cy u_phi, kf P_Cx u_theta, 0]``
  with the actual (lagged) channel throttles ``A_a u_a``;
  ``"physical"``: the moment of the thrust about the shifted CoM, ``P_C x (0, 0, T) =
  [kf P_Cy u_t, -kf P_Cx u_t, 0]``.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import quaternion as quat
from .numerics import sum_last
from .params import DisturbanceParams, PlantParams
from .turbulence import turbulence_signal

__all__ = [
    "wind_velocity",
    "steady_gust_wind",
    "turbulence_wind",
    "drag_force_b",
    "com_moment_b",
    "disturbance_wrench_b",
    "COM_MODELS",
]

COM_MODELS = ("literal", "physical", "none")


def wind_velocity(t, dist: DisturbanceParams):
    """Earth-frame wind velocity at time t (Eq. 65, step at ``t_wind``, plus the gust after onset,
    plus Dryden turbulence at all times when ``dist.turb_amp`` has n > 0 rows). (3,)"""
    w = steady_gust_wind(t, dist)
    if dist.turb_amp.shape[-2] > 0:  # static: shape, not value
        w = w + turbulence_wind(t, dist)
    return w


def steady_gust_wind(t, dist: DisturbanceParams):
    """The wind without turbulence: the step of Eq. (65) and the sinusoidal gust, after onset. (3,)"""
    on = (t > dist.t_wind).astype(dist.wind_w.dtype)
    gust = dist.gust_amp * jnp.sin(dist.gust_freq * t + dist.gust_phase)
    return on * (dist.wind_w + gust)


def turbulence_wind(t, dist: DisturbanceParams):
    """The Dryden turbulence part of the wind, earth frame (3,): the wind-axes signal rotated by
    ``turb_dir`` (written out: a 3 x 3 product per sample would be a library call on the CPU)."""
    v = turbulence_signal(t, dist.turb_amp, dist.turb_freq, dist.turb_phase)
    return sum_last(dist.turb_dir * v[..., None, :])


def drag_force_b(t, vel_w, q, dist: DisturbanceParams, wind=None):
    """Quadratic drag on the body-frame airspeed (Eq. 66): a body-frame force, N. (3,)

    wind: the earth-frame wind at t when the caller has it already (else ``wind_velocity``)."""
    wind = wind_velocity(t, dist) if wind is None else wind
    v_b = quat.rotate_inv(q, vel_w - wind)
    return -0.5 * dist.rho * dist.A_b * v_b * jnp.abs(v_b)


def com_moment_b(u_ch_actual, plant: PlantParams, dist: DisturbanceParams, com_model: str = "literal"):
    """Moment of the centre-of-mass offset (Eq. 67) in the body frame, N m. (3,)

    u_ch_actual: (4,) actual channel throttles (u_t, u_phi, u_theta, u_psi) = A_a u_a.
    """
    if com_model == "literal":
        return plant.kf * jnp.stack([dist.P_C[1] * u_ch_actual[1], dist.P_C[0] * u_ch_actual[2],
                                     jnp.zeros_like(u_ch_actual[0])])
    if com_model == "physical":
        T = plant.kf * u_ch_actual[0]
        return jnp.cross(dist.P_C, jnp.stack([jnp.zeros_like(T), jnp.zeros_like(T), T]))
    if com_model == "none":
        return jnp.zeros_like(u_ch_actual[:3])
    raise ValueError(f"com_model must be one of {COM_MODELS}, got {com_model!r}")


def disturbance_wrench_b(t, vel_w, q, u_ch_actual, plant, dist, com_model="literal", wind=None):
    """(Delta_F_e, Delta_M_e) of Eq. (64): body-frame force and moment (``wind``: see drag_force_b)."""
    return drag_force_b(t, vel_w, q, dist, wind), com_moment_b(u_ch_actual, plant, dist, com_model)
