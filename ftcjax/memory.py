"""The memory a batched rollout's log will take, checked before anything is allocated.

``rollout_batch`` returns every logged row of every sample: B x n_log rows of the plant state,
reference, commands and the controller's diagnostics. At B = 4,096, 60 s, dt 1 ms and
``log_every=1`` that is tens of GB, and without a check the process grows until the system kills
it. ``check_log_memory`` computes the log's exact size (``jax.eval_shape`` of one sample's
rollout, cached per configuration and shapes) and refuses, naming the estimate and what to
change, when it exceeds ``LOG_MEMORY_FRACTION`` of the memory available (the host's MemAvailable
on a CPU; the device's free memory on an accelerator, where the log is made before it is copied
to the host).
"""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

from .closed_loop import rollout_impl

__all__ = ["LOG_MEMORY_FRACTION", "available_bytes", "log_bytes_per_sample", "check_log_memory", "LogMemoryError"]

LOG_MEMORY_FRACTION = 0.5
# Rows this large are far beyond any built-in controller's (~0.5 KB in float64): when even that
# bound fits, the exact size (a trace of one sample's rollout, ~1 s the first time) is skipped.
ROW_BYTES_BOUND = 64 * 1024


class LogMemoryError(MemoryError):
    """A rollout's log would not fit in memory (raised before anything is allocated)."""


def available_bytes(device=None) -> int | None:
    """Free memory where the log is made: the accelerator's (limit minus in use) or the host's
    MemAvailable (Linux; else the available physical pages); None if unknown."""
    device = jax.devices()[0] if device is None else device
    if device.platform != "cpu":
        try:
            st = device.memory_stats() or {}
            if "bytes_limit" in st:
                return int(st["bytes_limit"] - st.get("bytes_in_use", 0))
        except Exception:  # noqa: BLE001  (a backend without memory statistics)
            pass
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _spec(tree, drop_axis):
    return jax.tree_util.tree_map(
        lambda l: jax.ShapeDtypeStruct(
            np.shape(l)[1:] if drop_axis else np.shape(l), np.asarray(l).dtype if not hasattr(l, "dtype") else l.dtype
        ),
        tree,
    )


@functools.lru_cache(maxsize=64)
def _per_sample(cfg, gains_spec, sc_spec, treedefs):
    g = jax.tree_util.tree_unflatten(treedefs[0], gains_spec)
    s = jax.tree_util.tree_unflatten(treedefs[1], sc_spec)
    out = jax.eval_shape(functools.partial(rollout_impl, cfg), g, s)
    return int(sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(out)))


def log_bytes_per_sample(cfg, gains, scenarios, gains_batched: bool = False) -> int:
    """Exact bytes of one sample's Log for this configuration and these shapes (``scenarios``
    batched; ``gains`` batched if ``gains_batched``)."""
    g, s = _spec(gains, gains_batched), _spec(scenarios, True)
    gl, gd = jax.tree_util.tree_flatten(g)
    sl, sd = jax.tree_util.tree_flatten(s)
    return _per_sample(cfg, tuple(gl), tuple(sl), (gd, sd))


def check_log_memory(cfg, gains, scenarios, batch: int, gains_batched: bool = False, what: str = "rollout_batch"):
    """Raise ``LogMemoryError`` if ``batch`` samples' logs would exceed ``LOG_MEMORY_FRACTION``
    of the available memory; returns the exact size in bytes, or None when a generous bound
    (``ROW_BYTES_BOUND`` per row) already fits."""
    have = available_bytes()
    if have is None or batch * cfg.n_log * ROW_BYTES_BOUND <= LOG_MEMORY_FRACTION * have:
        return None
    need = batch * log_bytes_per_sample(cfg, gains, scenarios, gains_batched)
    if need > LOG_MEMORY_FRACTION * have:
        raise LogMemoryError(
            f"{what}: the log of {batch} samples would take {need / 1e9:.2f} GB ({cfg.n_log} rows of "
            f"{need // max(batch * cfg.n_log, 1)} bytes each), more than {LOG_MEMORY_FRACTION:.0%} of the "
            f"{have / 1e9:.2f} GB available; raise log_every (now {cfg.log_every}), shorten duration "
            f"(now {cfg.duration} s), or simulate fewer samples per call (a sweep's --chunk)")
    return need
