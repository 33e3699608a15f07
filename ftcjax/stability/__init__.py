"""The gain conditions of Theorems 6 and 7 (Eq. 52 and 62) as computed, differentiable margins.

The paper states its conditions as C > 0 for nine constants C = gain - sum of "proper constants
produced by inequality transformations" and never gives those constants. ``docs/stability.md``
redoes both proofs and derives every constant from Lemma 1 (Young's inequality) applied to a named
cross term with an explicit splitting weight, or from a stated derivative bound. This package
evaluates them:

* ``terms``: the tables (Lyapunov parts with their free weights, conditions, cross terms and the
  derivative bounds that give their coefficients);
* ``solver``: the max-min over the log-weights (a concave problem, damped Newton);
* ``margins``: ``margins``, ``smallest_margin``, ``margin_on`` (on a named bound set) and
  ``margin_fn`` (the traceable core for your own jit/vmap/grad);
* ``report``: ``check`` and ``StabilityReport``;
* ``search``: ``nearest_feasible``, ``feasible_intervals`` (the range of one gain over which a
  loop holds), ``sensitivity``;
* ``bounds``: ``StabilityBounds`` (``full_envelope``, ``band``, ``near_hover``).

Conventions (docs/stability.md):

* Every part of each Lyapunov function carries a free weight, except that parts whose cross terms
  must cancel share one; each cross term has one Young weight, shared by the two conditions it
  feeds. The weights of each loop maximise the smallest relative margin (C / gain) of that loop;
  every margin is concave in the log-weights, and the weights are held fixed (stop-gradient) when
  differentiating with respect to the gains (Danskin's theorem: the exact gradient of the smooth
  max-min).
* Two states of the anti-windup systems: ``"unsaturated"`` (U_t1 = U_M1 = 0; the default and the
  verdict of ``check``) and ``"saturating"`` (an input clipped; reported beside the verdict).
"""

from .bounds import BOUND_SETS, BOUND_SETS_HELP, StabilityBounds, band_fraction, is_bound_set, margin_bounds
from .margins import EXPONENT, GAIN_OF, OBSERVER, STATES, margin_fn, margin_on, margins, smallest_margin
from .report import StabilityReport, check
from .search import TUNABLE, ascend_then_pull_back, feasible_intervals, nearest_feasible, sensitivity
from .solver import TAU
from .terms import INNER, LOOPS, OUTER

__all__ = ["StabilityBounds", "StabilityReport", "margins", "margin_fn", "check", "smallest_margin",
           "nearest_feasible", "ascend_then_pull_back", "feasible_intervals", "sensitivity", "INNER", "OUTER",
           "OBSERVER", "EXPONENT", "STATES", "TAU", "TUNABLE", "GAIN_OF", "LOOPS", "BOUND_SETS",
           "BOUND_SETS_HELP", "band_fraction", "is_bound_set", "margin_bounds", "margin_on"]
