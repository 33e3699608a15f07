"""Reference trajectories P_d(t): the paper's (Section V and VI), user-defined ones, and timed
waypoints, each with exact time derivatives.

* Built in: ``Reference.step`` (Case 1), ``.figure8`` (Case 2, Eq. 69), ``.circle`` (Eq. 70).
* ``Reference.from_fn(fn, params)``: any jittable ``fn(params, t) -> P_d (3,)``, with a params
  pytree that can differ per sample (vmapped like every other leaf); velocity, acceleration and
  jerk by nested forward-mode autodiff (exact), or supplied by the user; the yaw rate a constant
  or a function of (params, t).
* ``Reference.waypoints(times, points)``: the minimum-snap piecewise polynomial through timed
  waypoints (degree 7, continuous up to the 6th derivative, at rest at both ends).

The paper's references are closed-form, piecewise-smooth functions of time. Their derivatives
(velocity, acceleration, jerk) are exact: written out by hand in ``ref_eval`` (one sine, cosine
or exponential per axis and time, shared by every derivative), and checked against forward-mode
autodiff of ``ref_position`` (``ref_eval_autodiff``, nested ``jax.jvp``) in the tests. At the switching times (Case 2 at
4 s, the circle at 2 s and 6 s) the one-sided derivative of the branch that is active at ``t`` is
returned (``t <= t_switch`` uses the earlier branch, as in Eq. 69 and 70).

The kind of reference is static (part of the pytree structure); its numbers are dynamic leaves.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .types import is_concrete, pytree, static_field

__all__ = ["Reference", "RefSample", "ref_position", "ref_eval", "ref_eval_autodiff", "REFERENCE_KINDS",
           "min_snap_coefficients", "waypoint_position", "waypoint_derivatives"]

REFERENCE_KINDS = ("step", "figure8", "circle", "fn")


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
    params, fn, derivatives, yaw_fn: a user-defined reference (kind ``"fn"``, ``from_fn``): the
      params pytree (dynamic), ``fn(params, t) -> (3,)``, optional ``derivatives(params, t) ->
      (pos, vel, acc, jerk)``, optional ``yaw_fn(params, t) -> ()`` (static callables).
    """

    target: jax.Array
    p: jax.Array
    yaw_rate: jax.Array
    kind: str = static_field("step")
    params: Any = None
    fn: Callable = static_field(None)
    derivatives: Callable = static_field(None)
    yaw_fn: Callable = static_field(None)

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
        """Experiment (Eq. 70, docs/readings.md): climb at 0.4 m/s^2 for 2 s, hover at -0.8 m until
        6 s, then a 0.75 m-radius circle of period 5 s."""
        return cls(target=jnp.zeros(3, _f(0, dtype).dtype),
                   p=_f([0.2, 2.0, 6.0, 0.75, 5.0, 0.0, 0.0, 0.0], dtype), yaw_rate=_f(0.0, dtype),
                   kind="circle")

    @classmethod
    def from_fn(cls, fn, params=None, yaw_rate=0.0, derivatives=None, dtype=None):
        """A user-defined reference: ``fn(params, t) -> P_d(t)``, shape (3,), any jittable function
        of a params pytree (dynamic leaves: vmapped over samples, differentiable) and a scalar time.

        Velocity, acceleration and jerk come from nested forward-mode autodiff of ``fn`` (exact),
        or from ``derivatives(params, t) -> (pos, vel, acc, jerk)`` if given. ``yaw_rate``: a
        number (rad/s) or a function ``(params, t) -> ()``. ``fn``, ``derivatives`` and a yaw
        function are static (jit compiles once per function, not per params value): pass the
        same function object for every sample of a batch. Checked here: the shapes ``fn`` and
        ``yaw_rate`` return (``jax.eval_shape``)."""
        if not callable(fn):
            raise TypeError(f"Reference.from_fn: fn must be callable (params, t) -> (3,), got {fn!r}")
        if derivatives is not None and not callable(derivatives):
            raise TypeError("Reference.from_fn: derivatives must be None or callable (params, t) -> 4 arrays (3,)")
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if dtype is not None or not hasattr(x, "dtype")
                                        else jnp.asarray(x), params)
        leaves = [l for l in jax.tree_util.tree_leaves(params) if jnp.issubdtype(jnp.asarray(l).dtype, jnp.floating)]
        fdtype = jnp.asarray(leaves[0]).dtype if leaves else _f(0, dtype).dtype
        yaw_fn = yaw_rate if callable(yaw_rate) else None
        ref = cls(target=jnp.zeros(3, fdtype), p=jnp.zeros(8, fdtype),
                  yaw_rate=jnp.asarray(0.0 if yaw_fn else yaw_rate, fdtype), kind="fn", params=params, fn=fn,
                  derivatives=derivatives, yaw_fn=yaw_fn)
        ref._check_fn_shapes(params, fdtype)
        return ref

    @classmethod
    def waypoints(cls, times, points, yaw_rate=0.0, dtype=None):
        """The minimum-snap trajectory through timed waypoints: ``times`` (n,) increasing (s),
        ``points`` (n, 3) (m, earth frame, z down); at rest (velocity, acceleration, jerk zero) at
        the first and last waypoint, held before and after. Per axis, degree-7 polynomials on each
        segment, continuous up to the 6th derivative at interior waypoints: the unique minimiser
        of the integrated squared snap (``min_snap_coefficients``). Derivatives are exact (the
        polynomials differentiated)."""
        knots, coef = min_snap_coefficients(times, points)
        params = dict(knots=jnp.asarray(knots, dtype if dtype is not None else jnp.result_type(float)),
                      coef=jnp.asarray(coef, dtype if dtype is not None else jnp.result_type(float)))
        return cls.from_fn(waypoint_position, params, yaw_rate=yaw_rate, derivatives=waypoint_derivatives)

    def _check_fn_shapes(self, params, dtype):
        t = jax.ShapeDtypeStruct((), dtype)
        try:
            out = jax.eval_shape(self.fn, params, t)
        except Exception as e:  # the user's function does not trace: say so at the boundary
            raise ValueError(f"Reference.from_fn: fn(params, t) failed on a scalar time: {e}") from e
        if getattr(out, "shape", None) != (3,):
            raise ValueError(
                f"Reference.from_fn: fn(params, t) must return shape (3,), got {getattr(out, 'shape', out)}"
            )
        if self.yaw_fn is not None:
            y = jax.eval_shape(self.yaw_fn, params, t)
            if getattr(y, "shape", None) != ():
                raise ValueError(
                    f"Reference.from_fn: yaw_rate(params, t) must return a scalar, got {getattr(y, 'shape', y)}"
                )
        if self.derivatives is not None:
            d = jax.eval_shape(self.derivatives, params, t)
            if not (isinstance(d, (tuple, list)) and len(d) == 4 and all(getattr(x, "shape", None) == (3,) for x in d)):
                raise ValueError(
                    "Reference.from_fn: derivatives(params, t) must return (pos, vel, acc, jerk), each (3,)"
                )

    def validate(self, nb=0):
        if self.kind not in REFERENCE_KINDS:
            raise ValueError(f"Reference.kind must be one of {REFERENCE_KINDS}, got {self.kind!r}")
        for name, shape in (("target", (3,)), ("p", (8,)), ("yaw_rate", ())):
            if tuple(np.shape(getattr(self, name)))[nb:] != shape:
                raise ValueError(f"Reference.{name} must have shape {shape}, "
                                 f"got {tuple(np.shape(getattr(self, name)))}")
        if self.kind == "fn":
            if not callable(self.fn):
                raise ValueError("Reference.fn must be callable for kind 'fn' (use Reference.from_fn)")
        for path, leaf in jax.tree_util.tree_leaves_with_path((self.target, self.p, self.yaw_rate, self.params)):
            if is_concrete(leaf) and jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating) \
                    and not np.all(np.isfinite(np.asarray(leaf))):
                raise ValueError(f"Reference{jax.tree_util.keystr(path)} must be finite")
        return self


