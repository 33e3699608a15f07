"""The registry of controllers the engine can run, by name, and what a controller is told.

A controller is data, a ``ControllerSpec``: two pure functions over its own state pytree,

    init(cfg, gains, info, x0, ref0) -> state
    step(cfg, gains, info, state, x, ref, t) -> (u_c (4,), next state, diagnostics dict)

the class of its gains, its default gains, the names the tuner may change, and optionally a
constraint the tuner must keep (the stability margins of the paper's law). ``u_c`` are the
channel commands (u_t, u_phi, u_theta, u_psi) before the saturation of Eq. (10), which the engine
applies. ``x`` is the measured plant state (``PlantState``), ``ref`` the reference sample
(``RefSample``), ``t`` the time.

``info`` (``ControllerInfo``) is everything a real controller knows of the vehicle: the nominal
coefficients of Eq. (12)-(14), the channel input limits of Eq. (10) and gravity. The true
plant's parameters (mass, inertia, thrust coefficient, motor lag) never reach a controller: they
act only through the measured state.

Variants of one law are different specs over the same functions (``functools.partial`` with a
static variant), never checks of the controller's name.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

from ..types import pytree

__all__ = ["ControllerSpec", "ControllerInfo", "CONTROLLERS", "register_controller", "unregister_controller",
           "get_controller", "controller_label"]


@pytree
class ControllerInfo:
    """What a controller is told (dynamic leaves: vmapped with the scenarios).

    kt0: nominal thrust coefficient k_t0 (Eq. 12).  K_omega0: (3,) nominal (k_phi0, k_theta0,
    k_psi0) (Eq. 13-14).  J0: (3,) nominal diagonal inertia (``NominalCoeffs.J0``).
    u_min, u_max: (4,) channel limits (Eq. 10).  g: gravity, m/s^2."""

    kt0: jax.Array
    K_omega0: jax.Array
    J0: jax.Array
    u_min: jax.Array
    u_max: jax.Array
    g: jax.Array

    @classmethod
    def from_scenario(cls, sc):
        """The controller's view of a (single-sample) ``Scenario``: its nominal coefficients,
        its plant's input limits and gravity."""
        return cls(kt0=jnp.asarray(sc.coeffs.kt0), K_omega0=sc.coeffs.K_omega0, J0=sc.coeffs.J0,
                   u_min=sc.plant.u_min,
                   u_max=sc.plant.u_max, g=jnp.asarray(sc.plant.g))


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A controller, by name.

    name: the ``SimConfig.controller`` value.  init, step: see the module docstring.
    gains_cls: the class of its gains pytree; its ``default(dtype=None)`` classmethod gives the
      controller's default gains (``default_gains``), its ``from_dict``/``to_json`` read and write
      them (``ftcjax.params.GainsJSON``).
    tunable: the (scalar, positive unless ``alpha1``) gain fields the tuner changes.
    constraint: ``None``, or ``(gains, bounds, state) -> (k,)`` relative margins that must stay
      >= the tuner's floor (``bounds``: ``stability.StabilityBounds`` or None for the full
      envelope; ``state``: "unsaturated" or "saturating"). description: one line.
    options: the controller's own static options bound into init/step (hashable; e.g. the paper
      law's ``PaperVariant``), so that they live in the spec, not in ``SimConfig``.
    configure: ``(**options) -> ControllerSpec``, the same controller with other options (the
      tuner applies its training surrogate through it); None if it has none.
    """

    name: str
    init: Callable
    step: Callable
    gains_cls: type
    tunable: tuple
    constraint: Optional[Callable] = None
    description: str = ""
    options: Any = None
    configure: Optional[Callable] = None

    def __post_init__(self):
        if not (isinstance(self.name, str) and self.name):
            raise ValueError(f"ControllerSpec.name must be a non-empty string, got {self.name!r}")
        for f in ("init", "step"):
            if not callable(getattr(self, f)):
                raise ValueError(f"ControllerSpec.{f} must be callable, got {getattr(self, f)!r}")
        if not callable(getattr(self.gains_cls, "default", None)):
            raise ValueError(f"ControllerSpec.gains_cls {getattr(self.gains_cls, '__name__', self.gains_cls)!r} must "
                             "have a default(dtype=None) classmethod: the controller's default gains")
        names = (
            {f.name for f in dataclasses.fields(self.gains_cls)} if dataclasses.is_dataclass(self.gains_cls) else set()
        )
        bad = [n for n in self.tunable if n not in names]
        if bad:
            raise ValueError(f"ControllerSpec.tunable names {bad} are not fields of {self.gains_cls.__name__}")

    def default_gains(self, dtype=None):
        """The controller's default gains: ``gains_cls.default(dtype)``."""
        return self.gains_cls.default(dtype)


CONTROLLERS: dict[str, ControllerSpec] = {}


def register_controller(spec: ControllerSpec) -> ControllerSpec:
    """Add ``spec`` to the registry; a name already taken is refused (ValueError). The engine
    resolves a name to its spec at the API boundary and keys its compiled programs by the spec
    itself, so a name unregistered and registered again with another spec never reuses a program
    compiled for the old one (nothing is cleared)."""
    if not isinstance(spec, ControllerSpec):
        raise TypeError(f"register_controller takes a ControllerSpec, got {type(spec).__name__}")
    if spec.name in CONTROLLERS:
        raise ValueError(f"a controller named {spec.name!r} is already registered; choose another name "
                         "(or unregister_controller it first)")
    CONTROLLERS[spec.name] = spec
    return spec


def unregister_controller(name: str) -> ControllerSpec:
    """Remove a registered controller (e.g. one a test or notebook registered); returns it."""
    if name not in CONTROLLERS:
        raise ValueError(f"no controller named {name!r}; registered: {sorted(CONTROLLERS)}")
    return CONTROLLERS.pop(name)


def controller_label(controller) -> str:
    """A stable text for a ``SimConfig.controller`` (a name, or a spec: its name and options),
    for settings files, summaries and hashes."""
    if isinstance(controller, ControllerSpec):
        return controller.name if controller.options is None else f"{controller.name} {controller.options!r}"
    return str(controller)


def get_controller(name) -> ControllerSpec:
    """The registered spec of ``name`` (a ``ControllerSpec`` is returned as it is)."""
    if isinstance(name, ControllerSpec):
        return name
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {sorted(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name]
