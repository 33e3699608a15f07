"""The command line's settings: one flat, frozen dataclass (what settings.json records and
``--resume`` checks), validated by name, from which the pieces are built by concern:

* ``tuner()``: the static ``tuning.Tuner`` (simulation, objective, estimator, optimizer,
  constraint, descent), all a compiled step depends on;
* ``samples``/``val_samples``/``seed``/``scenario``: the sampler's batches;
* ``iters``/``val_every``/``ckpt_every``/``val_dt``/``gains``: the host loop.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import ftcjax
from ftcjax.scenarios import SCENARIO_NAMES as SCENARIOS
from ftcjax.scenarios import read_waypoints
from ftcjax.stability import BOUND_SETS_HELP, STATES, is_bound_set

from .core import Constraint, Descent, Tuner, adam
from .estimators import Antithetic, PerSample
from .objective import Objective

__all__ = ["TuneSettings", "RESUMABLE", "SCENARIOS"]

# Settings that may differ when a run is resumed (they change the budget and the reporting, not
# the optimisation already done); every other setting must be the saved one.
RESUMABLE = ("iters", "val_every", "ckpt_every")
MAX_DT = 0.01    # s: the largest step any command takes (``--dt`` of experiments.monte_carlo and compare)


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """Everything a tuning run depends on.

    controller: registered controller name; its ``tunable`` gains are tuned and its
      ``constraint`` (the stability margins for the paper's law) is kept above ``margin_floor``.
    scenario: base scenario of the sampler (``case2``, ``case1``, ``circle``, ``slalom`` or a
      waypoint ``FILE.json``: ``ftcjax.Scenario.from_spec``, the grammar of every command), or
      several separated by commas: a mixture of flight families (``tuning.Mixture``), each with
      ``samples`` training and ``val_samples`` held-out flights, weighted by ``weights`` ("1,2,1";
      default equal); samples: training
      scenarios (seed ``seed``); val_samples: held-out scenarios (seed ``seed + 1``).
    iters: budget in gradient evaluations (``adam``) or batch rollouts (``es``: a population of
      ``population`` costs ``population``).
    lr: Adam step size in theta (log-gain); clip: global-norm gradient clip.
    duration, dt, log_every: the training simulation; val_dt: the validation step (the exact
      controller, no surrogate).
    sign_eps, aux_eps: the smooth training surrogates of the observers' sign and of the
      anti-windup cube root (``ftcjax.PaperVariant``, the paper's law only);
      aux_grad_clip: opt-in cotangent clip (0: off).
    cvar: optimise CVaR at this level (e.g. 0.9) instead of the mean; w_sat, w_effort: loss weights;
      crash_weight: a crashed flight costs crash_weight x D^2 T (``tuning.objective``);
      w_near: weight of the near-crash term (0: off), near_error (m), near_tilt (degrees),
      near_rate (rad/s): where it starts (``ftcjax.metrics.near_crash``); w_headroom, headroom: the
      thrust-headroom term (``ftcjax.metrics.thrust_headroom``; 0: off).
    bounds, state: bound set (``near_hover``, ``band10``, ``band20``, ``band40``, ``full_envelope``)
      and anti-windup state of the constraint. margin_floor: every iterate keeps every constraint >= this.
    projection_iters: Gauss-Newton steps of the projection onto {constraints >= floor}.
    descent_steps, descent_tol: monotone descent: a step is halved up to ``descent_steps - 1`` times
      until the training loss rises by at most ``descent_tol`` (relative), else rejected (0: off).
    sample_clip: each training sample's gradient is clipped to this multiple of the median
      per-sample gradient norm before they are averaged (0: off, the exact gradient).
    method: ``adam`` (reverse- or forward-mode gradients, ``grad_mode``) or ``es`` (antithetic
      evolution strategy, perturbation ``es_sigma`` in theta).
    float32: train in float32 (default float64). gains: starting gains file (default: the
      controller's defaults). val_every, ckpt_every: iterations between validations, checkpoints.
    """

    controller: str = "proposed"
    scenario: str = "case2"
    samples: int = 64
    val_samples: int = 1024
    iters: int = 50
    lr: float = 0.08
    clip: float = 1.0
    seed: int = 0
    duration: float = 20.0
    dt: float = 2e-3
    val_dt: float = 1e-3
    log_every: int = 50
    sign_eps: float = 0.05
    aux_eps: float = 0.01
    aux_grad_clip: float = 0.0
    cvar: Optional[float] = None
    w_sat: float = 0.01
    w_effort: float = 1e-3
    crash_weight: float = 1.0
    w_near: float = 0.0
    near_error: float = 2.0
    near_tilt: float = 60.0
    near_rate: float = 10.0
    w_headroom: float = 0.0
    headroom: float = 0.9
    bounds: str = "near_hover"
    state: str = "unsaturated"
    margin_floor: float = 0.01
    projection_iters: int = 8
    descent_steps: int = 5
    descent_tol: float = 5e-3
    sample_clip: float = 5.0
    method: str = "adam"
    grad_mode: str = "reverse"
    population: int = 8
    es_sigma: float = 0.1
    float32: bool = False
    gains: Optional[str] = None
    weights: Optional[str] = None
    val_every: int = 10
    ckpt_every: int = 5

    def validate(self):
        """Raise ValueError naming the first setting outside its valid range."""

        def need(cond, name, rng):
            if not cond:
                raise ValueError(f"{name} must be {rng}, got {getattr(self, name)!r}")

        for name in ("samples", "val_samples", "iters", "log_every", "population", "val_every", "ckpt_every",
                     "projection_iters"):
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "an int >= 1")
        need(
            isinstance(self.descent_steps, int) and 0 <= self.descent_steps <= 20, "descent_steps", "an int in [0, 20]"
        )
        need(isinstance(self.seed, int) and 0 <= self.seed < 2 ** 31 - 1, "seed", "an int in [0, 2**31 - 1)")
        for name in ("lr", "clip", "duration", "dt", "val_dt", "es_sigma"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, name, "a finite number > 0")
        for name in ("sign_eps", "aux_eps", "aux_grad_clip", "descent_tol", "sample_clip"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, name, "a finite number >= 0")
        try:                # the objective's fields: checked where they are defined (tuning.Objective)
            self.objective()
        except ValueError as e:
            raise ValueError(str(e).removeprefix("Objective.")) from None
        need(0 <= self.margin_floor < 1, "margin_floor", "in [0, 1)")
        need(isinstance(self.scenario, str) and self.families() and all(
            f in SCENARIOS or f.endswith(".json") for f in self.families()),
             "scenario", f"one of {SCENARIOS} or a waypoint FILE.json, or several of them separated by commas")
        need(len(set(self.families())) == len(self.families()), "scenario", "a list without repeats")
        for f in self.families():
            if f.endswith(".json"):
                read_waypoints(f)                       # the file's form, named by key or row
        if self.weights is not None:
            try:
                w = self.family_weights()
            except ValueError:
                w = None
            need(w is not None and len(w) == len(self.families()) and all(math.isfinite(x) and x > 0 for x in w),
                 "weights", f"{len(self.families())} numbers > 0 separated by commas, one per --scenario family")
        for name in ("dt", "val_dt"):                   # the range the sweep and compare take
            need(getattr(self, name) <= MAX_DT, name, f"in (0, {MAX_DT}] s")
        need(is_bound_set(self.bounds), "bounds", BOUND_SETS_HELP)
        need(self.state in STATES, "state", f"one of {STATES}")
        need(self.method in ("adam", "es"), "method", "'adam' or 'es'")
        need(self.grad_mode in ("reverse", "forward"), "grad_mode", "'reverse' or 'forward'")
        need(self.method != "es" or self.population % 2 == 0, "population", "even (antithetic pairs)")
        for dt_name in ("dt", "val_dt"):
            dt = getattr(self, dt_name)
            n = self.duration / dt
            if abs(n - round(n)) > 1e-6 * max(1.0, n) or round(n) % self.log_every:
                raise ValueError(f"duration must be a whole multiple of {dt_name} x log_every; got duration="
                                 f"{self.duration}, {dt_name}={dt}, log_every={self.log_every}")
        need(self.controller in ftcjax.CONTROLLERS, "controller", f"one of {sorted(ftcjax.CONTROLLERS)}")
        return self

    def tuner(self):
        """The static ``tuning.Tuner`` these settings describe."""

        sim = ftcjax.SimConfig(dt=self.dt, duration=self.duration, log_every=self.log_every)
        surrogate = (("sign_eps", self.sign_eps), ("aux_eps", self.aux_eps), ("aux_grad_clip", self.aux_grad_clip))
        est = (Antithetic(self.population, self.es_sigma) if self.method == "es"
               else PerSample(self.grad_mode, self.sample_clip))
        return Tuner(controller=self.controller, sim=sim, surrogate=surrogate,
                     objective=self.objective(), estimator=est,
                     optimizer=adam(self.lr, self.clip),
                     constraint=Constraint(self.bounds, self.state, self.margin_floor, self.projection_iters),
                     descent=Descent(self.descent_steps, self.descent_tol))

    def objective(self):
        return Objective(self.w_sat, self.w_effort, self.cvar, self.crash_weight, self.w_near, self.near_error,
                         self.near_tilt, self.near_rate, w_headroom=self.w_headroom, headroom=self.headroom)

    def families(self):
        """The flight families ``scenario`` names (one, or several separated by commas)."""
        return [f.strip() for f in self.scenario.split(",") if f.strip()] if isinstance(self.scenario, str) else []

    def family_weights(self):
        """One weight per family (``weights``, default equal), not yet normalised."""
        if self.weights is None:
            return (1.0,) * len(self.families())
        return tuple(float(x) for x in str(self.weights).split(",") if x.strip())

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self):
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown tuning settings {unknown}; valid: {sorted(names)}")
        return cls(**d)