def ref_position(ref: Reference, t):
    """P_d(t), (3,), for a scalar time t (Eq. 69, 70, the Case 1 step, or a user function)."""
    if ref.kind == "fn":
        return ref.fn(ref.params, t)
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
    """The reference at one time: position and its first four exact derivatives (snap, the
    fourth, is what a flatness-based controller's desired angular acceleration needs), and the
    yaw rate."""

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    jerk: jax.Array
    yaw_rate: jax.Array
    snap: jax.Array


def _harmonic(after, amp, w, tau, kind):
    """(value, d/dt, ..., d4/dt4) of ``amp sin(w tau)`` (kind "sin") or ``amp (1 - cos(w tau))``
    ("1-cos") where ``after``, else zeros: one sine and one cosine for all five."""
    s, c = jnp.sin(w * tau), jnp.cos(w * tau)
    w2 = w * w
    if kind == "sin":
        vals = (amp * s, amp * w * c, -amp * w2 * s, -amp * w2 * w * c, amp * w2 * w2 * s)
    else:
        vals = (amp - amp * c, amp * w * s, amp * w2 * c, -amp * w2 * w * s, -amp * w2 * w2 * c)
    zero = jnp.zeros_like(tau)
    return tuple(jnp.where(after, v, zero) for v in vals)


