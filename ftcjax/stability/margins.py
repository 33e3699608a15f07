"""Every margin of Eq. (52), (62), the observer conditions (Eq. 17) and the exponent conditions,
at the max-min weights; differentiable with respect to gains and bounds (Danskin)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..params import Gains
from ..types import is_concrete, tree_cast
from .bounds import StabilityBounds, margin_bounds
from .solver import relative, softmin, solve_weights
from .terms import INNER, LOOPS, OUTER, loop_margins

__all__ = ["margins", "smallest_margin", "margin_fn", "OBSERVER", "EXPONENT", "STATES", "GAIN_OF",
           "validate_inputs", "canonical"]

OBSERVER = ("obs_F_k2", "obs_F_k1", "obs_M_k2", "obs_M_k1")  # Eq. (17) for DOs (21), (22)
EXPONENT = ("alpha1>1/2", "alpha1<=1", "alpha3>0")  # Remark 8, Eq. (33); docs/stability.md 4.2
STATES = ("unsaturated", "saturating")

# Which gain each condition is a margin of (the denominator of the relative margin).
GAIN_OF = {c.name: c.gain_name for loop in LOOPS.values() for c in loop.conditions}


def _observer(g, b):
    """Eq. (17) for each observer: k2 > 2 c, k1 > 3 c / sqrt(k2 - c); relative, finite everywhere."""
    out = {}
    for tag, k1, k2, c in (("F", g.K_1d, g.K_2d, b.c_dF), ("M", g.K_3d, g.K_4d, b.c_dM)):
        out[f"obs_{tag}_k2"] = (k2 - 2 * c) / k2
        out[f"obs_{tag}_k1"] = (k1 * jnp.sqrt(jnp.maximum(k2 - c, 0.0)) - 3 * c) / (k1 * jnp.sqrt(k2))
    return out


def _exponent(g):
    a = g.alpha1
    # alpha3 = (3 alpha1 - 2)/(2 alpha1 - 1) > 0 is alpha1 > 2/3, which section 3.5 needs too
    return {"alpha1>1/2": (a - 0.5) / 0.5, "alpha1<=1": 1.0 - a, "alpha3>0": (3 * a - 2) / (2 * a - 1)}


def validate_inputs(gains, bounds, state):
    if not isinstance(gains, Gains):
        raise TypeError(f"gains must be ftcjax.Gains, got {type(gains).__name__}")
    for f in dataclasses.fields(gains):
        x = getattr(gains, f.name)
        want = (3,) if f.name == "xi_M0" else ()
        if jnp.shape(x) != want:
            raise ValueError(f"gains.{f.name} must have shape {want} (vmap margins for batches), "
                             f"got {jnp.shape(x)}")
    gains.validate()
    if not isinstance(bounds, StabilityBounds):
        raise TypeError(f"bounds must be StabilityBounds, got {type(bounds).__name__}")
    bounds.validate()
    if state not in STATES:
        raise ValueError(f"state must be one of {STATES}, got {state!r}")


def canonical(gains, bounds):
    """One float dtype (that of alpha1) and no weak types, so that jit compiles once."""
    dtype = jnp.asarray(gains.alpha1).dtype
    return tree_cast((gains, bounds), dtype)


def margin_fn(gains, bounds, state="unsaturated"):
    """The traceable core of ``margins`` (no validation, no jit): use it inside your own jit,
    vmap or grad (``jax.vmap(lambda g: margin_fn(g, b)["smallest"])``)."""
    saturating = state == "saturating"
    out = {}
    for name, loop in LOOPS.items():
        # The weights are an argmax held fixed (Danskin): solve on stop-gradient inputs, so that
        # differentiating margins never traces derivatives of the Newton solver itself.
        sg = jax.lax.stop_gradient
        z = solve_weights(loop, sg(gains), sg(bounds), saturating)
        C, gn, gam = loop_margins(loop, gains, bounds, z, saturating)
        for k in loop.names:
            out[k] = C[k]
            out[f"{k}/gain"] = C[k] / gn[k]
        nt = len(loop.terms)
        out[f"{name}_young_weights"] = jnp.exp(z[:nt])
        out[f"{name}_part_weights"] = jnp.concatenate([jnp.ones_like(z[:1]), jnp.exp(z[nt:])])
        out.update({f"{name}:{k}": v * jnp.ones_like(gains.alpha1) for k, v in gam.items()})
        out[f"{name}_smallest"] = softmin(relative(loop, gains, bounds, z, saturating))
    out.update(_observer(gains, bounds))
    out.update(_exponent(gains))
    rel = [out["inner_smallest"], out["outer_smallest"]] + [out[k] for k in OBSERVER]
    out["smallest"] = jnp.min(jnp.stack(rel))
    return out


_margins_jit = jax.jit(margin_fn, static_argnums=2)


def margins(gains, bounds=None, state="unsaturated"):
    """Every margin of Eq. (52), (62), the observer conditions (17) and the exponent conditions.

    gains: ``Gains`` (unbatched; ``jax.vmap`` for batches). bounds: ``StabilityBounds``
    (default ``StabilityBounds.full_envelope(gains)``). state: "unsaturated" (default: no input
    saturates, U_t1 = U_M1 = 0) or "saturating" (docs/stability.md 1.4 says why the first is the
    default).

    Returns a dict of scalars: ``C_qv, C_omega_f, C_omega_e, C_xi`` (Eq. 52), ``C_Pe, C_Vef,
    C_Ve, C_xi_t, C_gamma_e`` (Eq. 62) in the units of their gains; the same divided by their gain
    (``"C_qv/gain"``, ...); the observer conditions ``obs_F_k2, obs_F_k1, obs_M_k2, obs_M_k1``
    (relative, > 0 means Eq. 17 holds); the exponent conditions; every gamma (``"inner:gamma_q1"``,
    ...), the chosen Young weights and Lyapunov part weights (``"inner_young_weights"``,
    ``"inner_part_weights"``, ...), ``inner_smallest``/``outer_smallest`` (smooth max-min of the
    relative margins of each loop) and ``smallest`` (the least of those and the observer margins:
    the quantity to keep positive when tuning). Differentiable with respect to gains and bounds.
    """
    if bounds is None:
        bounds = StabilityBounds.full_envelope(gains)
    if not is_concrete(gains.alpha1):
        if state not in STATES:
            raise ValueError(f"state must be one of {STATES}, got {state!r}")
        return margin_fn(gains, bounds, state)
    validate_inputs(gains, bounds, state)
    gains, bounds = canonical(gains, bounds)
    return _margins_jit(gains, bounds, state)


def smallest_margin(gains, bounds=None, state="unsaturated"):
    """The smooth max-min relative margin (differentiable; > 0 implies every condition holds)."""
    return margins(gains, bounds, state)["smallest"]


def margin_on(gains, name, state="unsaturated") -> float:
    """The smallest relative margin of Eq. 17/52/62 of ``gains`` on the bound set ``name``
    (``margin_bounds``: the full envelope reads T_bar from the gains), as a Python float."""
    return float(smallest_margin(gains, margin_bounds(name, gains), state))


__all__ += ["INNER", "OUTER"]
