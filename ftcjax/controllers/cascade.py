"""Pieces the baseline cascades share: gains I/O, ArduPilot's square-root controller, thrust
vector to attitude, quaternion attitude errors, PID integrators with limits and the thrust-priority
mixer. All pure and differentiable (guarded where a norm or a division can reach zero).

Conventions are the plant's (``ftcjax.model``): earth NED (z down), body FRD, thrust along -z_b,
so the thrust-per-mass vector the cascade asks for is ``t = g e3 - a_cmd`` and the desired body
z axis is ``b3 = t / |t|`` (pointing down through the vehicle when level).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .. import quaternion as quat
from ..model import A_a
from ..numerics import safe_norm
from ..params import GainsJSON, check_finite_leaves
from ..types import is_concrete

__all__ = ["GainsIO", "sqrt_controller", "sqrt_controller_vec", "limit_norm", "yaw_quat",
           "tilt_quat", "thrust_to_quat", "rotation_vector", "reduced_attitude_target",
           "pid_integrate", "thrust_priority_mix", "lowpass", "initial_yaw"]


# --------------------------------------------------------------------------------------------
# Gains pytrees: defaults, validation and JSON, shared by every baseline.

class GainsIO(GainsJSON):
    """Mixin for a ``@pytree`` gains class with a ``default(dtype)`` classmethod and a ``TUNABLE``
    tuple (dict/JSON I/O from ``params.GainsJSON``, missing fields from ``default``): every field
    must keep the default's shape; ``TUNABLE`` fields must be > 0 (the tuner
    log-parametrises them), the others >= 0."""

    TUNABLE: tuple = ()

    def validate(self, nb=0):
        name = type(self).__name__
        ref = type(self).default()
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            shape = tuple(np.shape(getattr(ref, f.name)))
            if tuple(np.shape(v))[nb:] != shape or np.ndim(v) < nb:
                raise ValueError(f"{name}.{f.name} must have shape {shape}"
                                 + (f" after {nb} batch axes" if nb else "") + f", got {tuple(np.shape(v))}")
            if is_concrete(v):
                a = np.asarray(v)
                if f.name in self.TUNABLE and not np.all(a > 0):
                    raise ValueError(f"{name}.{f.name} must be > 0 (valid range (0, inf)), got {a}")
                if not np.all(a >= 0):
                    raise ValueError(f"{name}.{f.name} must be >= 0 (valid range [0, inf)), got {a}")
        check_finite_leaves(name, self)
        return self


# --------------------------------------------------------------------------------------------
# Shaping.

def _sqrt_gain(n, p, lim):
    """Correction / error of ArduPilot's sqrt_controller for an error of size n >= 0:
    p inside the linear zone n <= lim/p^2, sqrt(2 lim (n - lim/(2 p^2))) / n beyond."""
    lin = lim / (p * p)
    beyond = n > lin
    n_safe = jnp.where(beyond, n, 2.0 * lin)               # double where: no 0/0, no sqrt(<0)
    g_sqrt = jnp.sqrt(2.0 * lim * (n_safe - 0.5 * lin)) / n_safe
    return jnp.where(beyond, g_sqrt, p)


def sqrt_controller(err, p, lim, dt):
    """ArduPilot's ``sqrt_controller`` (AP_Math/control.cpp) per element: ``p err`` for small
    errors, a square root beyond ``lim/p^2`` so that the implied deceleration never exceeds
    ``lim`` (units of the correction per second), and never more than ``|err|/dt`` (no overshoot
    in one step). Continuous with a continuous first derivative at the switch."""
    c = err * _sqrt_gain(jnp.abs(err), p, lim)
    return jnp.clip(c, -jnp.abs(err) / dt, jnp.abs(err) / dt)


def sqrt_controller_vec(err, p, lim, dt):
    """The vector form (ArduPilot's Vector2f/3f overload): the norm of ``err`` is shaped, its
    direction kept."""
    n = safe_norm(err)
    g = jnp.minimum(_sqrt_gain(n, p, lim), 1.0 / dt)
    return err * g


def limit_norm(v, vmax):
    """``v`` scaled down to norm ``vmax`` when longer (gradient finite at v = 0, and no 0/0 when
    ``vmax`` = 0 and v = 0: PX4's horizontal room at full vertical thrust)."""
    n = safe_norm(v)
    over = n > vmax
    return v * jnp.where(over, vmax / jnp.where(over, n, jnp.ones_like(n)), jnp.ones_like(n))


def lowpass(y, x, dt, f_hz):
    """One step of a first-order low-pass of cut-off ``f_hz`` (ArduPilot/PX4 derivative filters);
    ``f_hz = 0`` passes ``x`` through."""
    rc = 1.0 / (2.0 * jnp.pi * jnp.maximum(f_hz, 1e-9))
    a = jnp.where(f_hz > 0, dt / (dt + rc), 1.0)
    return y + a * (x - y)


def pid_integrate(i, err, ki, dt, imax, freeze=None):
    """``i + ki err dt`` clamped to [-imax, imax]; where ``freeze`` is true (the output saturates
    and the error would push further) the integrator holds (anti-windup)."""
    step = ki * err * dt
    if freeze is not None:
        step = jnp.where(freeze & (jnp.sign(step) == jnp.sign(i)), 0.0, step)
    return jnp.clip(i + step, -imax, imax)


# --------------------------------------------------------------------------------------------
# Attitude.

def initial_yaw(q):
    """Heading psi of a unit quaternion (Z-Y-X)."""
    return quat.to_euler(q)[..., 2]


def yaw_quat(psi):
    """Rotation by psi about the earth z axis."""
    z = jnp.zeros_like(psi)
    return jnp.stack([jnp.cos(0.5 * psi), z, z, jnp.sin(0.5 * psi)], -1)


def tilt_quat(a, b):
    """Shortest-arc rotation taking unit vector ``a`` to unit vector ``b``; defined for
    a . b > -1 (a tilt below 180 deg; the cascades limit it far below)."""
    w = 1.0 + jnp.dot(a, b)
    q = jnp.concatenate([w[None], jnp.cross(a, b)])
    return q / safe_norm(q)


def thrust_to_quat(b3_des, psi):
    """Desired attitude from the desired body z axis (earth frame) and a heading: the heading
    first, then the shortest tilt in the heading frame (ArduPilot's and PX4's thrust-vector
    attitude: R_d = Rz(psi) R_tilt)."""
    qy = yaw_quat(psi)
    e3 = jnp.array([0.0, 0.0, 1.0], b3_des.dtype)
    return quat.mul(qy, tilt_quat(e3, quat.rotate_inv(qy, b3_des)))


def rotation_vector(q):
    """Rotation vector (axis x angle) of a unit quaternion, the shorter way round
    (ArduPilot's ``to_axis_angle``); 2 q_v/q_w -> guarded series at the identity."""
    s = jnp.where(q[0] >= 0, 1.0, -1.0)
    w, v = s * q[0], s * q[1:]
    n = safe_norm(v)
    small = n < 1e-4
    n_safe = jnp.where(small, 1.0, n)
    k = jnp.where(small, 2.0 / jnp.maximum(w, 0.5) * (1.0 - n * n / 3.0),   # 2 atan(n/w)/n series
                  2.0 * jnp.arctan2(n_safe, w) / n_safe)
    return k * v


def reduced_attitude_target(q, q_des, yaw_weight):
    """PX4's attitude target (mc_att_control AttitudeControl::update): the shortest rotation
    that aligns the thrust axis first, then only ``yaw_weight`` of the remaining heading error."""
    e3 = jnp.array([0.0, 0.0, 1.0], q.dtype)
    ez, ez_d = quat.rotate(q, e3), quat.rotate(q_des, e3)
    q_red = quat.mul(tilt_quat(ez, ez_d), q)
    q_mix = quat.mul(quat.conj(q_red), q_des)               # a rotation about the thrust axis
    s = jnp.where(q_mix[0] >= 0, 1.0, -1.0)
    ang = jnp.arctan2(s * q_mix[3], s * q_mix[0])          # half the heading error
    z = jnp.zeros_like(ang)
    q_mix_w = jnp.stack([jnp.cos(yaw_weight * ang), z, z, jnp.sin(yaw_weight * ang)])
    return quat.mul(q_red, q_mix_w)


# --------------------------------------------------------------------------------------------
# Mixer.

def _ratio(num, den):
    """num/den for den > 0, +inf-like (1e30) where den = 0 (double where)."""
    pos = den > 0
    return jnp.where(pos, num / jnp.where(pos, den, 1.0), 1e30)


def thrust_priority_mix(u_t, u_att, u_min, u_max):
    """Channel commands that the motors can produce, collective first (Eq. 11 mixing).

    The collective is clipped to its limits and kept; the roll/pitch demand is scaled down until
    every motor throttle lies in [0, u_t,max/4], then the yaw demand is scaled into the room left
    (ArduPilot's motor mixing gives roll/pitch priority over yaw the same way). Returns
    (u_c (4,), roll/pitch scale, yaw scale); a scale < 1 marks saturation.
    """
    u_t = jnp.clip(u_t, u_min[0], u_max[0])
    u_att = jnp.clip(u_att, u_min[1:], u_max[1:])
    A = A_a(u_t.dtype)
    m0 = 0.25 * u_t
    top = 0.25 * u_max[0]
    rp = 0.25 * (A[1] * u_att[0] + A[2] * u_att[1])        # (4,) per motor
    y = 0.25 * A[3] * u_att[2]
    room = jnp.minimum(m0, top - m0)
    k_rp = jnp.clip(jnp.min(_ratio(room, jnp.abs(rp))), 0.0, 1.0)
    m1 = m0 + k_rp * rp
    room_y = jnp.where(y > 0, top - m1, m1)
    k_y = jnp.clip(jnp.min(_ratio(jnp.maximum(room_y, 0.0), jnp.abs(y))), 0.0, 1.0)
    u = jnp.stack([u_t, k_rp * u_att[0], k_rp * u_att[1], k_y * u_att[2]])
    return u, k_rp, k_y
