"""Monte Carlo sweeps: a scenario stream evaluated in chunks, reduced to per-sample metrics.

``run_sweep(cfg, gains, n, seed, base, ranges)`` draws samples ``0 .. n-1`` of the
``sampling.sample_scenarios`` stream chunk by chunk (so n is not limited by memory), simulates each
chunk with ``rollout_batch`` (sharded over every device, micro-batched), and keeps per sample only
its metrics, its sampled parameters and its position-error norm on the logged time grid (for the
error envelope). Full trajectories are re-simulated afterwards for the k worst samples and a few
quantile samples (``resimulate``: a sample is regenerated from its index, within its chunk and at
its micro-batch position, so the trajectory is bitwise the one scored).

Results do not depend on the chunk size (bitwise on one device: micro-batching) nor, beyond
round-off (~1e-5 m, the observers' sign amplifies it), on the device count. Multi-host: call
``jax.distributed.initialize()`` first; every process runs the same call (each chunk is sharded
over all global devices).

Statistics (``statistics``) are over the samples that did not diverge; a diverged sample counts as
a failure in the success rate and is reported separately, never as NaN.

Durability: with ``out_dir``, each finished chunk's per-sample results are written there
atomically (``<start>.npz``, with a hash of every setting that produced them); ``resume=True``
loads the finished chunks whose hash matches and computes only the rest, so an interrupted sweep
resumed gives the same arrays as an uninterrupted one (bitwise on the same devices). A chunk file
written with other settings is refused, never mixed in. ``load_partial`` rebuilds the result of
whatever chunks finished (``info["complete"]`` False) for a partial summary.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from typing import Any, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics as M
from .controllers.registry import controller_label
from .files import save_npz
from .sampling import PARAM_NAMES, ScenarioRanges, sample_scenarios
from .scenarios import Scenario, index, stack
from .simulate import resolve_micro_batch, rollout_batch, validate_config
from .sweep_result import (  # noqa: F401  (the results' API, re-exported: ftcjax.sweep is where users look)
    METRICS,
    QUANTILES,
    SweepResult,
    fault_statistics,
    hover_inputs,
    sample_metrics,
    statistics,
)
from .types import SimConfig

__all__ = [
    "METRICS",
    "SweepResult",
    "sample_metrics",
    "run_sweep",
    "statistics",
    "fault_statistics",
    "resimulate",
    "SweepSpec",
    "settings_key",
    "load_partial",
]

@dataclasses.dataclass(frozen=True, eq=False)
class SweepSpec:
    """One sweep: samples 0..n-1 of the (seed, base, ranges) stream, simulated in chunks of
    ``chunk`` with groups of ``micro_batch`` (``rollout_batch``), a sample succeeding when it did
    not diverge and its final error is below ``success_tol`` (m), settling at ``settle_tol`` (m),
    RMSE over t >= ``t_from``. The one description ``run_sweep``, ``load_partial``,
    ``resimulate``, the settings hash and the command line share. ``resolved()`` fills the
    defaults (base: Case 2; ranges: ``ScenarioRanges.paper()``) and resolves "auto" once, for a
    full chunk, so a sample's result does not depend on which chunk it falls in."""

    n: int
    seed: int = 0
    base: Any = None
    ranges: Any = None
    chunk: int = 2048
    success_tol: float = 0.5
    settle_tol: float = 0.1
    t_from: Optional[float] = None
    micro_batch: Union[int, str] = "auto"

    def check(self, cfg):
        validate_config(cfg)
        if not (isinstance(self.n, (int, np.integer)) and self.n >= 1):
            raise ValueError(f"n must be an int >= 1, got {self.n!r}")
        if not (isinstance(self.chunk, (int, np.integer)) and self.chunk >= 1):
            raise ValueError(f"chunk must be an int >= 1, got {self.chunk!r}")
        if not (isinstance(self.seed, (int, np.integer)) and 0 <= self.seed < 2 ** 31):
            raise ValueError(f"seed must be an int in [0, 2**31), got {self.seed!r}")
        if not self.success_tol > 0:
            raise ValueError(f"success_tol must be > 0 m, got {self.success_tol}")
        return self

    def resolved(self) -> "SweepSpec":
        return dataclasses.replace(
            self, base=Scenario.case2() if self.base is None else self.base,
            ranges=ScenarioRanges.paper() if self.ranges is None else self.ranges,
            micro_batch=resolve_micro_batch(self.micro_batch, min(self.n, self.chunk), jax.device_count()))

    def key(self, cfg, gains) -> str:
        """A hash of everything that determines the per-sample results (the simulation settings,
        the gains, the sample stream and the chunking) of a resolved spec."""
        return settings_key(cfg, gains, self.seed, self.base, self.ranges, self.chunk, self.settle_tol, self.t_from,
                            self.micro_batch)


