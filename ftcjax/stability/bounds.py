"""The operating-region bounds the gain conditions depend on (docs/stability.md section 1.5)."""

from __future__ import annotations

import dataclasses
import re

import jax
import numpy as np

from ..params import Gains, NominalCoeffs, PlantParams, as_float, check_finite_leaves
from ..types import is_concrete, pytree

__all__ = ["StabilityBounds"]


@pytree
class StabilityBounds:
    """The bounds the conditions depend on (dynamic leaves, so they can be vmapped).

    F_max: bound on the specific thrust k_t0 u_t (m/s^2); multiplies the thrust-direction cross
      term of Eq. (58).
    C_U: bound on 1/||U_v,d|| (s^2/m), so that ||dR3d/dt|| <= C_U ||dU_v,d/dt|| (Eq. 36). Eq. (31)
      guarantees ||U_v,d|| >= T_bar, hence the full-envelope value 1/T_bar.
    c_dF, c_dM: bounds on ||d Delta_F/dt|| (m/s^3) and ||d Delta_M/dt|| (rad/s^3), Assumption 1;
      used only by the observer conditions (Eq. 17, Lemma 4).

    Three constructors, each a region of operation (what a positive margin then covers):
    ``full_envelope`` (every command the input limits allow), ``band(U_lo, U_hi)`` (the commanded
    specific thrust ||U_v,d|| stays in [U_lo, U_hi]) and ``near_hover`` (the single point
    ||U_v,d|| = g: a linearisation, not a region).
    """

    F_max: jax.Array
    C_U: jax.Array
    c_dF: jax.Array
    c_dM: jax.Array

    @classmethod
    def full_envelope(cls, gains=None, coeffs=None, plant=None, c_dF=1.0, c_dM=1.0):
        """Everything the input limits allow: F_max = k_t0 u_t,max, C_U = 1/T_bar (Eq. 31).

        Defaults: the paper's nominal coefficients and plant limits (k_t0 = 10, u_t,max = 2, so
        F_max = 20 m/s^2) and T_bar of ``gains`` (1 m/s^2 for the paper's gains)."""
        coeffs = NominalCoeffs.paper() if coeffs is None else coeffs
        plant = PlantParams.paper() if plant is None else plant
        T_bar = Gains.paper().T_bar if gains is None else gains.T_bar
        return cls(F_max=as_float(coeffs.kt0 * plant.u_max[..., 0]), C_U=as_float(1.0 / T_bar),
                   c_dF=as_float(c_dF), c_dM=as_float(c_dM))

    @classmethod
    def band(cls, U_lo, U_hi, c_dF=1.0, c_dM=1.0):
        """The commanded specific thrust stays in a band: U_lo <= ||U_v,d|| <= U_hi (m/s^2), so
        F_max = U_hi and C_U = 1/U_lo. ``band(0.8 * 9.81, 1.2 * 9.81)`` is +-20 % around hover."""
        for name, v in (("U_lo", U_lo), ("U_hi", U_hi)):
            if is_concrete(v) and not (np.all(np.isfinite(np.asarray(v))) and np.all(np.asarray(v) > 0)):
                raise ValueError(f"StabilityBounds.band: {name} must be a finite number > 0 (m/s^2), got {v!r}")
        if is_concrete(U_lo) and is_concrete(U_hi) and not np.all(np.asarray(U_lo) <= np.asarray(U_hi)):
            raise ValueError(f"StabilityBounds.band: U_lo must be <= U_hi, got U_lo={U_lo!r}, U_hi={U_hi!r}")
        return cls(F_max=as_float(U_hi), C_U=as_float(1.0 / as_float(U_lo)), c_dF=as_float(c_dF), c_dM=as_float(c_dM))

    @classmethod
    def near_hover(cls, g=9.81, c_dF=1.0, c_dM=1.0):
        """Linearised at hover: k_t0 u_t = ||U_v,d|| = g, so F_max = g and C_U = 1/g
        (``band(g, g)``)."""
        return cls.band(g, g, c_dF, c_dM)

    @classmethod
    def named(cls, name, gains=None, g=9.81):
        """The bound sets by name, from the narrowest to the widest: ``near_hover``, ``band10``,
        ``band20``, ``band40`` (the commanded thrust within +-10, 20, 40 % of hover) and
        ``full_envelope``; also ``bandNN`` for any whole percent NN in 1..99 (``band_fraction``),
        the steps of a continuation from one band to a wider one."""
        if name == "full_envelope":
            return cls.full_envelope(gains)
        if name == "near_hover":
            return cls.near_hover(g)
        frac = band_fraction(name)
        if frac is not None:
            return cls.band((1 - frac) * g, (1 + frac) * g)
        raise ValueError(f"bound set must be {BOUND_SETS_HELP}, got {name!r}")

    def validate(self):
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            nonneg = f.name in ("c_dF", "c_dM")
            if is_concrete(x) and not np.all(np.asarray(x) >= 0 if nonneg else np.asarray(x) > 0):
                raise ValueError(f"StabilityBounds.{f.name} must be {'>= 0' if nonneg else '> 0'}, "
                                 f"got {np.asarray(x)}")
        check_finite_leaves("StabilityBounds", self)
        return self

    def to_dict(self):
        return {f.name: float(np.asarray(getattr(self, f.name))) for f in dataclasses.fields(self)}


# The named bound sets (the frontier's points); ``bandNN`` names any other band around hover.
BOUND_SETS = ("full_envelope", "near_hover", "band10", "band20", "band40")
BOUND_SETS_HELP = f"one of {BOUND_SETS} or bandNN (+-NN % of hover thrust, NN a whole number in 1..99)"


def band_fraction(name) -> float | None:
    """The half-width (a fraction of hover thrust) of the band named ``bandNN`` (NN a whole
    number in 1..99, no leading zero), or None for any other name."""
    m = re.fullmatch(r"band([1-9][0-9]?)", name) if isinstance(name, str) else None
    return int(m.group(1)) / 100 if m else None


def margin_bounds(name, gains):
    """The ``bounds`` argument of the margin functions (``margins``, ``smallest_margin``) for the
    bound set ``name``: None for ``full_envelope``, so that the margins take the envelope from the
    gains they evaluate (T_bar included, and differentiably), else ``StabilityBounds.named(name, gains)``."""
    return None if name == "full_envelope" else StabilityBounds.named(name, gains)


def is_bound_set(name) -> bool:
    """Whether ``StabilityBounds.named`` takes ``name``."""
    return name in BOUND_SETS or band_fraction(name) is not None
