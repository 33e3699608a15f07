"""ftcjax: a differentiable, batched JAX simulator and gain tuner for the finite-time
backstepping quadrotor controller of Jiang, Lin & Song (IEEE Access 6, 2018).

Quick use::

    import ftcjax
    cfg = ftcjax.SimConfig(dt=5e-4, duration=20.0)
    log = ftcjax.rollout(cfg, ftcjax.Gains.paper(), ftcjax.Scenario.case1())
"""

from . import devices as _devices

# Before JAX's backend starts, in every process alike (ftcjax.devices: the compile cache's keys
# hash XLA_FLAGS, so a command and a script that differ there share no compiled program).
_devices.multi_output_fusion()
_devices.patient_cpu_collectives()

from . import (
    compile_cache,
    controllers,
    devices,
    faults,
    metrics,
    numerics,
    quaternion,
    sampling,
    sensors,
    stability,
    sweep,
    turbulence,
)
from .controllers import (
    BASELINES,
    CONTROLLERS,
    APMGains,
    ControllerInfo,
    ControllerSpec,
    OpenLoopGains,
    PaperState,
    PaperVariant,
    PX4Gains,
    SE3Gains,
    exponents,
    get_controller,
    paper_controller,
    register_controller,
    unregister_controller,
)
from .faults import FaultParams
from .model import hover_state, plant_derivative
from .params import DisturbanceParams, Gains, GainsJSON, NominalCoeffs, PlantParams
from .references import Reference, RefSample, ref_eval, ref_position
from .scenarios import Scenario, batch_size, index, stack
from .sensors import SensorParams
from .simulate import (
    LoopCarry,
    closed_loop_step,
    integrate,
    resolve_micro_batch,
    rollout,
    rollout_batch,
    sample_mesh,
    shard_samples,
    step_record,
)
from .types import Log, PlantState, SimConfig, pytree, static_field, tree_cast

__version__ = "0.1.0"

__all__ = [
    "compile_cache",
    "APMGains",
    "BASELINES",
    "CONTROLLERS",
    "ControllerInfo",
    "ControllerSpec",
    "PX4Gains",
    "SE3Gains",
    "controllers",
    "unregister_controller",
    "DisturbanceParams",
    "Gains",
    "Log",
    "NominalCoeffs",
    "devices",
    "faults",
    "sensors",
    "FaultParams",
    "SensorParams",
    "GainsJSON",
    "RefSample",
    "LoopCarry",
    "pytree",
    "static_field",
    "OpenLoopGains",
    "PaperState",
    "PlantParams",
    "PlantState",
    "Reference",
    "Scenario",
    "SimConfig",
    "batch_size",
    "closed_loop_step",
    "step_record",
    "exponents",
    "get_controller",
    "hover_state",
    "index",
    "integrate",
    "metrics",
    "numerics",
    "plant_derivative",
    "quaternion",
    "ref_eval",
    "ref_position",
    "register_controller",
    "resolve_micro_batch",
    "rollout",
    "rollout_batch",
    "sample_mesh",
    "sampling",
    "shard_samples",
    "stability",
    "stack",
    "sweep",
    "turbulence",
    "tree_cast",
    "paper_controller",
    "PaperVariant",
]