def ref_eval(ref: Reference, t) -> RefSample:
    """P_d and its first four time derivatives at t (Eq. 69, 70 differentiated by hand; at a
    switching time the branch active at t, as in ``ref_position``). A user reference with
    ``derivatives`` gets its snap as the forward-mode derivative of its jerk."""
    t = jnp.asarray(t, dtype=ref.target.dtype)
    zero = jnp.zeros_like(t)
    yaw = ref.yaw_rate + zero if ref.yaw_fn is None else jnp.asarray(ref.yaw_fn(ref.params, t), t.dtype)
    if ref.kind == "fn":
        if ref.derivatives is not None:
            (pos, vel, acc, jerk), (_, _, _, snap) = jax.jvp(lambda u: tuple(ref.derivatives(ref.params, u)),
                                                              (t,), (jnp.ones_like(t),))
            return RefSample(pos=pos, vel=vel, acc=acc, jerk=jerk, yaw_rate=yaw, snap=snap)
        return ref_eval_autodiff(ref, t)
    if ref.kind == "step":
        z3 = jnp.zeros_like(ref.target) + zero
        return RefSample(pos=ref.target + zero, vel=z3, acc=z3, jerk=z3, yaw_rate=yaw, snap=z3)
    p = ref.p
    two_pi = 2.0 * jnp.pi
    if ref.kind == "figure8":
        h, r, ts, a, Tx, b, Ty = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
        e = h * jnp.exp(-r * t)                                                # Eq. (69)
        zs = (e - h, -r * e, r * r * e, -r * r * r * e, r * r * r * r * e)
        tau, after = t - ts, t > ts
        xs = _harmonic(after, a, two_pi / Tx, tau, "1-cos")
        ys = _harmonic(after, b, two_pi / Ty, tau, "sin")
    elif ref.kind == "circle":
        c, t1, t2, rad, Tc = p[0], p[1], p[2], p[3], p[4]
        climb = t <= t1                                                        # Eq. (70)
        zs = (jnp.where(climb, -c * t * t, -c * t1 * t1 + zero), jnp.where(climb, -2.0 * c * t, zero),
              jnp.where(climb, -2.0 * c + zero, zero), zero, zero)
        tau, after = t - t2, t > t2
        w = two_pi / Tc
        xs = _harmonic(after, rad, w, tau, "1-cos")
        ys = _harmonic(after, rad, w, tau, "sin")
    else:
        raise ValueError(f"Reference.kind must be one of {REFERENCE_KINDS}, got {ref.kind!r}")
    pos, vel, acc, jerk, snap = (jnp.stack([xs[i], ys[i], zs[i]]) for i in range(5))
    return RefSample(pos=pos, vel=vel, acc=acc, jerk=jerk, yaw_rate=yaw, snap=snap)


def ref_eval_autodiff(ref: Reference, t) -> RefSample:
    """``ref_eval`` by nested forward-mode autodiff of ``ref_position`` (the independent check)."""
    t = jnp.asarray(t, dtype=ref.target.dtype)
    one = jnp.ones_like(t)

    def d1(s):
        return jax.jvp(lambda u: ref_position(ref, u), (s,), (one,))

    def d2(s):
        return jax.jvp(d1, (s,), (one,))

    def d3(s):
        return jax.jvp(lambda u: d2(u)[1][1], (s,), (one,))

    (pos, vel), (_, acc) = d2(t)
    jerk, snap = jax.jvp(d3, (t,), (one,))[1]
    yaw = ref.yaw_rate + 0.0 * t if ref.yaw_fn is None else jnp.asarray(ref.yaw_fn(ref.params, t), t.dtype)
    return RefSample(pos=pos, vel=vel, acc=acc, jerk=jerk, yaw_rate=yaw, snap=snap)


