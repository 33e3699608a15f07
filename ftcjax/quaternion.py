"""Hamilton unit quaternions ``q = (w, x, y, z)``, active body-to-earth rotation (Eq. 3-7).

All functions act on the last axis and broadcast over leading axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .numerics import dot_last, safe_norm

__all__ = [
    "skew", "mul", "conj", "inverse", "to_rotmat", "rotate", "rotate_inv", "kinematics",
    "from_euler", "to_euler", "normalize", "lift", "identity", "from_axis_angle", "from_rotvec",
]


def skew(l):
    """S(l) with S(l) n = l x n (paper, Notations). (..., 3) -> (..., 3, 3)."""
    l = jnp.asarray(l)
    z = jnp.zeros_like(l[..., 0])
    return jnp.stack([
        jnp.stack([z, -l[..., 2], l[..., 1]], -1),
        jnp.stack([l[..., 2], z, -l[..., 0]], -1),
        jnp.stack([-l[..., 1], l[..., 0], z], -1),
    ], -2)


def identity(dtype=None):
    """The identity quaternion q_I = (1, 0, 0, 0)."""
    return jnp.array([1.0, 0.0, 0.0, 0.0], dtype=dtype)


def lift(v):
    """The lift operator of Eq. (5): V(l) = (0, l). (..., 3) -> (..., 4)."""
    v = jnp.asarray(v)
    return jnp.concatenate([jnp.zeros_like(v[..., :1]), v], -1)


def mul(q1, q2):
    """Quaternion product q1 (x) q2 (Eq. 4)."""
    w1, v1 = q1[..., :1], q1[..., 1:]
    w2, v2 = q2[..., :1], q2[..., 1:]
    w = w1 * w2 - dot_last(v1, v2, keepdims=True)
    v = w1 * v2 + w2 * v1 + jnp.cross(v1, v2)
    return jnp.concatenate([w, v], -1)


def conj(q):
    """Conjugate (w, -v); the inverse of a unit quaternion (Eq. 4)."""
    q = jnp.asarray(q)
    return jnp.concatenate([q[..., :1], -q[..., 1:]], -1)


def inverse(q):
    """Inverse q^-1 = conj(q) / |q|^2 (equal to the conjugate for unit quaternions)."""
    return conj(q) / dot_last(q, q, keepdims=True)


def to_rotmat(q):
    """Rotation matrix R(q) = I + 2 q_w S(q_v) + 2 S(q_v)^2 (Eq. 3). (..., 4) -> (..., 3, 3)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    one = jnp.ones_like(w)
    return jnp.stack([
        jnp.stack([one - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
        jnp.stack([2 * (xy + wz), one - 2 * (xx + zz), 2 * (yz - wx)], -1),
        jnp.stack([2 * (xz - wy), 2 * (yz + wx), one - 2 * (xx + yy)], -1),
    ], -2)


def _rodrigues(q, l):
    """l + 2 w (v x l) + 2 v x (v x l): R(q) l by Rodrigues' form of Eq. (5)."""
    w, v = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(v, l)
    return l + w * t + jnp.cross(v, t)


def _rodrigues_tangent(q, l, dq, dl):
    """The derivative of ``_rodrigues`` (exact for any q, unit or not: inside an RK4 stage q is
    not), linear in (dq, dl): R dl + 2 dw (v x l) + 2 w (dv x l) + 2 (dv (v.l) + v (dv.l) - 2 l (v.dv))."""
    w, v = q[..., :1], q[..., 1:]
    dw, dv = dq[..., :1], dq[..., 1:]
    return (_rodrigues(q, dl) + 2.0 * (dw * jnp.cross(v, l) + w * jnp.cross(dv, l))
            + 2.0 * (dv * dot_last(v, l, keepdims=True) + v * dot_last(dv, l, keepdims=True)
                     - 2.0 * l * dot_last(v, dv, keepdims=True)))


@jax.custom_jvp
def rotate(q, l):
    """R(q) l, i.e. the vector part of q (x) V(l) (x) q^-1 (Eq. 5), for unit q.

    Its derivative is written by hand and recomputed from (q, l) in reverse mode
    (``jax.checkpoint``): a gradient stores q and l per rotation instead of its products, and its
    transpose is a few fused multiply-adds (docs/performance.md, "The rotation's derivative").
    Values are those of the formula itself, bit for bit."""
    return _rodrigues(q, l)


@rotate.defjvp
def _rotate_jvp(primals, tangents):
    (q, l), (dq, dl) = primals, tangents
    return _rodrigues(q, l), jax.checkpoint(_rodrigues_tangent)(q, l, dq, dl)


def rotate_inv(q, l):
    """R(q)^T l for unit q."""
    return rotate(conj(q), l)


def kinematics(q, omega):
    """Quaternion derivative 1/2 q (x) V(omega) for a body rate omega (Eq. 6)."""
    return 0.5 * mul(q, lift(omega))


def normalize(q):
    """q / |q| (used after every integration step)."""
    return q / safe_norm(q, keepdims=True)


def from_axis_angle(axis, angle):
    """Unit quaternion of a rotation by ``angle`` about the unit vector ``axis``."""
    half = 0.5 * jnp.asarray(angle)[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], -1)


def from_rotvec(v):
    """Unit quaternion of the rotation vector v (axis x angle, rad); exact at v = 0 (the series
    of sin(|v|/2)/|v| is used below 1e-4 rad, where its error is below 1e-17)."""
    v = jnp.asarray(v)
    n2 = jnp.sum(v * v, -1, keepdims=True)
    small = n2 < 1e-8
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    k = jnp.where(small, 0.5 - n2 / 48.0, jnp.sin(0.5 * n) / n)
    w = jnp.where(small, 1.0 - n2 / 8.0, jnp.cos(0.5 * n))
    return jnp.concatenate([w, k * v], -1)


def from_euler(euler, convention: str = "zyx"):
    """Quaternion from Euler angles (roll phi, pitch theta, yaw psi). (..., 3) -> (..., 4).

    convention:
      ``"zyx"`` (default): aerospace yaw-pitch-roll, R = Rz(psi) Ry(theta) Rx(phi) (docs/readings.md, Euler angles).
      ``"paper"``: Eq. (7) exactly as printed, which equals R = Ry(theta) Rz(psi) Rx(phi).
    """
    if convention not in ("zyx", "paper"):
        raise ValueError(f"convention must be 'zyx' or 'paper', got {convention!r}")
    euler = jnp.asarray(euler)
    h = 0.5 * euler
    cp, sp = jnp.cos(h[..., 0]), jnp.sin(h[..., 0])
    ct, st = jnp.cos(h[..., 1]), jnp.sin(h[..., 1])
    cy, sy = jnp.cos(h[..., 2]), jnp.sin(h[..., 2])
    sgn = 1.0 if convention == "zyx" else -1.0
    return jnp.stack([
        cp * ct * cy + sgn * sp * st * sy,          # Eq. (7) row 1 (sign: docs/readings.md)
        sp * ct * cy - sgn * cp * st * sy,          # Eq. (7) row 2 (sign: docs/readings.md)
        cp * st * cy + sp * ct * sy,                # Eq. (7) row 3
        cp * ct * sy - sp * st * cy,                # Eq. (7) row 4
    ], -1)


def to_euler(q):
    """Aerospace Z-Y-X Euler angles (phi, theta, psi) of a unit quaternion. (..., 4) -> (..., 3).

    Pitch is clipped to [-pi/2, pi/2]; at exactly +-90 deg pitch roll and yaw are not unique.
    """
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    phi = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = jnp.clip(2 * (w * y - z * x), -1.0, 1.0)
    theta = jnp.arcsin(s)
    psi = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([phi, theta, psi], -1)
