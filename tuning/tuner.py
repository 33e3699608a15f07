"""The tuner's static description: ``Tuner`` (hashable, a static argument of the jitted step) and
its pieces ``Constraint`` and ``Descent``, the default optimizer ``adam`` and the training
defaults. The algorithm over it is ``tuning.core``."""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Union

import optax

import ftcjax
from ftcjax.controllers import ControllerSpec
from ftcjax.simulate import validate_config
from ftcjax.stability import BOUND_SETS_HELP, STATES, is_bound_set

from .estimators import EstimatorLike, PerSample
from .objective import Objective, ObjectiveLike

__all__ = ["Tuner", "Constraint", "Descent", "adam", "TRAIN_SIM", "TRAIN_SURROGATE"]

TRAIN_SIM = ftcjax.SimConfig(dt=2e-3, duration=20.0, log_every=50)
# The training surrogates of the paper's law (its observers' sign and its anti-windup cube root,
# ``ftcjax.PaperVariant``), applied through a controller's ``ControllerSpec.configure``; a
# controller without options is trained exactly.
TRAIN_SURROGATE = (("sign_eps", 0.05), ("aux_eps", 0.01))


@dataclasses.dataclass(frozen=True)
class Constraint:
    """The controller's declared constraint (``ControllerSpec.constraint``) at a bound set
    (``ftcjax.stability.StabilityBounds.named``) and anti-windup state, kept >= ``floor`` (a relative margin in
    [0, 1)) by ``iters`` Gauss-Newton steps of the projection."""

    bounds: str = "near_hover"
    state: str = "unsaturated"
    floor: float = 0.01
    iters: int = 8

    def __post_init__(self):
        if not is_bound_set(self.bounds):
            raise ValueError(f"Constraint.bounds must be {BOUND_SETS_HELP}, got {self.bounds!r}")
        if self.state not in STATES:
            raise ValueError(f"Constraint.state must be one of {STATES}, got {self.state!r}")
        if not (isinstance(self.floor, (int, float)) and 0 <= self.floor < 1):
            raise ValueError(f"Constraint.floor must be in [0, 1), got {self.floor!r}")
        if not (isinstance(self.iters, int) and self.iters >= 1):
            raise ValueError(f"Constraint.iters must be an int >= 1, got {self.iters!r}")


@dataclasses.dataclass(frozen=True)
class Descent:
    """Monotone descent: up to ``steps - 1`` halvings until the loss rises by at most ``tol``
    (relative); 0 steps: off."""

    steps: int = 5
    tol: float = 5e-3

    def __post_init__(self):
        if not (isinstance(self.steps, int) and 0 <= self.steps <= 20):
            raise ValueError(f"Descent.steps must be an int in [0, 20], got {self.steps!r}")
        if not (isinstance(self.tol, (int, float)) and self.tol >= 0):
            raise ValueError(f"Descent.tol must be a number >= 0, got {self.tol!r}")


@functools.lru_cache(maxsize=None)
def adam(lr: float = 0.08, clip: float = 1.0) -> optax.GradientTransformation:
    """The default optimizer: global-norm clipping at ``clip``, then Adam at ``lr`` (one object
    per (lr, clip), so tuners built from the same numbers share one compiled step)."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


def _unread(*_a, **_k):
    raise TypeError("the rollout, gradient and projection programs must not read the tuner's optimizer")


# The optimizer of ``Tuner.for_programs``: a stand-in that refuses to be used.
UNREAD_OPTIMIZER = optax.GradientTransformation(_unread, _unread)


@dataclasses.dataclass(frozen=True)
class Tuner:
    """Everything one tuning step depends on (static under jit; see the module docstring).
    ``sim``: the training simulation (its ``controller`` and ``remat`` fields are set from
    ``controller`` and the estimator). ``surrogate``: (name, value) pairs of the controller's own
    options for training (the paper law's smooth sign and cube root), applied through its
    ``ControllerSpec.configure``; ignored for a controller without options.
    ``constraint``: applied when the controller declares one
    (None: unconstrained); a controller without one is tuned unconstrained."""

    controller: Union[str, ControllerSpec] = "proposed"
    sim: ftcjax.SimConfig = TRAIN_SIM
    objective: ObjectiveLike = Objective()
    estimator: EstimatorLike = PerSample()
    optimizer: optax.GradientTransformation = dataclasses.field(default_factory=adam)
    constraint: Optional[Constraint] = Constraint()
    descent: Descent = Descent()
    surrogate: tuple = TRAIN_SURROGATE
    # The spec ``controller`` names, with the surrogate applied, resolved at construction: part
    # of the tuner's hash, so a name registered again with another spec gets its own step.
    resolved_spec: Optional[ControllerSpec] = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        if not (isinstance(self.controller, ControllerSpec) or self.controller in ftcjax.CONTROLLERS):
            raise ValueError(f"Tuner.controller must be one of {sorted(ftcjax.CONTROLLERS)} or a ControllerSpec, "
                             f"got {self.controller!r}")
        object.__setattr__(self, "surrogate", tuple((str(k), float(v)) for k, v in dict(self.surrogate).items()))
        spec = ftcjax.get_controller(self.controller)
        opts = {k: v for k, v in self.surrogate}
        if spec.configure is not None and opts:
            spec = spec.configure(**opts)
        object.__setattr__(self, "resolved_spec", spec)
        for name, cls in (("sim", ftcjax.SimConfig), ("descent", Descent)):
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"Tuner.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        needs = {"objective": (ObjectiveLike, "costs(log, scenarios, cfg), weights(J) and aggregate(J)"),
                 "estimator": (EstimatorLike,
                               "a bool remat and __call__(costs, theta, batch, key, objective, constraint)")}
        for name, (proto, what) in needs.items():
            v = getattr(self, name)
            if not isinstance(v, proto) or (name == "estimator" and not isinstance(v.remat, bool)):
                raise TypeError(f"Tuner.{name} must provide {what} (tuning.{proto.__name__}), "
                                f"got {type(v).__name__}")
            try:
                hash(v)
            except TypeError:
                raise TypeError(f"Tuner.{name} must be hashable (a frozen dataclass, say): it is a static "
                                f"argument of the compiled step; got an unhashable {type(v).__name__}") from None
        if not isinstance(self.optimizer, optax.GradientTransformation):
            raise TypeError(
                f"Tuner.optimizer must be an optax GradientTransformation, got {type(self.optimizer).__name__}"
            )
        if self.constraint is not None and not isinstance(self.constraint, Constraint):
            raise TypeError(f"Tuner.constraint must be None or a Constraint, got {type(self.constraint).__name__}")
        validate_config(self.train_config)

    @property
    def spec(self):
        """The controller as trained (with the surrogate)."""
        return self.resolved_spec

    @property
    def train_config(self) -> ftcjax.SimConfig:
        return self.sim.replace(controller=self.resolved_spec, remat=self.estimator.remat)

    @property
    def active_constraint(self) -> Optional[Constraint]:
        return self.constraint if self.spec.constraint is not None else None

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def for_programs(self) -> "Tuner":
        """The tuner as the gradient, the training rollout and the projection read it: the same,
        with the optimizer and the descent check (which those programs never read) at fixed
        stand-ins. Tuners that differ only there share those compiled programs, in one process and,
        through ``ftcjax.trace_cache``, between runs."""
        return _for_programs(self)


@functools.lru_cache(maxsize=256)
def _for_programs(tuner: Tuner) -> Tuner:
    return tuner.replace(optimizer=UNREAD_OPTIMIZER, descent=Descent())