# --------------------------------------------------------------------------------------------
# Minimum-snap waypoints.

def min_snap_coefficients(times, points):
    """Per segment and axis, the coefficients of the minimum-snap polynomial in the normalised
    segment time s = (t - t_i)/(t_{i+1} - t_i) in [0, 1]: returns (knots (n,), coef (n-1, 8, 3)),
    p_i(s) = sum_j coef[i, j] s^j.

    The minimiser of the integrated squared snap through the waypoints, at rest (derivatives 1-3
    zero) at both ends: by the Euler-Lagrange equation p^(8) = 0 on each segment, so each piece
    has degree 7, and the natural conditions at interior waypoints make it continuous up to the
    6th derivative. Interpolation (2 per segment), the end conditions (6) and continuity (6 per
    interior waypoint) are 8 per segment: one square linear system per axis, solved exactly."""
    t = np.asarray(times, np.float64)
    P = np.asarray(points, np.float64)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"Reference.waypoints: times must be a 1-D array of >= 2 values, got shape {t.shape}")
    if P.shape != (t.size, 3):
        raise ValueError(f"Reference.waypoints: points must have shape ({t.size}, 3), got {P.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(P))):
        raise ValueError("Reference.waypoints: times and points must be finite")
    if not np.all(np.diff(t) > 0):
        raise ValueError(f"Reference.waypoints: times must be strictly increasing, got {t.tolist()}")
    S = t.size - 1
    T = np.diff(t)
    n = 8 * S
    fact = lambda j, k: np.prod(np.arange(j - k + 1, j + 1)) if k <= j else 0.0  # noqa: E731  j!/(j-k)!

    def row(i, s, k):
        """The k-th time derivative of segment i at normalised time s, as a row over coefficients."""
        r = np.zeros(n)
        for j in range(k, 8):
            r[8 * i + j] = fact(j, k) * s ** (j - k) / T[i] ** k
        return r

    A, rows_b = [], []
    for i in range(S):
        A.append(row(i, 0.0, 0)), rows_b.append(P[i])
        A.append(row(i, 1.0, 0)), rows_b.append(P[i + 1])
    for k in (1, 2, 3):
        A.append(row(0, 0.0, k)), rows_b.append(np.zeros(3))
        A.append(row(S - 1, 1.0, k)), rows_b.append(np.zeros(3))
    for i in range(S - 1):
        for k in range(1, 7):
            A.append(row(i, 1.0, k) - row(i + 1, 0.0, k)), rows_b.append(np.zeros(3))
    coef = np.linalg.solve(np.asarray(A), np.asarray(rows_b))
    return t, coef.reshape(S, 8, 3)


def _segment(params, t):
    knots, coef = params["knots"], params["coef"]
    tc = jnp.clip(t, knots[0], knots[-1])
    i = jnp.clip(jnp.searchsorted(knots, tc, side="right") - 1, 0, coef.shape[0] - 1)
    T = knots[i + 1] - knots[i]
    return (tc - knots[i]) / T, T, coef[i], (t >= knots[0]) & (t <= knots[-1])


def waypoint_position(params, t):
    """P_d(t) of a ``Reference.waypoints`` trajectory (held at the ends outside the knots)."""
    s, _, c, _ = _segment(params, t)
    return sum(c[j] * s ** j for j in range(8))


def waypoint_derivatives(params, t):
    """(pos, vel, acc, jerk) of a ``Reference.waypoints`` trajectory: the segment polynomial
    differentiated (derivatives zero outside the knots, where the trajectory is at rest)."""
    s, T, c, inside = _segment(params, t)
    out = []
    for k in range(4):
        v = sum(c[j] * (np.prod(np.arange(j - k + 1, j + 1)) if k else 1.0) * s ** (j - k) for j in range(k, 8)) / T**k
        out.append(v if k == 0 else jnp.where(inside, v, jnp.zeros_like(v)))
    return tuple(out)
