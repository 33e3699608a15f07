"""Fixed-step integrators of the plant over one control step, as objects that know their order,
their number of evaluations and the distinct times at which they evaluate the right-hand side.

``SimConfig.integrator`` names one of ``INTEGRATORS``; the engine asks the object both for the
step and for its stage times (where the wind is evaluated once per distinct time), so the two can
never disagree. The quaternion is renormalised after each step. Errors on the paper's cases:
docs/performance.md; each integrator's order is tested against an analytic solution
(tests/test_model.py).
"""

from __future__ import annotations

import dataclasses

import jax

from . import quaternion as quat
from .types import PlantState

__all__ = ["Integrator", "Euler", "Heun", "RK4", "INTEGRATORS", "get_integrator", "integrate"]


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


@dataclasses.dataclass(frozen=True)
class Integrator:
    """One explicit fixed-step scheme. ``order``: global order of accuracy; ``evaluations``:
    right-hand-side evaluations per step."""

    name: str
    order: int
    evaluations: int

    def stage_times(self, t, dt) -> tuple:
        """The distinct times at which ``step`` evaluates f (stage input i is for the i-th)."""
        raise NotImplementedError

    def increment(self, g, t, x, dt):
        """x(t + dt) before renormalisation; ``g(tt, xx, i)`` evaluates f at distinct time i."""
        raise NotImplementedError

    def step(self, f, t, x: PlantState, dt, stage_inputs=None) -> PlantState:
        """One step of dx/dt = f(t, x) (or f(t, x, stage_inputs[i]) with inputs precomputed at
        ``stage_times``), quaternion renormalised."""
        if stage_inputs is None:
            g = lambda tt, xx, i: f(tt, xx)  # noqa: E731
        else:
            g = lambda tt, xx, i: f(tt, xx, stage_inputs[i])  # noqa: E731
        x1 = self.increment(g, t, x, dt)
        return x1.replace(quat=quat.normalize(x1.quat))


@dataclasses.dataclass(frozen=True)
class Euler(Integrator):
    """Forward Euler: first order, one evaluation."""

    name: str = "euler"
    order: int = 1
    evaluations: int = 1

    def stage_times(self, t, dt):
        return (t,)

    def increment(self, g, t, x, dt):
        return _axpy(dt, g(t, x, 0), x)


@dataclasses.dataclass(frozen=True)
class Heun(Integrator):
    """Heun's trapezoid: second order, two evaluations (at t and t + dt)."""

    name: str = "heun"
    order: int = 2
    evaluations: int = 2

    def stage_times(self, t, dt):
        return (t, t + dt)

    def increment(self, g, t, x, dt):
        k1 = g(t, x, 0)
        k2 = g(t + dt, _axpy(dt, k1, x), 1)
        return _axpy(dt, jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), k1, k2), x)


@dataclasses.dataclass(frozen=True)
class RK4(Integrator):
    """Classical Runge-Kutta: fourth order, four evaluations at three distinct times."""

    name: str = "rk4"
    order: int = 4
    evaluations: int = 4

    def stage_times(self, t, dt):
        return (t, t + 0.5 * dt, t + dt)

    def increment(self, g, t, x, dt):
        k1 = g(t, x, 0)
        k2 = g(t + 0.5 * dt, _axpy(0.5 * dt, k1, x), 1)
        k3 = g(t + 0.5 * dt, _axpy(0.5 * dt, k2, x), 1)
        k4 = g(t + dt, _axpy(dt, k3, x), 2)
        incr = jax.tree_util.tree_map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) / 6.0, k1, k2, k3, k4)
        return _axpy(dt, incr, x)


INTEGRATORS = {i.name: i for i in (RK4(), Heun(), Euler())}


def get_integrator(method) -> Integrator:
    """The integrator a name (``INTEGRATORS``) or an ``Integrator`` object denotes."""
    if isinstance(method, Integrator):
        return method
    try:
        return INTEGRATORS[method]
    except (KeyError, TypeError):
        raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)} or an Integrator, got {method!r}") from None


def integrate(f, t, x: PlantState, dt, method="rk4", stage_inputs=None) -> PlantState:
    """One fixed step of ``dx/dt = f(t, x)`` with the named integrator (``Integrator.step``)."""
    return get_integrator(method).step(f, t, x, dt, stage_inputs)
