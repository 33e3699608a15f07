"""Gradient-based gain tuning inside the paper's stability conditions, as pieces to compose.

    import optax, tuning
    tuner = tuning.Tuner(controller="proposed", objective=tuning.Objective(cvar=0.9),
                         optimizer=optax.adamw(0.05), constraint=tuning.Constraint("full_envelope"))
    state = tuning.init(tuner, ftcjax.Gains.paper(), batch)
    for _ in range(50):
        state, info = tuning.step(state, batch)
    gains = tuning.gains_of(state)

The pieces: ``Objective`` (mean or CVaR, crashes counted: ``tuning.objective``), the estimators
``PerSample`` (reverse or forward mode, robust per-sample clip) and ``Antithetic`` (ES)
(``tuning.estimators``), ``projected`` (any optax optimizer kept inside {constraint >= floor}:
``tuning.projection``), and ``Tuner``/``init``/``step`` that compose them (``tuning.core``). The
command line (``python -m tuning.tune``) is a host loop over the same pieces.
"""

from ftcjax import trace_cache as _trace_cache

from .core import (
    TRAIN_SIM,
    Constraint,
    Descent,
    StepInfo,
    Tuner,
    TuneState,
    adam,
    gains_of,
    init,
    loss_fn,
    parametrization,
    sample_costs,
    stability_constraint,
    state_template,
    step,
    train_loss,
)
from .estimators import Antithetic, Estimate, EstimatorLike, PerSample
from .mixture import Mixture
from .objective import (
    Objective,
    ObjectiveLike,
    SampleCosts,
    batch_loss,
    crash_cost,
    crash_penalized,
    per_sample_cost,
)
from .parametrize import Parametrization
from .projection import ProjectedState, RestoreError, project, projected, restore

_trace_cache.trust("tuning")       # its programs are kept between runs (ftcjax.trace_cache)

__all__ = [
    "TRAIN_SIM",
    "Constraint",
    "Descent",
    "StepInfo",
    "Tuner",
    "TuneState",
    "adam",
    "gains_of",
    "init",
    "loss_fn",
    "parametrization",
    "sample_costs",
    "stability_constraint",
    "state_template",
    "step",
    "train_loss",
    "Antithetic",
    "Estimate",
    "PerSample",
    "EstimatorLike",
    "Objective",
    "ObjectiveLike",
    "crash_penalized",
    "SampleCosts",
    "batch_loss",
    "crash_cost",
    "per_sample_cost",
    "Mixture",
    "Parametrization",
    "ProjectedState",
    "RestoreError",
    "project",
    "projected",
    "restore",
]
