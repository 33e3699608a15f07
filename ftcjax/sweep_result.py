"""A sweep's results: the per-sample metrics of a batched log (``sample_metrics``), the arrays a
sweep keeps (``SweepResult``) and their statistics over the samples that did not diverge
(``statistics``, ``fault_statistics``). ``ftcjax.sweep`` produces them and re-exports these names."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from . import metrics as M
from .sampling import PARAM_NAMES

__all__ = ["METRICS", "QUANTILES", "hover_inputs", "sample_metrics", "SweepResult", "statistics", "fault_statistics"]

METRICS = ("rmse", "max_error", "final_error", "settling_time", "sat_any_fraction", "effort")
QUANTILES = (50, 90, 95, 99)


def hover_inputs(scenarios):
    """(B, 4) hover input of each sample's true plant: u_t = m g / k_f, no moments."""
    h = jnp.asarray(scenarios.plant.hover_throttle)
    z = jnp.zeros_like(h)
    return jnp.stack([h, z, z, z], -1)


def sample_metrics(log, scenarios, settle_tol=0.1, t_from=None):
    """Per-sample metrics of a batched Log, numpy (B,), all from ``ftcjax.metrics``: rmse
    (``rmse_norm``, rows with t >= t_from), max_error, final_error (of ||P - P_d||), settling_time
    (tol ``settle_tol`` m), sat_any_fraction (fraction of rows with any channel saturated),
    effort (``effort``: time-mean ||u_sat - u_hover||^2), diverged (bool)."""
    return dict(rmse=np.asarray(M.rmse_norm(log, t_from)), max_error=np.asarray(M.max_error(log, t_from)),
                final_error=np.asarray(M.final_error(log)), settling_time=np.asarray(M.settling_time(log, settle_tol)),
                sat_any_fraction=np.asarray(M.sat_any_fraction(log)),
                effort=np.asarray(M.effort(log, hover_inputs(scenarios))), diverged=np.asarray(log.diverged),
                invalid=np.asarray(log.invalid if log.invalid is not None else np.zeros_like(log.diverged)))


@dataclasses.dataclass
class SweepResult:
    """Per-sample arrays (leading axis n) and the settings that produced them.

    metrics: {name: (n,)} for METRICS and "diverged"; params: (n, len(PARAM_NAMES)), columns PARAM_NAMES;
    t: (n_log,) logged times; err: (n, n_log) float32 position-error norm (NaN-free: a diverged
    sample keeps its frozen value); success: (n,) bool; info: settings, timings."""

    metrics: dict
    params: np.ndarray
    t: np.ndarray
    err: np.ndarray
    success: np.ndarray
    info: dict
    spec: Any = None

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
    if "invalid" in res.metrics:                      # of the diverged: a non-finite input (reference, measurement)
        out["n_invalid_input"] = int(np.sum(res.metrics["invalid"]))
    for name in METRICS:
        v = np.asarray(res.metrics[name], np.float64)[ok]
        if v.size == 0:
            out[name] = None
            continue
        out[name] = dict(mean=float(v.mean()), std=float(v.std()),
                         **{f"p{q}": float(np.percentile(v, q)) for q in QUANTILES},
                         cvar95=float(M.cvar(v, 0.95)), max=float(v.max()))
    faults = fault_statistics(res)
    if faults is not None:
        out["faults"] = faults
    return out


def fault_statistics(res: SweepResult, eff_max: float = 0.7):
    """Success and RMSE of the samples without a motor fault, with one, and with the faulted
    motor at or below ``eff_max`` effectiveness; None when no sample has a fault."""
    motor = res.params[:, PARAM_NAMES.index("fault_motor")]
    eff = res.params[:, PARAM_NAMES.index("fault_eff")]
    hit = motor >= 0
    if not hit.any():
        return None

    def part(mask):
        ok = mask & ~res.metrics["diverged"]
        return dict(n=int(mask.sum()), success_rate=float(res.success[mask].mean()) if mask.any() else None,
                    n_diverged=int((mask & res.metrics["diverged"]).sum()),
                    rmse_mean=float(res.metrics["rmse"][ok].mean()) if ok.any() else None)
    return dict(healthy=part(~hit), faulted=part(hit), eff_max=eff_max, faulted_below=part(hit & (eff <= eff_max)))
