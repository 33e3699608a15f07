"""Constant channel commands: the open-loop "controller" for plant tests and open-loop studies."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..params import GainsJSON, as_float, check_finite_leaves
from ..types import pytree
from .registry import ControllerSpec, register_controller

__all__ = ["OpenLoopGains", "open_loop_init", "open_loop_step"]


@pytree
class OpenLoopGains(GainsJSON):
    """Constant channel commands u_c = u (4,)."""

    u: jax.Array

    @classmethod
    def hover(cls, plant):
        """The true plant's hover command (u_t = m g / k_f, no moments)."""
        return cls(u=jnp.stack([plant.hover_throttle, 0.0 * plant.m, 0.0 * plant.m, 0.0 * plant.m]))

    @classmethod
    def default(cls, dtype=None):
        return cls(u=as_float([1.0, 0.0, 0.0, 0.0], dtype))

    def validate(self, nb=0):
        if tuple(np.shape(self.u))[nb:] != (4,):
            raise ValueError(f"OpenLoopGains.u must have shape (4,), got {tuple(np.shape(self.u))}")
        check_finite_leaves("OpenLoopGains", self)
        return self


def open_loop_init(cfg, gains, info, x0, ref0):
    return jnp.zeros((), x0.vel_w.dtype)


def open_loop_step(cfg, gains, info, state, x, ref, t):
    return gains.u + 0.0 * x.vel_w[0], state, {}


register_controller(ControllerSpec("open_loop", open_loop_init, open_loop_step, OpenLoopGains, tunable=(),
                                   description="constant channel commands"))
