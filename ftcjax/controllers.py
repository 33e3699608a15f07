"""The registry of controllers the engine can run, by name.

A controller is a pair of pure functions over its own state pytree, plus the class of its gains:

    init(cfg, gains, coeffs, plant, x0, ref0) -> state
    step(cfg, gains, coeffs, plant, state, x, ref, t) -> (u_c (4,), next state, diagnostics dict)

``u_c`` are the channel commands (u_t, u_phi, u_theta, u_psi) before the saturation of Eq. (10),
which the engine applies. ``plant`` is passed for its input limits only; a controller must use
nothing else of the true plant. Register your own with ``register_controller``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from .controller import PAPER_VARIANTS, paper_init, paper_step
from .params import Gains, _arr
from .types import pytree

__all__ = ["ControllerSpec", "CONTROLLERS", "register_controller", "get_controller",
           "OpenLoopGains"]


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    name: str
    init: Callable
    step: Callable
    gains_cls: type
    description: str = ""


CONTROLLERS: dict[str, ControllerSpec] = {}


def register_controller(spec: ControllerSpec) -> ControllerSpec:
    CONTROLLERS[spec.name] = spec
    return spec


def get_controller(name: str) -> ControllerSpec:
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {sorted(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name]


_DESCRIPTIONS = {
    "proposed": "finite-time backstepping with observers and anti-windup (Eq. 24-43)",
    "bs": "the same law with alpha1 = 1 (traditional backstepping / DSC, Remark 8)",
    "no_do": "proposed without disturbance observers (Delta_hat = 0)",
    "no_aux": "proposed without auxiliary anti-windup systems (xi = 0)",
}
for _v in PAPER_VARIANTS:
    register_controller(ControllerSpec(_v, paper_init, paper_step, Gains, _DESCRIPTIONS[_v]))


@pytree
class OpenLoopGains:
    """Constant channel commands u_c = u (4,) (for plant tests and open-loop studies)."""

    u: jax.Array

    @classmethod
    def hover(cls, plant):
        return cls(u=jnp.stack([plant.hover_throttle, 0.0 * plant.m, 0.0 * plant.m, 0.0 * plant.m]))

    @classmethod
    def default(cls, dtype=None):
        return cls(u=_arr([1.0, 0.0, 0.0, 0.0], dtype))

    def validate(self, nb=0):
        import numpy as np
        if tuple(np.shape(self.u))[nb:] != (4,):
            raise ValueError(f"OpenLoopGains.u must have shape (4,), got {tuple(np.shape(self.u))}")
        return self


def _ol_init(cfg, gains, coeffs, plant, x0, ref0):
    return jnp.zeros((), x0.vel_w.dtype)


def _ol_step(cfg, gains, coeffs, plant, state, x, ref, t):
    return gains.u + 0.0 * x.vel_w[0], state, {}


register_controller(ControllerSpec("open_loop", _ol_init, _ol_step, OpenLoopGains,
                                   "constant channel commands"))
