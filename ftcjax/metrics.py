"""Tracking and effort metrics on a Log.

Every function works on one sample's Log (time on axis 0) and on a batched Log (time on axis 1):
time is always the second-to-last axis of vector fields. Metrics are computed from the logged
rows (every ``log_every`` steps), so time fractions have that resolution.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .types import Log

__all__ = [
    "position_rmse",
    "mse_norm",
    "rmse_norm",
    "error_norm",
    "max_error",
    "final_error",
    "max_abs_error",
    "final_abs_error",
    "steady_abs_error",
    "steady_abs_error_std",
    "sat_fraction",
    "sat_any_fraction",
    "sat_excess",
    "thrust_headroom",
    "effort",
    "desaturation_time",
    "settling_time",
    "near_crash",
    "summary",
    "CHANNELS",
    "tail_count",
    "cvar",
]

CHANNELS = ("ut", "uphi", "utheta", "upsi")


def _window(log: Log, t_from):
    """(N,) weights selecting rows with t >= t_from (all rows if None)."""
    if t_from is None:
        return jnp.ones_like(log.t)
    return (log.t >= t_from).astype(log.t.dtype)


def _wmean(x, w):
    """Weighted mean over the time axis (-2) of x (..., N, k) with weights w (..., N)."""
    return jnp.sum(x * w[..., None], -2) / jnp.maximum(jnp.sum(w, -1), 1.0)[..., None]


def position_rmse(log: Log, t_from=None):
    """(..., 3) per-axis RMS of P - P_d over rows with t >= t_from."""
    e = log.pos_error
    return jnp.sqrt(_wmean(e * e, _window(log, t_from)))


def mse_norm(log: Log, t_from=None):
    """(...) mean of ||P - P_d||^2 over rows with t >= t_from (``rmse_norm`` squared, with a
    finite gradient at zero error)."""
    e = log.pos_error
    return _wmean(jnp.sum(e * e, -1, keepdims=True), _window(log, t_from))[..., 0]


def rmse_norm(log: Log, t_from=None):
    """(...) RMS of ||P - P_d||."""
    return jnp.sqrt(mse_norm(log, t_from))


def error_norm(log: Log):
    """(..., N) ||P - P_d|| at each logged row."""
    e = log.pos_error
    return jnp.sqrt(jnp.sum(e * e, -1))


def max_error(log: Log, t_from=None):
    """(...) max of ||P - P_d|| over rows with t >= t_from."""
    return jnp.max(error_norm(log) * _window(log, t_from), -1)


def final_error(log: Log):
    """(...) ||P - P_d|| at the last row (t = duration)."""
    return error_norm(log)[..., -1]


def max_abs_error(log: Log, t_from=None):
    """(..., 3) per-axis max |P - P_d| over rows with t >= t_from."""
    w = _window(log, t_from)
    return jnp.max(jnp.abs(log.pos_error) * w[..., None], -2)


def final_abs_error(log: Log):
    """(..., 3) |P - P_d| at the last row (t = duration)."""
    return jnp.abs(log.pos_error[..., -1, :])


def steady_abs_error(log: Log, window: float = 5.0):
    """(..., 3) mean |P - P_d| over the last ``window`` seconds."""
    t_end = log.t[..., -1:]
    w = (log.t >= t_end - window - 1e-9).astype(log.t.dtype)
    return _wmean(jnp.abs(log.pos_error), w)


def steady_abs_error_std(log: Log, window: float = 5.0):
    """(..., 3) standard deviation of |P - P_d| over the last ``window`` seconds: the steady
    error's fluctuation (the observers' chatter), against which a difference of two steady
    errors is judged."""
    t_end = log.t[..., -1:]
    w = (log.t >= t_end - window - 1e-9).astype(log.t.dtype)
    a = jnp.abs(log.pos_error)
    m = _wmean(a, w)
    return jnp.sqrt(_wmean((a - m[..., None, :]) ** 2, w))


def _saturated(log: Log):
    return log.u_cmd != log.u_sat


def sat_fraction(log: Log):
    """(..., 4) fraction of logged rows in which each channel (u_t, u_phi, u_theta, u_psi) is
    saturated (command outside its limits, Eq. 10)."""
    return jnp.mean(_saturated(log).astype(log.t.dtype), -2)


def sat_any_fraction(log: Log):
    """(...) fraction of logged rows in which at least one channel is saturated (the Monte Carlo
    sweeps' figure; ``sat_fraction`` is per channel)."""
    return jnp.mean(jnp.any(_saturated(log), -1).astype(log.t.dtype), -1)


def sat_excess(log: Log, u_min, u_max):
    """(...) time-mean over rows of sum_i relu(|u_c,i - mid_i| - half_i)^2, the squared excess of
    each command over its limits (mid/half: centre and half-width of [u_min, u_max], (..., 4)): a
    smooth stand-in for the time in saturation (whose gradient is zero almost everywhere)."""
    lo, hi = jnp.asarray(u_min)[..., None, :], jnp.asarray(u_max)[..., None, :]
    mid, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    ex = jnp.maximum(jnp.abs(log.u_cmd - mid) - half, 0.0)
    return jnp.mean(jnp.sum(ex * ex, -1), -1)


def thrust_headroom(log: Log, u_min, u_max, start: float = 0.9):
    """(...) time-mean over rows of relu((u_t - s) / (u_max,t - s))^2 with s = u_min,t + start
    (u_max,t - u_min,t): how deep the applied collective thrust (``u_sat``'s first channel) went
    into the top ``1 - start`` of its range, 1 at the limit. A smooth, graded stand-in for the
    time spent without thrust headroom, which a controller that clips its own command at the limit
    (so that ``sat_excess`` stays 0) still shows: a vehicle flown with the thrust pinned at its
    limit has no authority left for attitude."""
    lo, hi = jnp.asarray(u_min)[..., None, 0], jnp.asarray(u_max)[..., None, 0]
    s = lo + start * (hi - lo)
    r = jnp.maximum(log.u_sat[..., 0] - s, 0.0) / (hi - s)
    return jnp.mean(r * r, -1)


def effort(log: Log, u_hover, commanded: bool = False):
    """(...) time-mean over rows of ||u - u_hover||^2, u the saturated inputs (or the commands,
    ``commanded=True``) and u_hover (..., 4) the hover input (u_t = m g / k_f, no moments)."""
    u = log.u_cmd if commanded else log.u_sat
    d = u - jnp.asarray(u_hover)[..., None, :]
    return jnp.mean(jnp.sum(d * d, -1), -1)


def _time_after_last(flag, t):
    """(...) the logged time right after the last row where ``flag`` holds (0 if it never holds;
    the final time if it holds at the end)."""
    n = flag.shape[-1]
    last = jnp.max(jnp.where(flag, jnp.arange(n), -1), -1)
    nxt = jnp.minimum(last + 1, n - 1)
    return jnp.where(last < 0, jnp.zeros_like(t[..., 0]), jnp.take_along_axis(t, nxt[..., None], -1)[..., 0])


def desaturation_time(log: Log, channel: int = 0):
    """(...) first time after which the channel stays inside its limits (0 if never saturated;
    the final time if still saturated at the end)."""
    return _time_after_last(_saturated(log)[..., channel], log.t)


def settling_time(log: Log, tol: float = 0.05):
    """(...) first time after which ||P - P_d|| stays below ``tol`` m (the final time if never)."""
    return _time_after_last(error_norm(log) > tol, log.t)


def tail_count(n: int, level: float) -> int:
    """How many of n samples the CVaR at ``level`` averages: the worst ceil((1 - level) n), >= 1."""
    return max(1, int(math.ceil((1.0 - level) * n - 1e-9)))


def cvar(x, level: float = 0.95):
    """CVaR_level of the values ``x`` (last axis): the mean of the worst (largest)
    ``tail_count(n, level)`` of them."""
    x = jnp.asarray(x)
    k = tail_count(x.shape[-1], level)
    return jnp.mean(jax.lax.top_k(x, k)[0], -1)


def _bounded_excess(x):
    """r^2 / (1 + r^2) with r = max(x - 1, 0): 0 up to x = 1, C^1, rising to 1."""
    r = jnp.maximum(x - 1.0, 0.0)
    return r * r / (1.0 + r * r)


def near_crash(log: Log, error: float = 2.0, tilt_deg: float = 60.0, rate: float = 10.0,
               sharpness: float = 10.0):
    """(...) how close the flight came to crashing: a soft maximum over the logged rows of

        d = b(||P - P_d||^2 / error^2) + b((1 - cos tilt) / (1 - cos tilt_deg)) + b(||omega||^2 / rate^2)

    with b(x) = r^2 / (1 + r^2), r = max(x - 1, 0): each part 0 while its quantity stays below its
    threshold (position error ``error`` m, tilt of the body z axis from the vertical ``tilt_deg``,
    body rate ``rate`` rad/s), C^1, and bounded by 1, so d is in [0, 3]. The tilt is read from the
    quaternion as 1 - cos tilt = 2 (x^2 + y^2), the norms squared: no square root or arccos, so the
    value is smooth everywhere, zero error included. The soft maximum is
    log(mean_rows exp(sharpness d)) / sharpness, between the rows' mean and their maximum
    (sharpness -> inf: the maximum), exactly 0 when every row is below every threshold."""
    e2 = jnp.sum(log.pos_error ** 2, -1)
    q = log.state.quat
    one_minus_cos = 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    c0 = 1.0 - jnp.cos(jnp.deg2rad(jnp.asarray(tilt_deg, one_minus_cos.dtype)))
    w2 = jnp.sum(log.state.omega_b ** 2, -1)
    d = _bounded_excess(e2 / error ** 2) + _bounded_excess(one_minus_cos / c0) + _bounded_excess(w2 / rate ** 2)
    n = d.shape[-1]
    return (jax.nn.logsumexp(sharpness * d, -1) - jnp.log(jnp.asarray(n, d.dtype))) / sharpness


def summary(log: Log, steady_window: float = 5.0) -> dict:
    """The results.json schema for one sample: plain Python numbers and lists."""

    def lst(x):
        return np.asarray(x).tolist()

    sf = np.asarray(sat_fraction(log))
    return {
        "rmse": lst(position_rmse(log)),
        "rmse_norm": float(rmse_norm(log)),
        "final_abs_error": lst(final_abs_error(log)),
        "steady_abs_error": lst(steady_abs_error(log, steady_window)),
        "steady_abs_error_std": lst(steady_abs_error_std(log, steady_window)),
        "max_abs_error": lst(max_abs_error(log)),
        "sat_fraction": {c: float(v) for c, v in zip(CHANNELS, sf, strict=True)},
        "desaturation_time": float(desaturation_time(log)),
        "settling_time": float(settling_time(log)),
        "diverged": bool(log.diverged),
        "finite": bool(np.all(np.isfinite(np.asarray(log.state.pos_w)))
                       and np.all(np.isfinite(np.asarray(log.u_cmd)))),
    }
