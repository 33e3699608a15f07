"""Reference trajectories P_d(t) of Section V and VI, with exact time derivatives.

Each reference is a closed-form, piecewise-smooth function of time. Its derivatives
(velocity, acceleration, jerk) are exact: written out by hand in ``ref_eval`` (one sine, cosine
or exponential per axis and time, shared by every derivative), and checked against forward-mode
autodiff of ``ref_position`` (``ref_eval_autodiff``, nested ``jax.jvp``) in the tests. At the switching times (Case 2 at
4 s, the circle at 2 s and 6 s) the one-sided derivative of the branch that is active at ``t`` is
returned (``t <= t_switch`` uses the earlier branch, as in Eq. 69 and 70).

The kind of reference is static (part of the pytree structure); its numbers are dynamic leaves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .types import pytree, static_field

__all__ = ["Reference", "RefSample", "ref_position", "ref_eval", "ref_eval_autodiff", "REFERENCE_KINDS"]

REFERENCE_KINDS = ("step", "figure8", "circle")


def _f(x, dtype):
    return jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))


@pytree
class Reference:
    """A reference trajectory.

    kind: ``"step"`` (Case 1: constant ``target``), ``"figure8"`` (Case 2, Eq. 69) or
      ``"circle"`` (experiment, Eq. 70).
    target: (3,) step target P_d, m (step only).
    p: (8,) shape numbers, meaning by kind:
      figure8: (climb height h, climb rate r, switch time t_s, x amplitude a, x period T_x,
                y amplitude b, y period T_y, unused): z = -h (1 - exp(-r t)),
                x = a - a cos(2 pi (t - t_s)/T_x), y = b sin(2 pi (t - t_s)/T_y) for t > t_s.
      circle:  (climb coefficient c, end of climb t_1, start of circle t_2, radius rad,
                period T_c, unused...): z = -c t^2 (t <= t_1), -c t_1^2 after;
                x = rad (1 - cos(2 pi (t - t_2)/T_c)), y = rad sin(2 pi (t - t_2)/T_c) for t > t_2.
    yaw_rate: omega_3d, the externally supplied yaw rate of Eq. (33), rad/s.
    """

    target: jax.Array
    p: jax.Array
    yaw_rate: jax.Array
    kind: str = static_field("step")

    @classmethod
    def step(cls, target=(10.0, 10.0, -5.0), dtype=None):
        """Case 1: P_d = [10, 10, -5] m, omega_3d = 0."""
        return cls(target=_f(target, dtype), p=jnp.zeros(8, _f(0, dtype).dtype), yaw_rate=_f(0.0, dtype),
                   kind="step")

    @classmethod
    def figure8(cls, dtype=None):
        """Case 2 (Eq. 69): climb 4 (1 - e^{-0.3 t}) m, figure-eight from t = 4 s."""
        return cls(target=jnp.zeros(3, _f(0, dtype).dtype),
                   p=_f([4.0, 0.3, 4.0, 8.0, 12.0, 4.0, 6.0, 0.0], dtype), yaw_rate=_f(0.0, dtype),
                   kind="figure8")

    @classmethod
    def circle(cls, dtype=None):
        """Experiment (Eq. 70, reading A18): climb at 0.4 m/s^2 for 2 s, hover at -0.8 m until
        6 s, then a 0.75 m-radius circle of period 5 s."""
        return cls(target=jnp.zeros(3, _f(0, dtype).dtype),
                   p=_f([0.2, 2.0, 6.0, 0.75, 5.0, 0.0, 0.0, 0.0], dtype), yaw_rate=_f(0.0, dtype),
                   kind="circle")

    def validate(self, nb=0):
        import numpy as np
        if self.kind not in REFERENCE_KINDS:
            raise ValueError(f"Reference.kind must be one of {REFERENCE_KINDS}, got {self.kind!r}")
        for name, shape in (("target", (3,)), ("p", (8,)), ("yaw_rate", ())):
            if tuple(np.shape(getattr(self, name)))[nb:] != shape:
                raise ValueError(f"Reference.{name} must have shape {shape}, "
                                 f"got {tuple(np.shape(getattr(self, name)))}")
        return self


def ref_position(ref: Reference, t):
    """P_d(t), (3,), for a scalar time t (Eq. 69, 70, or the Case 1 step)."""
    if ref.kind == "step":
        return ref.target + 0.0 * t
    p = ref.p
    two_pi = 2.0 * jnp.pi
    if ref.kind == "figure8":
        h, r, ts, a, Tx, b, Ty = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
        z = -h * (1.0 - jnp.exp(-r * t))                                      # Eq. (69)
        tau = t - ts
        after = t > ts
        x = jnp.where(after, a - a * jnp.cos(two_pi * tau / Tx), 0.0 * t)
        y = jnp.where(after, b * jnp.sin(two_pi * tau / Ty), 0.0 * t)
        return jnp.stack([x, y, z])
    if ref.kind == "circle":
        c, t1, t2, rad, Tc = p[0], p[1], p[2], p[3], p[4]
        z = jnp.where(t <= t1, -c * t * t, -c * t1 * t1 + 0.0 * t)            # Eq. (70)
        tau = t - t2
        after = t > t2
        x = jnp.where(after, rad * (1.0 - jnp.cos(two_pi * tau / Tc)), 0.0 * t)
        y = jnp.where(after, rad * jnp.sin(two_pi * tau / Tc), 0.0 * t)
        return jnp.stack([x, y, z])
    raise ValueError(f"Reference.kind must be one of {REFERENCE_KINDS}, got {ref.kind!r}")


@pytree
class RefSample:
    """The reference at one time: position and its exact derivatives, and the yaw rate."""

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    jerk: jax.Array
    yaw_rate: jax.Array


def _harmonic(after, amp, w, tau, kind):
    """(value, d/dt, d2/dt2, d3/dt3) of ``amp sin(w tau)`` (kind "sin") or ``amp (1 - cos(w tau))``
    ("1-cos") where ``after``, else zeros: one sine and one cosine for all four."""
    s, c = jnp.sin(w * tau), jnp.cos(w * tau)
    if kind == "sin":
        vals = (amp * s, amp * w * c, -amp * w * w * s, -amp * w * w * w * c)
    else:
        vals = (amp - amp * c, amp * w * s, amp * w * w * c, -amp * w * w * w * s)
    zero = jnp.zeros_like(tau)
    return tuple(jnp.where(after, v, zero) for v in vals)


def ref_eval(ref: Reference, t) -> RefSample:
    """P_d and its first three time derivatives at t (Eq. 69, 70 differentiated by hand; at a
    switching time the branch active at t, as in ``ref_position``)."""
    t = jnp.asarray(t, dtype=ref.target.dtype)
    zero = jnp.zeros_like(t)
    yaw = ref.yaw_rate + zero
    if ref.kind == "step":
        z3 = jnp.zeros_like(ref.target) + zero
        return RefSample(pos=ref.target + zero, vel=z3, acc=z3, jerk=z3, yaw_rate=yaw)
    p = ref.p
    two_pi = 2.0 * jnp.pi
    if ref.kind == "figure8":
        h, r, ts, a, Tx, b, Ty = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
        e = h * jnp.exp(-r * t)                                                # Eq. (69)
        zs = (e - h, -r * e, r * r * e, -r * r * r * e)
        tau, after = t - ts, t > ts
        xs = _harmonic(after, a, two_pi / Tx, tau, "1-cos")
        ys = _harmonic(after, b, two_pi / Ty, tau, "sin")
    elif ref.kind == "circle":
        c, t1, t2, rad, Tc = p[0], p[1], p[2], p[3], p[4]
        climb = t <= t1                                                        # Eq. (70)
        zs = (jnp.where(climb, -c * t * t, -c * t1 * t1 + zero), jnp.where(climb, -2.0 * c * t, zero),
              jnp.where(climb, -2.0 * c + zero, zero), zero)
        tau, after = t - t2, t > t2
        w = two_pi / Tc
        xs = _harmonic(after, rad, w, tau, "1-cos")
        ys = _harmonic(after, rad, w, tau, "sin")
    else:
        raise ValueError(f"Reference.kind must be one of {REFERENCE_KINDS}, got {ref.kind!r}")
    pos, vel, acc, jerk = (jnp.stack([xs[i], ys[i], zs[i]]) for i in range(4))
    return RefSample(pos=pos, vel=vel, acc=acc, jerk=jerk, yaw_rate=yaw)


def ref_eval_autodiff(ref: Reference, t) -> RefSample:
    """``ref_eval`` by nested forward-mode autodiff of ``ref_position`` (the independent check)."""
    t = jnp.asarray(t, dtype=ref.target.dtype)
    one = jnp.ones_like(t)

    def d1(s):
        return jax.jvp(lambda u: ref_position(ref, u), (s,), (one,))

    def d2(s):
        return jax.jvp(d1, (s,), (one,))

    (pos, vel), (_, acc) = d2(t)
    jerk = jax.jvp(lambda s: d2(s)[1][1], (t,), (one,))[1]
    return RefSample(pos=pos, vel=vel, acc=acc, jerk=jerk, yaw_rate=ref.yaw_rate + 0.0 * t)