def _spec_of(n, seed, base, ranges, chunk, success_tol, settle_tol, t_from, micro_batch) -> SweepSpec:
    """A SweepSpec from run_sweep's and load_partial's loose arguments (``n`` may be the spec)."""
    if isinstance(n, SweepSpec):
        return n
    return SweepSpec(n=n, seed=seed, base=base, ranges=ranges, chunk=chunk, success_tol=success_tol,
                     settle_tol=settle_tol, t_from=t_from, micro_batch=micro_batch)


def _digest(h, tree):
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(str(jax.tree_util.tree_structure(tree)).encode())


def settings_key(cfg, gains, seed, base, ranges, chunk, settle_tol, t_from, micro_batch):
    """A hash of everything that determines a sweep's per-sample results (the simulation
    settings, the gains, the sample stream and the chunking)."""
    h = hashlib.sha256()
    cfg_d = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    cfg_d.update(
        controller=controller_label(cfg.controller), integrator=str(getattr(cfg.integrator, "name", cfg.integrator))
    )
    h.update(json.dumps(dict(cfg=cfg_d, seed=int(seed), ranges=dataclasses.asdict(ranges),
                             chunk=int(chunk), settle_tol=float(settle_tol), t_from=t_from,
                             micro_batch=micro_batch), sort_keys=True, default=str).encode())
    _digest(h, gains)
    _digest(h, base)
    return h.hexdigest()[:32]


def _chunk_path(out_dir, start):
    return os.path.join(out_dir, f"{start:010d}.npz")


def _save_chunk(out_dir, start, key, part):
    save_npz(_chunk_path(out_dir, start), key=np.asarray(key), **part)   # a full disk: no stray temporary


def _load_chunk(out_dir, start, key, m=None):
    """The saved chunk at ``start``, None if there is none or it cannot be read (truncated,
    corrupt, or missing arrays: named in a one-line warning on stderr, then recomputed);
    ValueError if it was written by a sweep with other settings."""
    path = _chunk_path(out_dir, start)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as d:
            stored = str(d["key"])
            part = {k: d[k] for k in d.files if k != "key"}       # reads (and CRC-checks) every array
        missing = [k for k in METRICS + ("diverged", "params", "err", "t") if k not in part]
        if missing:
            raise ValueError(f"missing {', '.join(missing)}")
        if m is not None and any(len(part[k]) != m for k in METRICS + ("diverged", "params", "err")):
            raise ValueError(f"holds another number of samples than the chunk's {m}")
    except Exception as e:   # BadZipFile, a bad CRC, EOFError, OSError, a pickle refused, a short array
        if isinstance(e, OSError) and not os.access(path, os.R_OK):
            raise
        sys.stderr.write(f"warning: chunk {path} is unreadable ({type(e).__name__}: {e}); recomputing it\n")
        return None
    if stored != key:
        raise ValueError(f"{path} was written by a sweep with other settings (hash {stored}, "
                         f"this sweep {key}); use another output folder or remove it")
    return part


def _assemble(parts, cfg, gains, sp: SweepSpec, wall, resumed, complete):
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in METRICS + ("diverged",)}
    metrics["invalid"] = np.concatenate([p.get("invalid", np.zeros_like(p["diverged"])) for p in parts])
    success = (~metrics["diverged"]) & (metrics["final_error"] < sp.success_tol)
    done = int(metrics["rmse"].size)
    info = dict(n=sp.n, n_done=done, complete=complete, resumed_chunks=resumed, seed=sp.seed, chunk=sp.chunk,
                micro_batch=sp.micro_batch,
                controller=controller_label(cfg.controller), dt=cfg.dt, duration=cfg.duration, log_every=cfg.log_every,
                integrator=cfg.integrator, success_tol=sp.success_tol, settle_tol=sp.settle_tol,
                dtype=str(jnp.asarray(jax.tree_util.tree_leaves(gains)[0]).dtype), wall_s=wall,
                samples_per_s=done / max(wall, 1e-9), sample_steps_per_s=done * cfg.n_steps / max(wall, 1e-9),
                devices=jax.device_count(), ranges=dataclasses.asdict(sp.ranges), param_names=list(PARAM_NAMES))
    return SweepResult(metrics=metrics, params=np.concatenate([p["params"] for p in parts]), t=parts[0]["t"],
                       err=np.concatenate([p["err"] for p in parts]), success=success, info=info, spec=sp)


