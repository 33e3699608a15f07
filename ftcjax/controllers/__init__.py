"""Controllers as data: the registry, the paper's law and the baselines beside it.

* ``registry``: ``ControllerSpec``, ``ControllerInfo``, ``register_controller``, ``get_controller``.
* ``paper``: the paper's finite-time backstepping law, registered as ``proposed``, ``bs``,
  ``no_do``, ``no_aux`` (one law, four static variants).
* ``apm``: ArduPilot-style cascade; ``px4``: PX4-style cascade; ``se3``: Lee-Leok-McClamroch
  geometric controller; ``cascade``: the pieces the cascades share.
* ``open_loop``: constant channel commands.

Importing this package registers every built-in controller. Add your own with an init/step pair
and one ``register_controller(ControllerSpec(...))`` call (docs/guide/controllers.md, "Adding a controller").
"""

from .registry import (
    CONTROLLERS,
    ControllerInfo,
    ControllerSpec,
    get_controller,
    register_controller,
    unregister_controller,
)

# isort: off
# Importing registers; the order is CONTROLLERS' listing order (the paper's variants first).
from . import paper, open_loop, apm, px4, se3, cascade  # noqa: E402,F401
# isort: on
from .apm import APMGains
from .open_loop import OpenLoopGains
from .paper import PAPER_TUNED, PAPER_VARIANTS, PaperState, PaperVariant, exponents, paper_controller
from .px4 import PX4Gains
from .se3 import SE3Gains

BASELINES = ("apm", "px4", "se3")

__all__ = ["CONTROLLERS", "ControllerInfo", "ControllerSpec", "get_controller", "register_controller",
           "unregister_controller", "PAPER_TUNED", "PAPER_VARIANTS", "PaperState", "PaperVariant", "exponents",
           "paper_controller",
           "OpenLoopGains", "APMGains", "PX4Gains", "SE3Gains", "BASELINES", "paper", "open_loop", "apm", "px4",
           "se3", "cascade"]
