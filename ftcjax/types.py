"""Pytree dataclasses: the helper, the plant state and the rollout log.

Every state, parameter and gain set in ftcjax is a frozen dataclass registered with
``jax.tree_util.register_dataclass``. Fields are pytree leaves (dynamic: vmapped, differentiated)
unless declared with ``static_field()``, in which case they become part of the tree structure
(hashable, compared with ``==``, allowed to steer Python control flow).
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

if TYPE_CHECKING:          # for the annotation only: the registry imports this module
    from .controllers.registry import ControllerSpec

__all__ = ["pytree", "static_field", "PlantState", "Log", "SimConfig", "tree_cast", "is_concrete"]


def static_field(default=dataclasses.MISSING, **kwargs):
    """A dataclass field that is part of the pytree structure rather than a leaf."""
    metadata = dict(kwargs.pop("metadata", {}), static=True)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def pytree(cls):
    """Decorator: frozen dataclass registered as a pytree (static fields via ``static_field``)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    data, meta = [], []
    for f in dataclasses.fields(cls):
        (meta if f.metadata.get("static", False) else data).append(f.name)
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls


def tree_cast(tree, dtype):
    """Cast every floating leaf of ``tree`` to ``dtype`` (integer and boolean leaves are kept)."""

    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(cast, tree)


def is_concrete(x: Any) -> bool:
    """True when ``x`` holds a concrete value (not a tracer), so it can be checked in Python."""
    return not isinstance(x, jax.core.Tracer)


@pytree
class PlantState:
    """State of the true plant (Eq. 1 and Eq. 68).

    pos_w:   (3,) position P in the earth frame (z down), m.
    vel_w:   (3,) velocity V in the earth frame, m/s.
    quat:    (4,) unit quaternion (w, x, y, z) rotating body into earth frame (Eq. 3).
    omega_b: (3,) body rate in the body frame, rad/s.
    u_a:     (4,) actual motor throttles after the first-order lag (Eq. 68).
    """

    pos_w: jax.Array
    vel_w: jax.Array
    quat: jax.Array
    omega_b: jax.Array
    u_a: jax.Array


@pytree
class Log:
    """A rollout's record, time on axis 0 (one row per ``log_every`` steps, t = 0 .. T inclusive).

    With a batch, every field has the sample axis first: (B, N, ...).

    t:        (N,) time, s.
    state:    PlantState with (N, ...) leaves.
    ref_pos:  (N, 3) reference position P_d.
    ref_vel:  (N, 3) reference velocity dP_d/dt.
    u_cmd:    (N, 4) commanded channel inputs (u_t,c, u_phi,c, u_theta,c, u_psi,c) before Eq. (10).
    u_sat:    (N, 4) saturated channel inputs (Eq. 10).
    ctrl:     controller diagnostics (a dict of (N, ...) arrays; names depend on the controller).
    diverged: () bool, the sample left the valid region (see ``SimConfig``) at some time; from
              that time its state is frozen, so a diverged sample never produces NaN.
    diverged_t: (N,) bool, divergence flag at each logged time.
    invalid:  () bool, the sample was flagged because a non-finite input reached the controller
              (reference, measurement) or it commanded a non-finite input; ``diverged`` is then
              True as well. Non-finite reference and command values are logged as 0.
    """

    t: jax.Array
    state: PlantState
    ref_pos: jax.Array
    ref_vel: jax.Array
    u_cmd: jax.Array
    u_sat: jax.Array
    ctrl: Any
    diverged: jax.Array
    diverged_t: jax.Array
    invalid: Any = None

    @property
    def pos_error(self):
        """(N, 3) position error P - P_d."""
        return self.state.pos_w - self.ref_pos


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static configuration of a rollout: anything that changes shapes or control flow.

    dt: controller sample time and plant integration step, s (zero-order hold on the inputs).
    duration: simulated time, s; must be a multiple of dt.
    controller: controller name (``ftcjax.CONTROLLERS``): ``proposed``, ``bs``, ``no_do``,
      ``no_aux`` (the paper's law and its variants), ``open_loop``, and the baselines; or a
      ``ControllerSpec`` (e.g. ``paper_controller("proposed", sign_eps=0.05)``: the paper law's
      own options, its training surrogates among them, live in its spec).
    integrator: the plant's fixed-step scheme: ``rk4`` (default), ``heun`` (2nd order, 2
      evaluations) or ``euler`` (docs/performance.md has their errors on the paper's cases).
    log_every: record every this many steps (the Log has duration/(dt log_every) + 1 rows).
    com_model: CoM-offset moment, ``literal`` (Eq. 67 as printed, docs/readings.md), ``physical`` or ``none``.
    motor_clip: clip motor throttles to [0, 1] (not in the paper).
    diverge_pos_error, diverge_speed, diverge_rate: a sample whose |P - P_d| (m), |V| (m/s) or
      |omega| (rad/s) exceeds these, or whose state is not finite, is flagged diverged and frozen.
    remat: wrap each logged block in ``jax.checkpoint`` (bounded memory for reverse-mode
      gradients over long horizons).
    """

    dt: float = 5e-4
    duration: float = 20.0
    controller: ControllerSpec | str = "proposed"
    integrator: str = "rk4"
    log_every: int = 20
    com_model: str = "literal"
    motor_clip: bool = False
    diverge_pos_error: float = 100.0
    diverge_speed: float = 100.0
    diverge_rate: float = 500.0
    remat: bool = False

    def __post_init__(self):
        # NumPy scalars (np.float32(2e-3), np.int64(25)) become Python numbers, so that configs
        # compare and hash as the numbers they hold (SimConfig is a static jit argument).
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, numbers.Number) or type(v) in (int, float):
                continue
            if isinstance(v, numbers.Integral):
                object.__setattr__(self, f.name, int(v))
            elif isinstance(v, numbers.Real):
                object.__setattr__(self, f.name, float(v))

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def n_log(self) -> int:
        """Number of logged rows (t = 0, log_every dt, ..., duration)."""
        return self.n_steps // self.log_every + 1

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)