def run_sweep(
    cfg: SimConfig,
    gains,
    n,
    seed: int = 0,
    base=None,
    ranges: ScenarioRanges | None = None,
    chunk: int = 2048,
    success_tol: float = 0.5,
    settle_tol: float = 0.1,
    t_from=None,
    progress=None,
    micro_batch: int | str = "auto",
    out_dir: str | None = None,
    resume: bool = False,
) -> SweepResult:
    """Evaluate samples 0..n-1 of the (seed, base, ranges) stream with controller ``cfg.controller``.

    n: the number of samples, or a ``SweepSpec`` (then the loose settings after it are not read).
    gains: one gain set for every sample. chunk: samples per rollout call (memory ~ chunk x
    n_log x 30 floats). success_tol: a sample succeeds when it did not diverge and its final error
    is below this (m). progress: callable(done, total, note) or None. out_dir: write each
    finished chunk there (see the module docstring); resume: reuse the finished chunks found
    there (without it, finding any is an error: nothing is overwritten silently). micro_batch:
    as in ``rollout_batch``; ``"auto"`` is resolved once, for a full chunk, and that size is used
    for every chunk (the last, shorter one included), so a sample's result does not depend on
    which chunk it falls in (``info["micro_batch"]``; the resolved spec is ``result.spec``)."""
    sp = _spec_of(n, seed, base, ranges, chunk, success_tol, settle_tol, t_from, micro_batch).check(cfg).resolved()
    key = sp.key(cfg, gains) if out_dir else None
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        found = sorted(f for f in os.listdir(out_dir) if f.endswith(".npz") and not f.startswith("."))
        if found and not resume:
            raise ValueError(f"{out_dir} already holds {len(found)} finished chunk(s); pass resume=True to "
                             "continue that sweep, or use another folder")
    parts, resumed = [], 0
    t0 = time.time()
    n_div = 0
    for start in range(0, sp.n, sp.chunk):
        m = min(sp.chunk, sp.n - start)
        part = _load_chunk(out_dir, start, key, m) if (out_dir and resume) else None
        if part is not None:
            resumed += 1
        else:
            part = _run_chunk(cfg, gains, sp, start, m)
            if out_dir and jax.process_index() == 0:      # one writer; every process reads on resume
                _save_chunk(out_dir, start, key, part)
        parts.append(part)
        n_div += int(np.sum(part["diverged"]))
        if progress is not None:
            progress(start + m, sp.n, f"diverged {n_div}" + (f", {resumed} chunk(s) resumed" if resumed else ""))
    return _assemble(parts, cfg, gains, sp, time.time() - t0, resumed, True)


def _run_chunk(cfg, gains, sp: SweepSpec, start, m, profile: dict | None = None):
    """One chunk's per-sample results (metrics, sampled parameters, error norm on the log grid).
    ``profile``: a dict that receives the seconds of each piece ("sample", "rollout", "to_host",
    "metrics"); timing waits for each piece (the benchmark's sweep profile)."""
    clock = _clock(profile)
    scs, P = clock("sample", sample_scenarios, sp.seed, m, sp.base, sp.ranges, start=start)
    log = clock("rollout", rollout_batch, cfg, gains, scs, micro_batch=sp.micro_batch)
    # Bring the chunk to the host shard by shard before reducing it: a reduction on the sharded
    # arrays would be a second multi-device program whose cross-device gather can stall on an
    # oversubscribed CPU host (XLA's CPU collectives rendezvous with a timeout).
    log = clock("to_host", jax.device_get, log.replace(ctrl={}))

    def metrics():
        part = sample_metrics(log, scs, sp.settle_tol, sp.t_from)
        part.update(params=np.asarray(P), err=np.asarray(M.error_norm(log)).astype(np.float32),
                    t=np.asarray(log.t)[0])
        return part
    return clock("metrics", metrics)


