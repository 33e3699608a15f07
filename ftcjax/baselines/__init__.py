"""Baseline controllers in the same harness as the paper's law: each module registers one
controller (init/step pair, its own gains pytree with ``.default()``) under a name that
``SimConfig.controller``, the Monte Carlo sweeps and the tuner accept.

* ``apm``: ArduPilot-style cascade (``ftcjax.baselines.apm``).
* ``px4``: PX4-style cascade (``ftcjax.baselines.px4``).
* ``se3``: Lee-Leok-McClamroch geometric controller (``ftcjax.baselines.se3``).
"""

from .apm import APMGains, APMState, apm_init, apm_step
from .px4 import PX4Gains, PX4State, px4_init, px4_step
from .se3 import SE3Gains, SE3State, se3_init, se3_step

BASELINES = ("apm", "px4", "se3")

__all__ = ["BASELINES", "APMGains", "APMState", "apm_init", "apm_step", "PX4Gains", "PX4State",
           "px4_init", "px4_step", "SE3Gains", "SE3State", "se3_init", "se3_step"]
