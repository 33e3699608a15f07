"""Searches over the gains: the nearest feasible change, the feasible range of one gain, and the
sensitivities of each loop's margin."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..params import Gains
from .bounds import StabilityBounds
from .margins import OBSERVER, STATES, canonical, margin_fn, validate_inputs
from .solver import softmin

__all__ = ["TUNABLE", "nearest_feasible", "ascend_then_pull_back", "feasible_intervals", "sensitivity"]

TUNABLE = tuple(n for n in Gains.TUNABLE if n != "alpha1")     # the gains the margins move with

_WHAT = ("inner", "outer", "all")


def _key(what):
    return "smallest" if what == "all" else f"{what}_smallest"


def ascend_then_pull_back(value_and_grad, smallest, x0, target, iters=400, step=0.05, bisections=20):
    """The search behind ``nearest_feasible`` and ``tuning.restore``, in any coordinates x.

    (A) Normalised gradient ascent (``step`` per iteration, at most ``iters``) of a soft minimum
    of the constraints, whose ``value_and_grad`` is given, from ``x0`` until ``smallest(x)`` (the
    least constraint) is >= ``target``; a non-finite gradient stops it. (B) If the target was
    reached: bisection (``bisections`` halvings) back toward ``x0`` along the straight segment, to
    the least fraction of the move that stays >= target. Runs on the host (eager loops).

    Returns (x, history): history[k] is ``smallest`` at the k-th ascent iterate (history[0] at
    x0; the last, at the end of (A), is >= target iff the target was reached)."""
    x = x0
    history = [float(smallest(x))]
    for _ in range(iters):
        if history[-1] >= target:
            break
        _, g = value_and_grad(x)
        if not bool(jnp.all(jnp.isfinite(g))):
            break
        x = x + step * g / jnp.maximum(jnp.linalg.norm(g), 1e-30)
        history.append(float(smallest(x)))
    if history[-1] >= target:
        lo, hi = 0.0, 1.0
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            if float(smallest(x0 + mid * (x - x0))) >= target:
                hi = mid
            else:
                lo = mid
        x = x0 + hi * (x - x0)
    return x, history


def nearest_feasible(gains, bounds=None, target=0.02, free=TUNABLE, state="unsaturated", iters=400,
                     step=0.05):
    """A small change of the ``free`` gains that makes every condition hold with relative margin
    >= ``target``; returns (new_gains, info dict with the gain ratios).

    Method, in x = log(gains): (A) normalised gradient ascent (``step`` in log-gain per iteration)
    of a soft minimum of the constraints (the smallest margin of each loop and the observer
    margins) until all are >= target; (B) bisection back toward the start along the straight
    segment, to the least fraction of the move that stays feasible. This is a short feasible
    change, not a certified minimum-norm one. ``bounds`` None: the full envelope at each
    iterate's T_bar. Raises if ``target`` is not in (0, 1) or a ``free`` name is not a gain > 0."""
    if not 0.0 < target < 1.0:
        raise ValueError(f"target must be in (0, 1) (a relative margin), got {target}")
    bad = [n for n in free if n not in Gains.POSITIVE + Gains.NONNEG]
    if bad:
        raise ValueError(f"free names must be gains > 0 of Gains, got {bad}; valid: {Gains.POSITIVE + Gains.NONNEG}")
    validate_inputs(gains, StabilityBounds.full_envelope(gains) if bounds is None else bounds, state)
    gains, bounds = canonical(gains, bounds) if bounds is not None else (canonical(gains, gains)[0], None)
    x0 = jnp.log(jnp.stack([jnp.maximum(getattr(gains, n), 1e-12) for n in free]))

    def cons(x):
        g = gains.replace(**{n: jnp.exp(x[i]) for i, n in enumerate(free)})
        b = StabilityBounds.full_envelope(g) if bounds is None else bounds
        m = margin_fn(g, b, state)
        return jnp.stack([m["inner_smallest"], m["outer_smallest"]] + [m[k] for k in OBSERVER])

    def smin(x):
        return softmin(cons(x), 0.01)

    vg = jax.jit(jax.value_and_grad(smin))
    mn = jax.jit(lambda x: jnp.min(cons(x)))
    x, history = ascend_then_pull_back(vg, mn, x0, target, iters, step, bisections=20)
    v = float(mn(x))
    new = gains.replace(**{n: jnp.exp(x[i]).astype(jnp.result_type(getattr(gains, n)))
                           for i, n in enumerate(free)})
    ratio = {n: float(jnp.exp(x[i] - x0[i])) for i, n in enumerate(free)}
    return new, dict(smallest=v, feasible=v > 0, ratio=ratio, log_distance=float(jnp.linalg.norm(x - x0)),
                     iterations=len(history))


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5))
def _scan_margins(gains, bounds, names, key, state, full_envelope, logm):
    """The ``key`` margin at gains whose ``names`` are multiplied by exp(logm[i]); logm (m, k)."""
    def one(x):
        g = gains.replace(**{n: getattr(gains, n) * jnp.exp(x[i]) for i, n in enumerate(names)})
        b = StabilityBounds.full_envelope(g) if full_envelope else bounds
        return margin_fn(g, b, state)[key]
    return jax.vmap(one)(logm)


