"""The tuning objective: a Monte Carlo tracking cost in which a crashed flight costs the most.

Per sample, from the logged rows (time step dt * log_every, span T = rows x dt_log):

    J = int ||P - P_d||^2 dt                                       (tracking, m^2 s)
      + w_sat * int sum_i relu(|u_c,i - mid_i| - half_i)^2 dt      (command beyond the limits)
      + w_effort * int ||u_c - u_hover||^2 dt                      (control effort)

      + w_near * T * near_crash                                     (how close it came to crashing)
      + w_headroom * int relu((u_t - s) / (u_t,max - s))^2 dt       (thrust without headroom)

where mid/half are the centre and half-width of each channel's limits (Eq. 10) and u_hover is the
plant's hover command. Every term comes from ``ftcjax.metrics``.

**Near crashes.** ``near_crash`` (``ftcjax.metrics.near_crash``) is a soft maximum over the logged
rows of how far the flight went past a position error (``near_error``, m), a tilt
(``near_tilt``, degrees) and a body rate (``near_rate``, rad/s): 0 while it stays below all three,
smooth, and bounded by 3, so the term is at most 3 w_near T, far below a crash's D^2 T: nearly
crashing never costs more than crashing. A crash rate of a few percent is rarely seen by a
training batch of 64 flights, but the flights that come close are, and this term gives the
gradient a way to push them back before any of them crashes. Off by default (``w_near = 0``).
The headroom term (``w_headroom``, ``ftcjax.metrics.thrust_headroom``, s = u_min + ``headroom``
(u_max - u_min)) is its integrated companion for the way the cascaded baselines crash: a heavy,
weak-thrust vehicle flown with its collective pinned at the limit has no authority left for
attitude and tumbles (docs/tuning.md §6). Off by default too.

**Crashes count.** A sample that diverged (``Log.diverged``: it left the valid region of
``SimConfig.diverge_*`` and was frozen) costs

    J_crash = D^2 T + stop_gradient(J)          (D = SimConfig.diverge_pos_error)

D^2 T is what its tracking term would have been had its error stayed at the divergence threshold
for the whole horizon, so it is larger than the tracking cost of any flight that did not crash
(whose error stayed below D throughout); the frozen flight's own cost is added on top (without a
gradient). J_crash is constant in theta between crashes, so a crashed sample contributes no
gradient, but it keeps its weight in the batch: a gain set that crashes one more flight of B has a
loss larger by about D^2 T / B (2e5 / B for Case 2 at D = 100 m, T = 20 s), and both the tuner's
descent check and its choice of the best iterate refuse it. (Dropping crashed flights, the other
obvious choice, makes a step that crashes a flight *lower* the mean over the survivors.)

The batch loss is w . J with w from ``Objective.weights``: 1/B on every sample (the mean), or,
with ``cvar`` = a in (0, 1), 1/k on the k = ceil((1 - a) B) largest (CVaR_a; crashed samples are
the largest). The weights are piecewise constant in J, so the gradient is w . (per-sample
gradients).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore

import ftcjax
from ftcjax.closed_loop import rollout_impl, rollout_vjp
from ftcjax.validation import resolved

__all__ = ["Objective", "ObjectiveLike", "SampleCosts", "crash_cost", "crash_penalized", "per_sample_cost",
           "sample_cost", "batch_loss"]


@dataclasses.dataclass(frozen=True)
class Objective:
    """What the tuner minimises (static, hashable): ``w_sat``, ``w_effort`` (weights of the
    saturation and effort terms, >= 0), ``cvar`` (None: the mean; a in (0, 1): CVaR_a over the
    samples), ``crash_weight`` (>= 1: a crashed sample costs crash_weight x D^2 T + its own frozen
    cost; 1 is the bound argued in the module docstring), ``w_near`` (>= 0, weight of the
    near-crash term; 0: off) with its thresholds ``near_error`` (m), ``near_tilt`` (degrees, in
    (0, 180)), ``near_rate`` (rad/s) and the soft maximum's ``near_sharpness``
    (``ftcjax.metrics.near_crash``); ``w_headroom`` (>= 0; 0: off) and ``headroom`` (in (0, 1)):
    the thrust-headroom term (``ftcjax.metrics.thrust_headroom``)."""

    w_sat: float = 0.01
    w_effort: float = 1e-3
    cvar: Optional[float] = None
    crash_weight: float = 1.0
    w_near: float = 0.0
    near_error: float = 2.0
    near_tilt: float = 60.0
    near_rate: float = 10.0
    near_sharpness: float = 10.0
    w_headroom: float = 0.0
    headroom: float = 0.9

    def __post_init__(self):
        for name in ("w_sat", "w_effort"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Objective.{name} must be a finite number >= 0, got {v!r}")
        if self.cvar is not None and not (isinstance(self.cvar, (int, float)) and 0.0 < self.cvar < 1.0):
            raise ValueError(f"Objective.cvar must be None or in (0, 1), got {self.cvar!r}")
        if not (isinstance(self.crash_weight, (int, float)) and math.isfinite(self.crash_weight)
                and self.crash_weight >= 1.0):
            raise ValueError(f"Objective.crash_weight must be a finite number >= 1, got {self.crash_weight!r}")
        if not (isinstance(self.w_near, (int, float)) and math.isfinite(self.w_near) and self.w_near >= 0):
            raise ValueError(f"Objective.w_near must be a finite number >= 0, got {self.w_near!r}")
        for name in ("near_error", "near_rate", "near_sharpness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Objective.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.w_headroom, (int, float)) and math.isfinite(self.w_headroom) and self.w_headroom >= 0):
            raise ValueError(f"Objective.w_headroom must be a finite number >= 0, got {self.w_headroom!r}")
        if not (isinstance(self.headroom, (int, float)) and 0 < self.headroom < 1):
            raise ValueError(f"Objective.headroom must be in (0, 1), got {self.headroom!r}")
        if not (isinstance(self.near_tilt, (int, float)) and 0 < self.near_tilt < 180):
            raise ValueError(f"Objective.near_tilt must be in (0, 180) degrees, got {self.near_tilt!r}")

    def weights(self, J):
        """(B,) weights w with loss = w . J: 1/B each (mean) or 1/k on the k largest (CVaR)."""
        B = J.shape[0]
        if self.cvar is None:
            return jnp.full_like(J, 1.0 / B)
        k = ftcjax.metrics.tail_count(B, self.cvar)
        thresh = jax.lax.top_k(J, k)[0][-1]
        top = J >= thresh
        return jnp.where(top, 1.0, 0.0) / jnp.maximum(jnp.sum(top), 1)

    def aggregate(self, J):
        """The batch loss w . J of per-sample costs J (B,) (crash penalties already in J)."""
        return jnp.sum(self.weights(J) * J)

    def costs(self, log, scenarios, cfg):
        """(SampleCosts, parts) of a batched Log flown with ``cfg``: J with the crash penalty
        (module docstring) and its parts (track, sat, effort: the raw integrals, crashed samples
        included)."""
        dt_log = cfg.dt * cfg.log_every
        span = log.t.shape[-1] * dt_log
        hover = jnp.stack([scenarios.plant.hover_throttle] + [jnp.zeros_like(scenarios.plant.hover_throttle)] * 3, -1)
        track = ftcjax.metrics.mse_norm(log) * span
        sat = ftcjax.metrics.sat_excess(log, scenarios.plant.u_min, scenarios.plant.u_max) * span
        effort = ftcjax.metrics.effort(log, hover, commanded=True) * span
        raw = track + self.w_sat * sat + self.w_effort * effort
        parts = dict(track=track, sat=sat, effort=effort)
        if self.w_near > 0:             # static: with the term off the program is the one without it
            near = ftcjax.metrics.near_crash(log, self.near_error, self.near_tilt, self.near_rate,
                                             self.near_sharpness) * span
            raw = raw + self.w_near * near
            parts["near"] = near
        if self.w_headroom > 0:
            head = ftcjax.metrics.thrust_headroom(log, scenarios.plant.u_min, scenarios.plant.u_max,
                                                  self.headroom) * span
            raw = raw + self.w_headroom * head
            parts["headroom"] = head
        return crash_penalized(raw, log, cfg, self.crash_weight), parts


@runtime_checkable
class ObjectiveLike(Protocol):
    """What ``Tuner`` accepts as its objective: a hashable (frozen) object with

    * ``costs(log, scenarios, cfg) -> (SampleCosts, parts)``: per-sample costs J (B,) of a batched
      Log flown with ``cfg`` (crash penalty included: ``crash_penalized`` gives the built-in one),
      whether each sample crashed and its RMSE; ``parts`` a dict of (B,) arrays (may be empty);
    * ``weights(J) -> w`` (B,), with the batch loss w . J, piecewise constant in J (so that the
      gradient is w . the per-sample gradients);
    * ``aggregate(J)``: the batch loss w . J.

    ``Objective`` is the built-in one (tracking, saturation and effort integrals, mean or CVaR)."""

    def costs(self, log, scenarios, cfg): ...

    def weights(self, J): ...

    def aggregate(self, J): ...


class SampleCosts(NamedTuple):
    """Per-sample results of one rollout batch: J (B,) the cost (crash penalty included),
    crashed (B,) bool, rmse (B,) position RMSE (m; a crashed sample's is its frozen flight's)."""

    J: jax.Array
    crashed: jax.Array
    rmse: jax.Array


def crash_cost(cfg) -> float:
    """D^2 T: a flight whose error sat at the divergence threshold D for the whole horizon T."""
    return float(cfg.diverge_pos_error) ** 2 * float(cfg.duration)


def crash_penalized(raw, log, cfg, weight: float = 1.0) -> SampleCosts:
    """SampleCosts from raw per-sample costs (B,) of a batched Log: a crashed sample costs
    ``weight`` x D^2 T plus its own frozen cost without a gradient (module docstring)."""
    crashed = log.diverged
    J = jnp.where(crashed, jax.lax.stop_gradient(raw) + weight * crash_cost(cfg), raw)
    return SampleCosts(J=J, crashed=crashed, rmse=ftcjax.metrics.rmse_norm(log))


def per_sample_cost(log, scenarios, cfg, objective: ObjectiveLike = Objective()):
    """(SampleCosts, parts) of a batched Log flown with ``cfg``: ``objective.costs``."""
    return objective.costs(log, scenarios, cfg)


def sample_cost(cfg, gains, scenario, objective: Objective = Objective()):
    """One sample's SampleCosts (scalars): a single rollout, so that it can be vmapped together
    with its gradient (per-sample gradients at the cost of one batch reverse pass). It runs inside
    the tuner's traced programs, so it takes the engine's unchecked per-sample entry
    (``ftcjax.closed_loop.rollout_impl``, the config resolved once here): the inputs were checked
    where they entered (``ftcjax.rollout`` is the checked, jitted entry for one sample)."""
    log = rollout_impl(resolved(cfg), gains, scenario)
    add = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # noqa: E731
    sc, _ = per_sample_cost(add(log), add(scenario), cfg, objective)
    return jax.tree_util.tree_map(lambda x: x[0], sc)


def differentiated_leaves(f, tree) -> list:
    """For each floating leaf of ``tree`` (shapes suffice), whether the gradient of the scalar
    ``f(tree)`` can be nonzero there, read off the gradient's jaxpr: False where that gradient is
    a constant zero (a leaf ``f`` does not read, or reads only through a test such as
    ``isfinite``); True for other leaves, integer and boolean ones included."""
    floating = [jnp.issubdtype(x.dtype, jnp.inexact) for x in jax.tree_util.tree_leaves(tree)]
    closed = jax.make_jaxpr(jax.grad(f, allow_int=True))(tree)
    made = {v: eqn for eqn in closed.jaxpr.eqns for v in eqn.outvars}

    def zero(v):
        if isinstance(v, jcore.Literal):
            return not np.any(v.val)
        eqn = made.get(v)
        return eqn is not None and eqn.primitive.name in ("broadcast_in_dim", "convert_element_type") and \
            all(zero(u) for u in eqn.invars)

    return [not (fl and zero(v)) for fl, v in zip(floating, closed.jaxpr.outvars, strict=True)]


def sample_cost_grad(cfg, gains, scenario, objective: Objective = Objective()):
    """(``sample_cost``'s SampleCosts, the gradient of its J with respect to the gains) by the
    rollout's explicit reverse pass over checkpointed blocks (``ftcjax.closed_loop.rollout_vjp``:
    the schedule of ``SimConfig.remat``, whose residual buffers the reverse pass owns), equal to
    ``jax.grad`` of ``sample_cost`` with ``cfg.remat`` to round-off."""
    cfg = resolved(cfg)
    add = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # noqa: E731

    def costs(lg):
        sc = jax.tree_util.tree_map(lambda x: x[0], per_sample_cost(add(lg), add(scenario), cfg, objective)[0])
        return sc.J, sc

    log, pullback = rollout_vjp(cfg, gains, scenario)
    J, costs_vjp, out = jax.vjp(costs, log, has_aux=True)
    (ct_log,) = costs_vjp(jnp.ones(jnp.shape(J), J.dtype))
    # Only the Log leaves the cost reads get per-step derivatives (a diagnostic it ignores would
    # otherwise be differentiated at every step, with a zero cotangent).
    return out, pullback(ct_log, differentiated_leaves(lambda lg: costs(lg)[0], log))


def batch_loss(cfg, gains, scenarios, objective: Objective = Objective()):
    """(loss, aux) for one gain set over a batched scenario; jit/grad-able. aux: n_diverged (the
    crashed samples, counted in the loss), track (mean tracking part of the flights that did not
    crash), rmse (their mean RMSE, m)."""
    log = ftcjax.rollout_batch(cfg, gains, scenarios, micro_batch=0, shard=True)
    sc, parts = per_sample_cost(log, scenarios, cfg, objective)
    ok = ~sc.crashed
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    aux = dict(n_diverged=jnp.sum(sc.crashed), track=jnp.sum(jnp.where(ok, parts["track"], 0.0)) / n_ok,
               rmse=jnp.sum(jnp.where(ok, sc.rmse, 0.0)) / n_ok)
    return objective.aggregate(sc.J), aux
