"""The closed-loop engine, one import for its stages: validation at the API boundary
(``validation``), the integrators (``integrators``), one sample's closed loop and rollout
(``closed_loop``), and the batch, micro-batched and sharded over devices (``batching``).
docs/architecture.md has the data flow and each module's contract."""

from __future__ import annotations

from .batching import (
    DEFAULT_MICRO_BATCH,
    MICRO_BATCH_SIZES,
    SMALL_MICRO_BATCH_SIZES,
    lower_rollout_batch,
    resolve_micro_batch,
    rollout_batch,
    sample_mesh,
    shard_samples,
)
from .closed_loop import (
    LoopCarry,
    all_finite,
    closed_loop_step,
    exogenous,
    rollout,
    rollout_impl,
    rollout_jit,
    stage_winds,
    step_record,
)
from .integrators import INTEGRATORS, Integrator, get_integrator, integrate
from .validation import canonical, controller_spec, resolved, validate_config, validate_gains

_all_finite, _rollout_jit = all_finite, rollout_jit          # the names the tests have always used
__all__ = ["rollout", "rollout_batch", "rollout_impl", "lower_rollout_batch", "validate_config", "validate_gains",
           "canonical", "controller_spec", "resolved", "integrate", "Integrator", "get_integrator",
           "closed_loop_step", "step_record", "LoopCarry", "stage_winds", "exogenous", "all_finite", "sample_mesh",
           "shard_samples", "INTEGRATORS", "resolve_micro_batch", "MICRO_BATCH_SIZES",
           "SMALL_MICRO_BATCH_SIZES", "DEFAULT_MICRO_BATCH"]
