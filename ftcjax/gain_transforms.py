"""How a tuner moves a scalar gain: an unconstrained parameter theta and the map to the gain's
admissible set, declared by each gains class (``TRANSFORMS = {field: transform}``; a field not
named there is ``POSITIVE``).

* ``Positive``: gain = exp(theta), for every gain that must stay > 0.
* ``Interval(lo, hi)``: gain = lo + (hi - lo) sigmoid(theta), theta clipped to +-15 so that the
  gain stays strictly inside in float32 too (sigmoid(-15) (hi - lo) ~ 1e-7 (hi - lo)); ``hi``
  itself is admitted as a start and maps just inside. The paper's alpha1 is ``Interval(2/3, 1)``:
  alpha3 = (3 alpha1 - 2)/(2 alpha1 - 1) > 0 needs alpha1 > 2/3 (docs/stability.md 4.2), and
  alpha1 = 1 (BS) is the limit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["Positive", "Interval", "POSITIVE", "transform_of"]


@dataclasses.dataclass(frozen=True)
class Positive:
    def check(self, name, v: float):
        if not v > 0:
            raise ValueError(f"{name} must be > 0 to be tuned (log-parametrised), got {v}")

    def to_theta(self, v):
        return jnp.log(v)

    def to_gain(self, theta, dtype):
        return jnp.exp(theta).astype(dtype)


@dataclasses.dataclass(frozen=True)
class Interval:
    lo: float
    hi: float

    def check(self, name, v: float):
        if not (self.lo < v <= self.hi):
            raise ValueError(f"{name} must be in ({self.lo:.6g}, {self.hi:.6g}] to be tuned, got {v}")

    def to_theta(self, v):
        p = jnp.clip((v - self.lo) / (self.hi - self.lo), 1e-6, 1 - 1e-6)   # hi maps just inside
        return jnp.log(p) - jnp.log1p(-p)

    def to_gain(self, theta, dtype):
        return (self.lo + (self.hi - self.lo) * jax.nn.sigmoid(jnp.clip(theta, -15.0, 15.0))).astype(dtype)


POSITIVE = Positive()


def transform_of(gains_cls, name: str):
    """The transform ``gains_cls`` declares for field ``name`` (``POSITIVE`` by default)."""
    return getattr(gains_cls, "TRANSFORMS", {}).get(name, POSITIVE)