def _clock(profile):
    if profile is None:
        return lambda name, f, *a, **k: f(*a, **k)

    def run(name, f, *a, **k):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*a, **k))
        profile[name] = profile.get(name, 0.0) + time.perf_counter() - t0
        return out
    return run


def load_partial(out_dir, cfg: SimConfig, gains, n, seed: int = 0, base=None, ranges=None, chunk: int = 2048,
                 success_tol: float = 0.5, settle_tol: float = 0.1, t_from=None, micro_batch: int | str = "auto"):
    """The ``SweepResult`` of the chunks of this sweep (``n``: a count or a ``SweepSpec``) that
    finished in ``out_dir`` (leading chunks, in order), ``info["complete"]`` False if some are
    missing; None if none finished."""
    sp = _spec_of(n, seed, base, ranges, chunk, success_tol, settle_tol, t_from, micro_batch).resolved()
    key = sp.key(cfg, gains)
    parts = []
    for start in range(0, sp.n, sp.chunk):
        part = _load_chunk(out_dir, start, key) if os.path.isdir(out_dir) else None
        if part is None:
            break
        parts.append(part)
    if not parts:
        return None
    complete = sum(p["rmse"].size for p in parts) == sp.n
    return _assemble(parts, cfg, gains, sp, 0.0, len(parts), complete)


def resimulate(cfg: SimConfig, gains, indices, seed: int = 0, base=None, ranges=None, *, micro_batch=0,
               chunk: int | None = None, n: int | None = None, sweep: SweepSpec | None = None):
    """Full Logs (batched, in the order of ``indices``) of the given samples of a sweep's stream.

    sweep: the sweep's ``SweepSpec`` (``SweepResult.spec``); or micro_batch, chunk, n: its
    (``SweepResult.info["micro_batch"]``, ``["chunk"]``, ``["n"]``).
    With them, each sample is drawn within its own chunk (the sampler's vectorised
    arithmetic rounds by batch layout) and simulated at its sweep position modulo the
    micro-batch (``rollout_batch``'s reproducibility rule), so its trajectory is bitwise the one
    the sweep scored on the same devices; samples whose positions collide go into further groups,
    filled with copies. Without them, or with micro_batch 0 (one vmap per device), the samples
    are drawn one by one and run as one batch, and agree with the scored run only to round-off
    (~1e-4 m on the paper's law, whose observers amplify it)."""
    if sweep is not None:                         # a sweep's (resolved) spec: its stream and layout
        sp = sweep.resolved()                     # idempotent: a resolved spec is returned as it is
        seed, base, ranges, micro_batch, chunk, n = sp.seed, sp.base, sp.ranges, sp.micro_batch, sp.chunk, sp.n
    indices = [int(i) for i in indices]
    if chunk:
        starts = sorted({i - i % chunk for i in indices})
        drawn = {c: sample_scenarios(seed, min(chunk, (n if n else c + chunk) - c), base, ranges, start=c)[0]
                 for c in starts}
        scs = [index(drawn[i - i % chunk], i % chunk) for i in indices]
    else:
        scs = [index(sample_scenarios(seed, 1, base, ranges, start=i)[0], 0) for i in indices]
    mb = resolve_micro_batch(micro_batch, len(indices), jax.device_count())
    if not mb or not scs:
        return rollout_batch(cfg, gains, stack(scs), micro_batch=mb)
    slots, pick = [], []                                      # per group: {position: k}; sample k's row
    for k, i in enumerate(indices):
        p = (i % chunk if chunk else i) % mb
        g = next((j for j, grp in enumerate(slots) if p not in grp), len(slots))
        if g == len(slots):
            slots.append({})
        slots[g][p] = k
        pick.append(g * mb + p)
    order = [grp.get(p, next(iter(grp.values()))) for grp in slots for p in range(mb)]   # gaps: copies
    log = rollout_batch(cfg, gains, stack([scs[k] for k in order]), micro_batch=mb)
    return jax.tree_util.tree_map(lambda x: x[np.asarray(pick)], log)
