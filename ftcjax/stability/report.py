"""``check``: which conditions hold, which fail, and by how much, with the saturating state reported
beside the verdict (docs/stability.md 1.3-1.4)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .bounds import StabilityBounds
from .margins import EXPONENT, GAIN_OF, OBSERVER, STATES, canonical, margins, validate_inputs
from .solver import relative, softmin, solve_weights
from .terms import INNER, LOOPS, OUTER

__all__ = ["StabilityReport", "check"]


@jax.jit
def _leave_one_out(gains, bounds):
    """Max-min of each loop with each of its conditions left out in turn, in both states:
    {state: {loop: (n,) array}}. A condition whose removal makes its loop feasible is one the
    loop fails on (docs/stability.md 1.3)."""
    out = {}
    for state in STATES:
        sat = state == "saturating"
        out[state] = {}
        for name, loop in LOOPS.items():
            masks = ~jnp.eye(len(loop.names), dtype=bool)

            def one(mask, loop=loop, sat=sat):
                z = solve_weights(loop, gains, bounds, sat, mask)
                return softmin(relative(loop, gains, bounds, z, sat, mask))

            out[state][name] = jax.vmap(one)(masks)
    return out


def _named_failures(m, loo, state):
    out = []
    for name, loop in LOOPS.items():
        if m[f"{name}_smallest"] > 0:
            continue
        named = [k for k, v in zip(loop.names, loo[state][name], strict=True) if v > 0]
        out += [f"{k}[{state}]" for k in (named or loop.names)]
    return out


@dataclasses.dataclass(frozen=True)
class StabilityReport:
    """Result of ``check``.

    ok: the verdict, in the unsaturated state: both loops are feasible (a common choice of weights
      makes every condition of Eq. 52 and of Eq. 62 positive) and every observer and exponent
      condition holds.
    failing: what ``ok`` fails on: the conditions a failing loop fails on, ``"C_qv[unsaturated]"``
      style (those whose removal alone would make their loop feasible; all of the loop's
      conditions when no single removal does), then the failing observer and exponent conditions.
    saturating_ok, saturating_failing: the same for the saturating state, reported beside the
      verdict and not part of it (docs/stability.md 1.4), with the printed sign of f_chi_t noted.
    loops: the smooth max-min relative margin of each loop, ``"inner[unsaturated]"`` style.
    margins: {state: margins dict (floats / lists)} at the max-min weights. bounds: the bounds.
    """

    ok: bool
    failing: tuple
    saturating_ok: bool
    saturating_failing: tuple
    loops: dict
    margins: dict
    bounds: dict
    notes: tuple

    def __bool__(self):
        return self.ok

    def to_dict(self):
        return dataclasses.asdict(self)

    def __str__(self):
        b = self.bounds
        lines = [f"stability check: {'OK' if self.ok else 'FAILS'} (unsaturated state; saturating state: "
                 f"{'OK' if self.saturating_ok else 'fails'})"
                 f"  (F_max={b['F_max']:.4g} m/s^2, C_U={b['C_U']:.4g} s^2/m, "
                 f"c_dF={b['c_dF']:.3g}, c_dM={b['c_dM']:.3g})"]
        lines.append(f"  {'condition':<12} {'gain':<34} " + "  ".join(f"{s:>22}" for s in STATES))
        for k in INNER + OUTER:
            cells = []
            for s in STATES:
                m = self.margins[s]
                cells.append(f"{m[k]:>10.4g} ({m[k + '/gain']:>+8.3f})")
            eq = "Eq.52" if k in INNER else "Eq.62"
            lines.append(f"  {k:<12} {GAIN_OF[k]:<34} " + "  ".join(f"{c:>22}" for c in cells)
                         + f"  {eq}")
        m = self.margins["unsaturated"]
        for k in OBSERVER + EXPONENT:
            lines.append(f"  {k:<12} {'(relative)':<34} {m[k]:>+10.4f}")
        lines.append("  max-min per loop: " + ", ".join(f"{k}={v:+.4f}" for k, v in self.loops.items()))
        if self.failing:
            lines.append("  failing: " + ", ".join(self.failing))
        if self.saturating_failing:
            lines.append("  saturating state (not in the verdict) fails: " + ", ".join(self.saturating_failing))
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def check(gains, bounds=None, f_chi_t_sign=-1):
    """Check ``gains`` against every condition; the verdict ``ok`` is the unsaturated state, the
    saturating state is reported beside it (``saturating_ok``, ``saturating_failing``).

    ``check(Gains.paper())`` uses the full-envelope bounds. ``f_chi_t_sign`` names the reading of
    f_chi_t (docs/readings.md, the sign of the cross term of Eq. 30): the conditions are derived
    for the proof-consistent -1; with the printed +1 the saturating-state thrust channel keeps a
    cross term ||V_e||^((2-a)/a) |U_t1| of degree 3 - alpha1 that no gain condition dominates, and
    the report says so.
    """
    if f_chi_t_sign not in (1, -1):
        raise ValueError(f"f_chi_t_sign must be +1 (printed) or -1 (proof-consistent), got {f_chi_t_sign!r}")
    if bounds is None:
        bounds = StabilityBounds.full_envelope(gains)
    validate_inputs(gains, bounds, "unsaturated")
    gains, bounds = canonical(gains, bounds)
    out, loops = {}, {}
    for s in STATES:
        out[s] = {k: np.asarray(v).tolist() for k, v in margins(gains, bounds, s).items()}
        for name in LOOPS:
            loops[f"{name}[{s}]"] = out[s][f"{name}_smallest"]
    loo = None
    if any(v <= 0 for v in loops.values()):
        loo = jax.tree_util.tree_map(np.asarray, _leave_one_out(gains, bounds))
    m = out["unsaturated"]
    extra = [k for k in OBSERVER if not m[k] > 0]
    extra += [k for k in EXPONENT if not (m[k] >= 0 if k == "alpha1<=1" else m[k] > 0)]
    failing = _named_failures(m, loo, "unsaturated") + extra
    sat_failing = _named_failures(out["saturating"], loo, "saturating") + extra
    notes = []
    if f_chi_t_sign == 1:
        notes.append("f_chi_t_sign=+1 (printed Eq. 30): in the saturating state the thrust "
                     "cross term does not cancel (docs/readings.md); C_Ve/C_xi_t[saturating] assume "
                     "the proof-consistent sign")
        sat_failing.append("f_chi_t_sign=+1[saturating]")
    return StabilityReport(ok=not failing, failing=tuple(failing), saturating_ok=not sat_failing,
                           saturating_failing=tuple(sat_failing), loops=loops, margins=out,
                           bounds=bounds.to_dict(), notes=tuple(notes))
