"""Actuator faults in the true plant: a per-motor loss of effectiveness from an onset time.

``FaultParams(effectiveness (4,), onset ())``: from ``onset`` (s) motor i produces
``effectiveness[i]`` (in [0, 1]) of the thrust and reaction torque its lagged throttle would
(Eq. 9, 68). The controller is not told (``ControllerInfo`` holds only nominal values); it sees
the fault through the measured state. ``Scenario.faults = None`` (the default) is a healthy plant.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .params import as_float, check_finite_leaves
from .types import is_concrete, pytree

__all__ = ["FaultParams", "effective_throttles"]


@pytree
class FaultParams:
    effectiveness: jax.Array
    onset: jax.Array

    @classmethod
    def motor(cls, motor: int, effectiveness: float, onset: float, dtype=None):
        """Motor ``motor`` (0..3: front-right, front-left, rear-left, rear-right) at
        ``effectiveness`` from ``onset`` s, the others healthy."""
        if motor not in (0, 1, 2, 3):
            raise ValueError(f"FaultParams.motor: motor must be 0, 1, 2 or 3, got {motor!r}")
        e = np.ones(4)
        e[motor] = effectiveness
        return cls(effectiveness=as_float(e, dtype), onset=as_float(onset, dtype)).validate()

    def validate(self, nb=0):
        if tuple(np.shape(self.effectiveness))[nb:] != (4,) or tuple(np.shape(self.onset))[nb:] != ():
            raise ValueError(f"FaultParams: effectiveness must have shape (4,) and onset (), got "
                             f"{np.shape(self.effectiveness)} and {np.shape(self.onset)}")
        e = self.effectiveness
        if is_concrete(e) and not np.all((np.asarray(e) >= 0) & (np.asarray(e) <= 1)):
            raise ValueError(f"FaultParams.effectiveness must be in [0, 1], got {np.asarray(e)}")
        check_finite_leaves("FaultParams", self)
        return self


def effective_throttles(faults, t, u_a):
    """The throttles that produce thrust: u_a scaled by the effectiveness once t >= onset."""
    if faults is None:
        return u_a
    return jnp.where(t >= faults.onset, faults.effectiveness * u_a, u_a)
