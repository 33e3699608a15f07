"""Unconstrained parameters <-> gains, with the admissible set built in.

Every positive gain is ``exp(theta)``; alpha1 is ``2/3 + (1/3) sigmoid(theta)``, so that
2/3 < alpha1 < 1 holds by construction (alpha3 = (3 alpha1 - 2)/(2 alpha1 - 1) > 0 needs
alpha1 > 2/3, docs/stability.md 4.2; alpha1 = 1, the BS variant, is the limit). Works for any
gains pytree: fields named in ``names`` (a controller's ``ControllerSpec.tunable``) are tuned, the
rest are kept from the base. Usable inside jit with a traced base (the checks run on concrete
values only).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ftcjax.controllers.paper import PAPER_TUNED
from ftcjax.types import is_concrete

__all__ = ["PAPER_TUNED", "GROUPS", "Parametrization"]

GROUPS = {"tracking": ("K_P", "K_V", "K_q", "K_omega"), "observer": ("K_1d", "K_2d", "K_3d", "K_4d"),
          "filter": ("K_Vf", "K_gamma", "K_omegaf"), "anti_windup": ("K_chit", "K_chitf", "K_chiM", "K_chiMf"),
          "exponent": ("alpha1",)}

_A_LO, _A_SPAN = 2.0 / 3.0, 1.0 / 3.0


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
            if not is_concrete(v):
                continue
            if n == "alpha1":
                if not (_A_LO < float(v) <= 1.0):
                    raise ValueError(f"alpha1 must be in (2/3, 1] to be tuned, got {float(v)}")
            elif not float(v) > 0:
                raise ValueError(f"{n} must be > 0 to be tuned (log-parametrised), got {float(v)}")

    def to_theta(self, gains):
        out = []
        for n in self.names:
            v = jnp.asarray(getattr(gains, n))
            if n == "alpha1":
                p = jnp.clip((v - _A_LO) / _A_SPAN, 1e-6, 1 - 1e-6)   # alpha1 = 1 maps just inside
                out.append(jnp.log(p) - jnp.log1p(-p))
            else:
                out.append(jnp.log(v))
        return jnp.stack(out)

    def to_gains(self, theta):
        dtype = jnp.asarray(getattr(self.base, self.names[0])).dtype
        ch = {}
        for i, n in enumerate(self.names):
            if n == "alpha1":   # clip: sigmoid(-15) * 1/3 = 1e-7 keeps alpha1 > 2/3 in float32 too
                ch[n] = (_A_LO + _A_SPAN * jax.nn.sigmoid(jnp.clip(theta[i], -15.0, 15.0))).astype(dtype)
            else:
                ch[n] = jnp.exp(theta[i]).astype(dtype)
        return self.base.replace(**ch)
