"""Gradient estimators: each turns (theta, batch) into an ``Estimate`` that feeds the one update
path of ``tuning.core.step``.

* ``PerSample("reverse")``: each sample's gradient by reverse mode (a vmap of one sample's
  rollout, whose reverse pass costs about what the batch's does), exact for the smooth training
  surrogate; ``PerSample("forward")``: the same by forward mode (one tangent per parameter). Both
  then clip each sample's gradient to ``sample_clip`` x the median norm of the weighted samples'
  (0: no clip) before the weighted sum, so that one sample whose closed loop is chaotic (gradient
  1e5 where the others' are ~10) cannot steer the step; a crashed sample has weight but no
  gradient (its cost is constant in theta, ``tuning.objective``).
* ``Antithetic(population, sigma)``: a black-box evolution strategy: ``population`` perturbations
  theta +- sigma eps, rank-based utilities (an infeasible or non-finite candidate ranks last),
  grad ~ -(u . eps) / (population sigma). Costs population + 1 batch rollouts (the +1 is the loss
  at theta, which the descent check compares against).

An estimator is a frozen dataclass (static under jit) called as
``estimator(costs, theta, batch, key, objective, constraint)`` where ``costs(theta, batch, mode)``
returns per-sample costs (``mode`` None) or costs and gradients (``mode`` "reverse"/"forward").
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

__all__ = ["Estimate", "EstimatorLike", "PerSample", "Antithetic", "robust_combine"]


class Estimate(NamedTuple):
    """loss: the objective at theta on the batch; grad: the gradient the step uses; grad_norm: norm
    of the exact (unclipped) gradient, or of the ES estimate; finite: the estimate can be used;
    n_crashed: crashed samples at theta; rmse: mean RMSE (m) of the samples that did not crash;
    clipped: samples whose gradient was clipped (ES: infeasible or non-finite candidates);
    evals: batch rollouts spent."""

    loss: jax.Array
    grad: jax.Array
    grad_norm: jax.Array
    finite: jax.Array
    n_crashed: jax.Array
    rmse: jax.Array
    clipped: jax.Array
    evals: jax.Array


@runtime_checkable
class EstimatorLike(Protocol):
    """What ``Tuner`` accepts as its estimator: a hashable (frozen) object with

    * ``remat`` (bool): whether the training rollout should be rematerialised (reverse mode);
    * ``__call__(costs, theta, batch, key, objective, constraint=None) -> Estimate``, where
      ``costs(theta, batch, mode)`` gives the per-sample ``SampleCosts`` (``mode`` None) or
      (SampleCosts, per-sample gradients (B, n)) for ``mode`` "reverse" or "forward";
      ``objective`` is the tuner's (``weights``, ``aggregate``); ``constraint`` None or an object
      with ``values(theta)`` and ``floor``; ``key`` a PRNG key for this step.

    ``PerSample`` and ``Antithetic`` are the built-in ones."""

    remat: bool

    def __call__(self, costs, theta, batch, key, objective, constraint=None) -> Estimate: ...


def _mean_ok(x, ok):
    return jnp.sum(jnp.where(ok, x, 0.0)) / jnp.maximum(jnp.sum(ok), 1)


def robust_combine(w, G, counts, sample_clip):
    """(exact w . G, robust sum, number clipped): each counted sample's gradient clipped to
    ``sample_clip`` x the median norm over the samples with weight (0: no clip)."""
    G = jnp.where(counts[:, None] & jnp.isfinite(G), G, 0.0)
    exact = w @ G
    norms = jnp.linalg.norm(G, axis=1)
    if sample_clip > 0:
        med = jnp.nanmedian(jnp.where((w > 0) & counts, norms, jnp.nan))
        med = jnp.where(jnp.isfinite(med), med, 0.0)
        scale = jnp.minimum(1.0, sample_clip * med / jnp.maximum(norms, 1e-300))
    else:
        scale = jnp.ones_like(norms)
    return exact, (w * scale) @ G, jnp.sum((w > 0) & counts & (scale < 1.0))


@dataclasses.dataclass(frozen=True)
class PerSample:
    """Per-sample gradients by ``mode`` ("reverse" or "forward"), robustly combined."""

    mode: str = "reverse"
    sample_clip: float = 5.0

    def __post_init__(self):
        if self.mode not in ("reverse", "forward"):
            raise ValueError(f"PerSample.mode must be 'reverse' or 'forward', got {self.mode!r}")
        if not (isinstance(self.sample_clip, (int, float)) and self.sample_clip >= 0):
            raise ValueError(f"PerSample.sample_clip must be a number >= 0, got {self.sample_clip!r}")

    @property
    def remat(self):
        return self.mode == "reverse"

    def __call__(self, costs, theta, batch, key, objective, constraint=None):
        sc, G = costs(theta, batch, self.mode)
        w = objective.weights(sc.J)
        loss = jnp.sum(w * sc.J)
        ok = ~sc.crashed
        exact, grad, n_clipped = robust_combine(w, G, ok, self.sample_clip)
        # a non-finite gradient of a sample that counts makes the estimate unusable
        finite = jnp.all(jnp.isfinite(G) | ~ok[:, None]) & jnp.isfinite(loss)
        return Estimate(loss=loss, grad=grad, grad_norm=jnp.linalg.norm(exact), finite=finite,
                        n_crashed=jnp.sum(sc.crashed), rmse=_mean_ok(sc.rmse, ok), clipped=n_clipped,
                        evals=jnp.asarray(1, jnp.int32))


@dataclasses.dataclass(frozen=True)
class Antithetic:
    """Antithetic evolution strategy with ``population`` (even) candidates at ``sigma`` in theta."""

    population: int = 8
    sigma: float = 0.1

    def __post_init__(self):
        if not (isinstance(self.population, int) and self.population >= 2 and self.population % 2 == 0):
            raise ValueError(f"Antithetic.population must be an even int >= 2, got {self.population!r}")
        if not (isinstance(self.sigma, (int, float)) and self.sigma > 0):
            raise ValueError(f"Antithetic.sigma must be a number > 0, got {self.sigma!r}")

    remat = False

    def __call__(self, costs, theta, batch, key, objective, constraint=None):
        here = costs(theta, batch, None)
        loss = objective.aggregate(here.J)
        n = theta.shape[0]
        eps = jax.random.normal(key, (self.population // 2, n), theta.dtype)
        eps = jnp.concatenate([eps, -eps])
        cands = theta[None, :] + self.sigma * eps
        losses = jax.lax.map(lambda th: objective.aggregate(costs(th, batch, None).J), cands)
        ok = jnp.isfinite(losses)
        if constraint is not None:
            ok &= jax.vmap(lambda th: jnp.min(constraint.values(th)))(cands) >= constraint.floor
        fits = jnp.where(ok, losses, jnp.inf)
        ranks = jnp.argsort(jnp.argsort(fits)).astype(theta.dtype)
        util = -(ranks - jnp.mean(ranks)) / jnp.maximum(jnp.std(ranks), 1e-12)     # low loss -> high utility
        grad = -(util @ eps) / (self.population * self.sigma)
        finite = jnp.any(ok) & jnp.isfinite(loss)
        return Estimate(loss=loss, grad=grad, grad_norm=jnp.linalg.norm(grad), finite=finite,
                        n_crashed=jnp.sum(here.crashed), rmse=_mean_ok(here.rmse, ~here.crashed),
                        clipped=jnp.sum(~ok), evals=jnp.asarray(self.population + 1, jnp.int32))
