"""Unconstrained parameters <-> gains, with the admissible set built in.

Each field's map is the one its gains class declares (``ftcjax.gain_transforms``): every
positive gain is ``exp(theta)``; the paper's alpha1 is ``2/3 + (1/3) sigmoid(theta)``, so that
2/3 < alpha1 < 1 holds by construction.
Works for any gains pytree: fields named in ``names`` (a controller's ``ControllerSpec.tunable``) are tuned, the
rest are kept from the base. Usable inside jit with a traced base (the checks run on concrete
values only).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ftcjax.controllers.paper import PAPER_TUNED
from ftcjax.gain_transforms import transform_of
from ftcjax.types import is_concrete

__all__ = ["PAPER_TUNED", "GROUPS", "Parametrization"]

GROUPS = {"tracking": ("K_P", "K_V", "K_q", "K_omega"), "observer": ("K_1d", "K_2d", "K_3d", "K_4d"),
          "filter": ("K_Vf", "K_gamma", "K_omegaf"), "anti_windup": ("K_chit", "K_chitf", "K_chiM", "K_chiMf"),
          "exponent": ("alpha1",)}

@dataclasses.dataclass(frozen=True)
class Parametrization:
    """theta (len(names),) <-> gains. ``base`` supplies the untuned fields and the dtype."""

    base: object
    names: tuple

    def __post_init__(self):
        fields = {f.name for f in dataclasses.fields(self.base)}
        bad = [n for n in self.names if n not in fields]
        if bad:
            raise ValueError(f"names {bad} are not fields of {type(self.base).__name__}; valid: {sorted(fields)}")
        if not self.names:
            raise ValueError(f"{type(self.base).__name__} has no tunable gains")
        for n in self.names:
            v = getattr(self.base, n)
            if np.shape(v) != ():
                raise ValueError(f"only scalar gains can be tuned, {n} has shape {np.shape(v)}")
            if is_concrete(v):
                transform_of(type(self.base), n).check(n, float(v))

    def to_theta(self, gains):
        cls = type(self.base)
        return jnp.stack([transform_of(cls, n).to_theta(jnp.asarray(getattr(gains, n))) for n in self.names])

    def to_gains(self, theta):
        dtype = jnp.asarray(getattr(self.base, self.names[0])).dtype
        cls = type(self.base)
        return self.base.replace(**{n: transform_of(cls, n).to_gain(theta[i], dtype) for i, n in enumerate(self.names)})