def feasible_intervals(gains, names, what="inner", bounds=None, state="unsaturated", span=1e3, n=121,
                       bisect=40):
    """For each gain in ``names`` (the others as in ``gains``), the values for which ``what`` is
    feasible: ``"inner"`` or ``"outer"`` (that loop's max-min margin > 0) or ``"all"`` (every
    condition, observers included).

    Scans ``n`` log-spaced values over [value/span, value*span], then bisects every sign change
    (``bisect`` halvings in log-gain: a relative accuracy of 2 ln(span)/n / 2^bisect). Returns
    {name: dict}: ``intervals`` [(low, high), ...] in the gain's units, low None / high None where
    the interval reaches the end of the scanned range; ``thresholds`` (every crossing, sorted);
    ``value`` (the gain in ``gains``), ``feasible_at_value``, ``margin_at_value``, ``scanned``.
    One compiled program serves every name and every call with the same settings.

    Margins need not be monotone in a gain (K_q and K_P also enter squared), hence intervals."""
    names = (names,) if isinstance(names, str) else tuple(names)
    bad = [nm for nm in names if nm not in Gains.POSITIVE + Gains.NONNEG]
    if bad or not names:
        raise ValueError(
            f"names must be gains > 0 of Gains, got {bad or names}; valid: {Gains.POSITIVE + Gains.NONNEG}"
        )
    if what not in _WHAT:
        raise ValueError(f"what must be one of {_WHAT}, got {what!r}")
    if not (span > 1 and n >= 3 and bisect >= 0):
        raise ValueError(f"span must be > 1, n >= 3 and bisect >= 0, got span={span}, n={n}, bisect={bisect}")
    validate_inputs(gains, StabilityBounds.full_envelope(gains) if bounds is None else bounds, state)
    gains, b0 = canonical(gains, bounds if bounds is not None else StabilityBounds.full_envelope(gains))
    zero = [nm for nm in names if not float(getattr(gains, nm)) > 0]
    if zero:
        raise ValueError(f"gains {zero} are 0: scanned ranges are multiples of the gain, so it must be > 0")
    dtype = jnp.result_type(gains.alpha1)
    k = len(names)
    scan = functools.partial(_scan_margins, gains, b0, names, _key(what), state, bounds is None)

    def f(X):
        # rows padded (on the host) to a multiple of 8 with the base point: the value at the gains
        # and every bisection (a row per crossing) run one compiled program, whatever the count
        m = X.shape[0]
        return np.asarray(scan(jnp.asarray(np.concatenate([X, np.zeros((-m % 8, k))]), dtype)))[:m]

    t = np.linspace(-np.log(span), np.log(span), n)
    X = np.zeros((k, n, k))
    for i in range(k):
        X[i, :, i] = t
    ys = f(X.reshape(k * n, k)).reshape(k, n)
    at = f(np.zeros((1, k)))[0]
    out = {}
    for i, nm in enumerate(names):
        pos = ys[i] > 0
        idx = np.flatnonzero(pos[1:] != pos[:-1])
        lo, hi, sign_lo = t[idx].copy(), t[idx + 1].copy(), pos[idx]
        for _ in range(bisect if idx.size else 0):
            mid = 0.5 * (lo + hi)
            Xm = np.zeros((mid.size, k))
            Xm[:, i] = mid
            pm = f(Xm) > 0
            move_lo = pm == sign_lo
            lo, hi = np.where(move_lo, mid, lo), np.where(move_lo, hi, mid)
        v0 = float(getattr(gains, nm))
        thresholds = [float(v0 * np.exp(c)) for c in 0.5 * (lo + hi)]
        intervals, low, inside = [], None, bool(pos[0])   # crossings alternate: in, out, in, ...
        for c in thresholds:
            if inside:
                intervals.append((low, c))
            low, inside = c, not inside
        if inside:
            intervals.append((low, None))
        out[nm] = dict(name=nm, what=what, state=state, value=v0, intervals=intervals, thresholds=thresholds,
                       feasible_at_value=bool(at > 0), margin_at_value=float(at), scanned=(v0 / span, v0 * span))
    return out


def sensitivity(gains, bounds=None, state="unsaturated", names=TUNABLE):
    """d(smallest margin of each loop)/d(log gain): which gains a failing loop is limited by."""
    if state not in STATES:
        raise ValueError(f"state must be one of {STATES}, got {state!r}")

    def loops(x):
        g = gains.replace(**{n: jnp.exp(x[i]) for i, n in enumerate(names)})
        b = StabilityBounds.full_envelope(g) if bounds is None else bounds
        m = margin_fn(g, b, state)
        return jnp.stack([m["inner_smallest"], m["outer_smallest"]])

    x = jnp.log(jnp.stack([getattr(gains, n) for n in names]))
    J = jax.jit(jax.jacrev(loops))(x)
    return {loop: {n: float(J[i, j]) for j, n in enumerate(names)} for i, loop in enumerate(("inner", "outer"))}
