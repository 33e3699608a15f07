"""Finite-time command filters (Eq. 26, 32-33, 40).

* ``ft_filter_rate``: the vector filter ``dy/dt = -K ||y - u||^a sign(y - u)`` of Eq. (26)
  (velocity command, y = V_t, u = V_d) and Eq. (40) (rate command, y = omega_tf, u = omega_d),
  with a = alpha2 = 2 - 1/alpha1. Its rate is the derivative of the filtered command that the
  next backstepping step uses without differentiating anything (Remark 3).
* ``thrust_direction_rate``: the quaternion filter of the thrust direction, Eq. (32)-(33): the
  target body rate omega_t that turns the target attitude q_t so that gamma = R_t^T R_3d -> e3.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import quaternion as quat
from .numerics import sig, vsig

__all__ = ["ft_filter_rate", "ft_filter_update", "thrust_direction_rate", "quat_filter_update"]


def ft_filter_rate(y, u, K, a):
    """dy/dt of the finite-time filter (Eq. 26 and 40): -K vsig(y - u, a). (n,)"""
    return -K * vsig(y - u, a)


def ft_filter_update(y, u, K, a, dt):
    """One forward-Euler step of Eq. (26)/(40); returns (y_next, dy/dt)."""
    dy = ft_filter_rate(y, u, K, a)
    return y + dt * dy, dy


def thrust_direction_rate(q_t, R3d, K_gamma, alpha3, omega_3d):
    """Target rate of the quaternion filter (Eq. 33) and the direction error gamma.

    gamma = R_t^T R_3d (unit vector; the goal is gamma = e3), omega_t = (-K_gamma gamma_2^alpha3,
    K_gamma gamma_1^alpha3, omega_3d) with the elementwise signed power.
    Returns (omega_t (3,), gamma (3,)).
    """
    gamma = quat.rotate_inv(q_t, R3d)
    omega_t = jnp.stack([-K_gamma * sig(gamma[1], alpha3), K_gamma * sig(gamma[0], alpha3),
                         omega_3d + 0.0 * gamma[0]])
    return omega_t, gamma


def quat_filter_update(q_t, omega_t, dt):
    """One forward-Euler step of Eq. (32), dq_t/dt = 1/2 q_t (x) V(omega_t), renormalised."""
    return quat.normalize(q_t + dt * quat.kinematics(q_t, omega_t))
