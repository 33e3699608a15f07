"""Monte Carlo sweeps: a scenario stream evaluated in chunks, reduced to per-sample metrics.

``run_sweep(cfg, gains, n, seed, base, ranges)`` draws samples ``0 .. n-1`` of the
``sampling.sample_scenarios`` stream chunk by chunk (so n is not limited by memory), simulates each
chunk with ``rollout_batch`` (sharded over every device, micro-batched), and keeps per sample only
its metrics, its sampled parameters and its position-error norm on the logged time grid (for the
error envelope). Full trajectories are re-simulated afterwards, alone, for the k worst samples and
a few quantile samples (a sample is regenerated from its index).

Results do not depend on the chunk size (bitwise on one device: micro-batching) nor, beyond
round-off (~1e-5 m, the observers' sign amplifies it), on the device count. Multi-host: call
``jax.distributed.initialize()`` first; every process runs the same call (each chunk is sharded
over all global devices).

Statistics (``statistics``) are over the samples that did not diverge; a diverged sample counts as
a failure in the success rate and is reported separately, never as NaN.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics as M
from .sampling import PARAM_NAMES, ScenarioRanges, sample_scenarios
from .simulate import rollout_batch, validate_config
from .types import SimConfig

__all__ = ["METRICS", "SweepResult", "sample_metrics", "run_sweep", "statistics", "resimulate"]

METRICS = ("rmse", "max_error", "final_error", "settling_time", "sat_fraction")
QUANTILES = (50, 90, 95, 99)


def sample_metrics(log, settle_tol=0.1, t_from=None):
    """Per-sample metrics of a batched Log, numpy (B,): rmse = RMS of ||P - P_d|| (rows with
    t >= t_from), max_error and final_error of ||P - P_d||, settling_time (tol ``settle_tol`` m),
    sat_fraction (fraction of rows with any channel saturated), diverged (bool)."""
    e = np.linalg.norm(np.asarray(log.pos_error), axis=-1)
    t = np.asarray(log.t)
    w = np.ones_like(t) if t_from is None else (t >= t_from).astype(t.dtype)
    sat = np.any(np.asarray(log.u_cmd) != np.asarray(log.u_sat), axis=-1)
    return dict(rmse=np.sqrt(np.sum(e ** 2 * w, -1) / np.maximum(np.sum(w, -1), 1)),
                max_error=np.max(e * w, -1), final_error=e[..., -1],
                settling_time=np.asarray(M.settling_time(log, settle_tol)),
                sat_fraction=np.mean(sat, -1), diverged=np.asarray(log.diverged))


@dataclasses.dataclass
class SweepResult:
    """Per-sample arrays (leading axis n) and the settings that produced them.

    metrics: {name: (n,)} for METRICS and "diverged"; params: (n, 25), columns PARAM_NAMES;
    t: (n_log,) logged times; err: (n, n_log) float32 position-error norm (NaN-free: a diverged
    sample keeps its frozen value); success: (n,) bool; info: settings, timings."""

    metrics: dict
    params: np.ndarray
    t: np.ndarray
    err: np.ndarray
    success: np.ndarray
    info: dict

    def worst(self, k=8, metric="rmse"):
        """Indices of the k worst samples by ``metric`` (diverged samples first)."""
        v = np.where(self.metrics["diverged"], np.inf, self.metrics[metric])
        return np.argsort(-v, kind="stable")[:k]

    def quantile_samples(self, qs=(50, 90, 99), metric="rmse"):
        """{q: index of the non-diverged sample nearest the q-th percentile of ``metric``}."""
        ok = ~self.metrics["diverged"]
        if not ok.any():
            return {}
        v = self.metrics[metric]
        out = {}
        for q in qs:
            target = np.percentile(v[ok], q)
            idx = np.flatnonzero(ok)
            out[q] = int(idx[np.argmin(np.abs(v[idx] - target))])
        return out


def statistics(res: SweepResult) -> dict:
    """Per metric: mean, std, p50, p90, p95, p99, CVaR95 (mean of the worst 5 %), max, over the
    samples that did not diverge; plus n, n_diverged, success_rate (no divergence and final
    error below the tolerance) - plain floats, never NaN (None when no sample is left)."""
    ok = ~res.metrics["diverged"]
    out = dict(n=int(ok.size), n_diverged=int((~ok).sum()), success_rate=float(np.mean(res.success)))
    for name in METRICS:
        v = np.asarray(res.metrics[name], np.float64)[ok]
        if v.size == 0:
            out[name] = None
            continue
        out[name] = dict(mean=float(v.mean()), std=float(v.std()),
                         **{f"p{q}": float(np.percentile(v, q)) for q in QUANTILES},
                         cvar95=float(M.cvar(v, 0.95)), max=float(v.max()))
    return out


def _check(cfg, n, chunk, seed, success_tol):
    validate_config(cfg)
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
        raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
    if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2 ** 31):
        raise ValueError(f"seed must be an int in [0, 2**31), got {seed!r}")
    if not success_tol > 0:
        raise ValueError(f"success_tol must be > 0 m, got {success_tol}")


def run_sweep(cfg: SimConfig, gains, n: int, seed: int = 0, base=None, ranges: ScenarioRanges | None = None,
              chunk: int = 2048, success_tol: float = 0.5, settle_tol: float = 0.1, t_from=None,
              progress=None, micro_batch: int = 64) -> SweepResult:
    """Evaluate samples 0..n-1 of the (seed, base, ranges) stream with controller ``cfg.controller``.

    gains: one gain set for every sample. chunk: samples per rollout call (memory ~ chunk x
    n_log x 30 floats). success_tol: a sample succeeds when it did not diverge and its final error
    is below this (m). progress: callable(done, total, note) or None."""
    _check(cfg, n, chunk, seed, success_tol)
    ranges = ScenarioRanges.paper() if ranges is None else ranges
    mets, params, errs = {k: [] for k in METRICS + ("diverged",)}, [], []
    t0 = time.time()
    t_log = None
    for start in range(0, n, chunk):
        m = min(chunk, n - start)
        scs, P = sample_scenarios(seed, m, base, ranges, start=start)
        log = rollout_batch(cfg, gains, scs, micro_batch=micro_batch)
        # Bring the chunk to the host shard by shard before reducing it: a reduction on the
        # sharded arrays would be a second multi-device program whose cross-device gather can
        # stall on an oversubscribed CPU host (XLA's CPU collectives rendezvous with a timeout).
        log = jax.device_get(log.replace(ctrl={}))
        sm = sample_metrics(log, settle_tol, t_from)
        for k in mets:
            mets[k].append(sm[k])
        params.append(np.asarray(P))
        errs.append(np.linalg.norm(np.asarray(log.pos_error), axis=-1).astype(np.float32))
        t_log = np.asarray(log.t)[0]
        del log
        if progress is not None:
            progress(start + m, n, f"diverged {int(sum(x.sum() for x in mets['diverged']))}")
    wall = time.time() - t0
    metrics = {k: np.concatenate(v) for k, v in mets.items()}
    success = (~metrics["diverged"]) & (metrics["final_error"] < success_tol)
    info = dict(n=n, seed=seed, chunk=chunk, controller=cfg.controller, dt=cfg.dt, duration=cfg.duration,
                log_every=cfg.log_every, integrator=cfg.integrator, success_tol=success_tol,
                settle_tol=settle_tol, dtype=str(jnp.asarray(jax.tree_util.tree_leaves(gains)[0]).dtype), wall_s=wall,
                samples_per_s=n / wall, sample_steps_per_s=n * cfg.n_steps / wall,
                devices=jax.device_count(), ranges=dataclasses.asdict(ranges), param_names=list(PARAM_NAMES))
    return SweepResult(metrics=metrics, params=np.concatenate(params), t=t_log, err=np.concatenate(errs),
                       success=success, info=info)


def resimulate(cfg: SimConfig, gains, indices, seed: int = 0, base=None, ranges=None):
    """Full Logs (batched, in the order of ``indices``) of the given samples of a sweep's stream."""
    from .scenarios import stack, index
    scs = [index(sample_scenarios(seed, 1, base, ranges, start=int(i))[0], 0) for i in indices]
    return rollout_batch(cfg, gains, stack(scs))
