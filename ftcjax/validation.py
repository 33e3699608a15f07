"""Checks at the API boundary, before anything is traced: the static configuration, the gains
against their controller, one floating dtype for gains and scenario; and the resolution of a
controller name to its ``ControllerSpec``, done once there so the engine receives the object."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from .controllers import CONTROLLERS, ControllerSpec, get_controller
from .disturbances import COM_MODELS
from .integrators import INTEGRATORS, Integrator, get_integrator
from .types import SimConfig, tree_cast

__all__ = ["validate_config", "validate_gains", "check_dtypes", "canonical", "controller_spec", "resolved"]


def controller_spec(cfg: SimConfig) -> ControllerSpec:
    """The ``ControllerSpec`` a config's ``controller`` denotes (the object itself, or a name)."""
    c = cfg.controller
    return c if isinstance(c, ControllerSpec) else get_controller(c)


def resolved(cfg: SimConfig) -> SimConfig:
    """``cfg`` with its controller and integrator as objects: what the engine's compiled programs
    are keyed by, so a name registered again with another spec never reuses a program compiled
    for the old one."""
    return dataclasses.replace(cfg, controller=controller_spec(cfg), integrator=get_integrator(cfg.integrator))


def validate_config(cfg: SimConfig) -> SimConfig:
    """Raise ValueError naming the offending field and its valid range."""
    if not isinstance(cfg, SimConfig):
        raise ValueError(f"cfg must be a SimConfig, got {type(cfg).__name__}")
    if not (isinstance(cfg.dt, (int, float)) and not isinstance(cfg.dt, bool) and math.isfinite(cfg.dt) and cfg.dt > 0):
        raise ValueError(f"SimConfig.dt must be a finite number > 0 (seconds), got {cfg.dt!r}")
    if not (isinstance(cfg.duration, (int, float)) and math.isfinite(cfg.duration) and cfg.duration > 0):
        raise ValueError(f"SimConfig.duration must be a finite number > 0 (seconds), got {cfg.duration!r}")
    n = cfg.duration / cfg.dt
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ValueError(f"SimConfig.duration must be a whole multiple of dt; got duration={cfg.duration}, "
                         f"dt={cfg.dt} (ratio {n})")
    if not (isinstance(cfg.log_every, int) and cfg.log_every >= 1):
        raise ValueError(f"SimConfig.log_every must be an int >= 1, got {cfg.log_every!r}")
    if cfg.n_steps % cfg.log_every:
        raise ValueError(f"SimConfig.log_every must divide the number of steps {cfg.n_steps}, "
                         f"got {cfg.log_every}")
    if not (isinstance(cfg.integrator, Integrator) or cfg.integrator in INTEGRATORS):
        raise ValueError(f"SimConfig.integrator must be one of {tuple(INTEGRATORS)} or an Integrator, "
                         f"got {cfg.integrator!r}")
    if not (isinstance(cfg.controller, ControllerSpec) or cfg.controller in CONTROLLERS):
        raise ValueError(f"SimConfig.controller must be one of {sorted(CONTROLLERS)} or a ControllerSpec, "
                         f"got {cfg.controller!r}")
    if cfg.com_model not in COM_MODELS:
        raise ValueError(f"SimConfig.com_model must be one of {COM_MODELS}, got {cfg.com_model!r}")
    for name in ("diverge_pos_error", "diverge_speed", "diverge_rate"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(cfg, name)!r}")
    return cfg


def validate_gains(cfg, gains, nb):
    """Raise ValueError unless ``gains`` is the controller's gains class with valid values
    (``nb`` leading batch axes)."""
    spec = controller_spec(cfg)
    if not isinstance(gains, spec.gains_cls):
        raise ValueError(f"gains must be a {spec.gains_cls.__name__} for controller {spec.name!r}, "
                         f"got {type(gains).__name__}")
    gains.validate(nb)


def check_dtypes(gains, scenario):
    dts = {jnp.asarray(l).dtype for l in jax.tree_util.tree_leaves((gains, scenario))
           if jnp.issubdtype(jnp.asarray(l).dtype, jnp.floating)}
    if len(dts) > 1:
        raise ValueError(f"gains and scenario must share one floating dtype, got {sorted(map(str, dts))}; "
                         "use ftcjax.tree_cast")


def canonical(gains, scenario):
    """Check that gains and scenario share one float dtype, and drop weak types (a Python-float
    leaf such as ``jnp.asarray(5.0)`` would otherwise make jit compile again)."""
    check_dtypes(gains, scenario)
    dtype = jnp.asarray(scenario.x0.pos_w).dtype
    return tree_cast((gains, scenario), dtype)
