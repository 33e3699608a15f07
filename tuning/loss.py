"""The tuning loss: a Monte Carlo tracking cost over a scenario batch.

Per sample (from the logged rows, time step dt * log_every):

    J = int ||P - P_d||^2 dt                                       (tracking, m^2 s)
      + w_sat * int sum_i relu(|u_c,i - mid_i| - half_i)^2 dt      (command beyond the limits)
      + w_effort * int ||u_c - u_hover||^2 dt                      (control effort)

where mid/half are the centre and half-width of each channel's limits (Eq. 10) and u_hover is the
plant's hover command. The saturation term is the squared excess of the command over its limits,
a smooth stand-in for "time in saturation" (whose gradient is zero almost everywhere). Defaults
w_sat = 0.01, w_effort = 1e-3: both a few percent of the tracking term at the paper's gains.

The batch loss is the mean of J over the samples that did not diverge (``mask``), or, with
``cvar`` = a in (0, 1), the mean of the worst (1 - a) fraction (CVaR_a). Diverged samples are masked
out (their frozen states are finite, so their gradient is zero, not NaN) and counted.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

import ftcjax

__all__ = ["LossConfig", "per_sample_cost", "sample_weights", "sample_cost", "batch_loss"]


@dataclasses.dataclass(frozen=True)
class LossConfig:
    w_sat: float = 0.01
    w_effort: float = 1e-3
    cvar: float | None = None

    def validate(self):
        if self.w_sat < 0 or self.w_effort < 0:
            raise ValueError(f"w_sat and w_effort must be >= 0, got {self.w_sat}, {self.w_effort}")
        if self.cvar is not None and not 0.0 < self.cvar < 1.0:
            raise ValueError(f"cvar must be None or in (0, 1), got {self.cvar}")
        return self


def per_sample_cost(log, scenarios, dt_log, lc: LossConfig):
    """(B,) cost J of each sample of a batched Log (see module docstring) and its parts, from
    ``ftcjax.metrics``: each time integral is the metric's time-mean times the logged span
    (rows x dt_log)."""
    span = log.t.shape[-1] * dt_log
    hover = jnp.stack([scenarios.plant.hover_throttle] + [jnp.zeros_like(scenarios.plant.hover_throttle)] * 3, -1)
    track = ftcjax.metrics.mse_norm(log) * span
    sat = ftcjax.metrics.sat_excess(log, scenarios.plant.u_min, scenarios.plant.u_max) * span
    effort = ftcjax.metrics.effort(log, hover, commanded=True) * span
    return track + lc.w_sat * sat + lc.w_effort * effort, dict(track=track, sat=sat, effort=effort)


def sample_weights(J, ok, lc: LossConfig):
    """(B,) weights w with loss = w . J: 1/n over the samples that did not diverge, or 1/k on the
    k = tail_count(n, cvar) largest of them (CVaR). Piecewise constant in J, so the loss's gradient
    is w . (per-sample gradients)."""
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    if lc.cvar is None:
        return jnp.where(ok, 1.0, 0.0) / n_ok
    B = J.shape[0]
    k = ftcjax.metrics.tail_count(B, lc.cvar)
    Jm = jnp.where(ok, J, -jnp.inf)
    thresh = jax.lax.top_k(Jm, k)[0][-1]
    top = ok & (Jm >= thresh)
    return jnp.where(top, 1.0, 0.0) / jnp.maximum(jnp.sum(top), 1)


def sample_cost(cfg, gains, scenario, lc: LossConfig = LossConfig()):
    """One sample's (J, ok (not diverged), RMSE): a single rollout (``ftcjax.rollout``), so that
    it can be vmapped together with its gradient (per-sample gradients at the cost of one batch
    reverse pass)."""
    log = ftcjax.rollout(cfg, gains, scenario)
    add = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # noqa: E731
    J, _ = per_sample_cost(add(log), add(scenario), cfg.dt * cfg.log_every, lc)
    return J[0], ~log.diverged, ftcjax.metrics.rmse_norm(log)


def batch_loss(cfg, gains, scenarios, lc: LossConfig = LossConfig()):
    """(loss, aux) for one gain set over a batched scenario; jit/grad-able. aux: n_diverged,
    mean tracking part, mean RMSE (m) over non-diverged samples."""
    # shard=True: inside the jitted gradient the batch is split over every device by shard_map
    # (measured, 2 host devices, B = 1,024 x 500 steps, float32: 2.6e5 sample-steps/s against
    # 1.5e5 when left to jit's partitioner).
    log = ftcjax.rollout_batch(cfg, gains, scenarios, micro_batch=0, shard=True)
    J, parts = per_sample_cost(log, scenarios, cfg.dt * cfg.log_every, lc)
    ok = ~log.diverged
    J = jnp.where(ok, J, 0.0)
    w = sample_weights(J, ok, lc)
    loss = jnp.sum(w * J)
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    rmse = ftcjax.metrics.rmse_norm(log)
    aux = dict(n_diverged=jnp.sum(~ok), track=jnp.sum(jnp.where(ok, parts["track"], 0.0)) / n_ok,
               rmse=jnp.sum(jnp.where(ok, rmse, 0.0)) / n_ok)
    return loss, aux
