"""The tuner's step, accounted for: the benchmark's ``--tuning`` part.

For each batch in ``--tune-batches`` (default 64 and 1024 flights) x ``--tune-steps`` (default
20,000 steps: 20 s at dt = 1 ms), in float64 and float32, on all devices, one worker process
each with a fresh, empty persistent compilation cache (a cold start), it times

* ``init`` (the restore, the starting loss: the forward program's compilation);
* the first step (compilation of the gradient, the projection and the bookkeeping) and then the
  median of ``--tune-repeats`` steps, each split by ``tuning.step(..., profile=...)`` into the
  gradient estimate, the proposal (the optimizer and the projection of its candidate), each
  descent-check trial's projection and rollout, and the bookkeeping;
* one validation (``--tune-val-samples`` held-out flights at the same dt, the exact controller, as
  ``tuning.tune`` runs every ``--val-every`` = 10 steps) and its share per step;
* the host work of a step in ``tuning.tune``: the transfer of the state and the step's record to
  the host, and a checkpoint (the state's arrays to ``checkpoint.npz`` and the history to JSON);
* the machine's speed at the worker's start and end (``experiments.gauge``, under ``gauge``), so
  that profiles from different hours can be compared.

The first batch in float64 is then run once more in a new process against the cache the cold
run filled (a warm start): what a second identical run pays for its first step.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import tempfile
import time

import numpy as np

# benchmark imports this module too: its names are read at call time
from experiments import benchmark, gauge
from ftcjax.cli import save_npz, write_json
from ftcjax.compile_cache import enable
from tuning import core
from tuning.objective import per_sample_cost
from tuning.settings import TuneSettings

TUNE_BATCHES = (64, 1024)
VAL_EVERY = 10


def _median(xs):
    return float(np.median(xs)) if xs else 0.0


def worker_tuning(args):
    """One profile (module docstring) for ``--grad-batch`` x ``--grad-steps`` in this process's
    precision; prints one JSON line."""
    t_start = time.perf_counter()
    cache = enable()          # FTCJAX_CACHE_DIR (the profile's own folder), or off by FTCJAX_NO_CACHE
    jax, jnp, ftcjax, dtype = benchmark._setup(args.float64)
    gauge_before = gauge.reading()
    B, steps = args.grad_batch, args.grad_steps
    settings = TuneSettings(dt=1e-3, duration=steps * 1e-3, log_every=min(steps, 100), float32=not args.float64,
                            samples=B)
    tuner = settings.tuner()
    scs = benchmark._scenarios(ftcjax, jnp, jax, dtype, B)
    if jax.device_count() > 1 and B % jax.device_count() == 0:
        scs = ftcjax.shard_samples(scs)
    g = ftcjax.Gains.paper(dtype)
    t0 = time.perf_counter()
    state = jax.block_until_ready(core.init(tuner, g, scs))
    init_s = time.perf_counter() - t0
    first_pieces, pieces, walls = {}, [], []
    t0 = time.perf_counter()
    state, info = core.step(state, scs, profile=first_pieces)
    first = time.perf_counter() - t0
    host = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.tune_repeats):
            prof = {}
            t0 = time.perf_counter()
            state, info = core.step(state, scs, profile=prof)
            walls.append(time.perf_counter() - t0)
            pieces.append(
                {k: sum(v) for k, v in prof.items()} | {"descent_trials": len(prof.get("descent_rollout", []))}
            )
            t0 = time.perf_counter()                           # tuning.tune's host work of one step
            leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
            rec = {k: np.asarray(v).tolist() for k, v in info._asdict().items()}
            save_npz(os.path.join(tmp, "checkpoint.npz"), **{f"leaf_{i}": x for i, x in enumerate(leaves)})
            write_json(os.path.join(tmp, "history.json"), [rec] * (len(walls) + 1))
            host.append(time.perf_counter() - t0)
    val_cfg = ftcjax.SimConfig(dt=1e-3, duration=steps * 1e-3, log_every=min(steps, 100), controller="proposed")
    val = benchmark._scenarios(ftcjax, jnp, jax, dtype, args.tune_val_samples)
    val_s = []
    for _ in range(2):                        # the first compiles (tuning.tune's first validation does too)
        t0 = time.perf_counter()
        log = ftcjax.rollout_batch(val_cfg, core.gains_of(state), val)
        float(np.asarray(tuner.objective.aggregate(per_sample_cost(log, val, val_cfg, tuner.objective)[0].J)))
        val_s.append(time.perf_counter() - t0)
    keys = sorted({k for p in pieces for k in p})
    med = {k: _median([p.get(k, 0.0) for p in pieces]) for k in keys}
    step_s = _median(walls)
    accounted = sum(v for k, v in med.items() if k != "descent_trials")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2
    machine = gauge.span(gauge_before, gauge.reading())
    print(json.dumps({
        "B": B, "steps": steps, "precision": "float64" if args.float64 else "float32", "devices": jax.device_count(),
        "init_s": init_s, "first_step_s": first, "to_first_step_s": time.perf_counter() - t_start - sum(val_s)
        - sum(walls) - sum(host), "first_step_pieces_s": {k: sum(v) for k, v in first_pieces.items()},
        "step_s": step_s, "step_pieces_s": med, "step_unaccounted_s": step_s - accounted,
        "validation_s": val_s[1], "validation_first_s": val_s[0], "validation_samples": args.tune_val_samples,
        "validation_per_step_s": val_s[1] / VAL_EVERY, "host_per_step_s": _median(host),
        "step_with_validation_and_host_s": step_s + val_s[1] / VAL_EVERY + _median(host),
        "sample_steps_per_s": B * steps / step_s, "peak_rss_GiB": rss,
        "finite": bool(np.isfinite(np.asarray(state.theta)).all()), "compilation_cache_dir": cache,
        "gauge": machine}))


def measure(args, spawn):
    """Every profile of the module docstring, each in its own process and cache folder; returns
    the list bench.json keeps under ``tuning_profile``."""
    out = []
    batches = [int(b) for b in str(args.tune_batches).split(",") if b]
    precisions = [q for q in str(args.tune_precisions).split(",") if q]
    for precision in precisions:
        for B in batches:
            cache = tempfile.mkdtemp(prefix="ftcjax_bench_cache_")
            try:
                first = precision == precisions[0] and B == batches[0]
                runs = ["cold", "warm"] if (first and args.tune_warm) else ["cold"]
                for cache_state in runs:
                    sys.stderr.write(f"tuner step profile: {B} x {args.tune_steps} steps, {precision}, "
                                     f"{cache_state} compilation cache...\n")
                    extra = ["--grad-steps", str(args.tune_steps), "--grad-batch", str(B), "--tune-repeats",
                             str(args.tune_repeats), "--tune-val-samples", str(args.tune_val_samples),
                             "--precision", precision]
                    r = spawn("tuning", args.devices, args, extra, cache_dir=cache)
                    r["compilation_cache"] = cache_state
                    out.append(r)
            finally:
                shutil.rmtree(cache, ignore_errors=True)
    return out


def targets(profiles) -> dict:
    """The tuner's targets (issue figures) read from the profiles: None where not measured."""
    def pick(B, precision, cache="cold"):
        return next((p for p in profiles if p["B"] == B and p["precision"] == precision
                     and p["compilation_cache"] == cache and p["steps"] == 20000), None)
    p64, p1024, warm = pick(64, "float64"), pick(1024, "float64"), pick(64, "float64", "warm")
    get = lambda p, k: None if p is None else p[k]  # noqa: E731
    # The first step's figure counts init too: init compiles the first step's programs in the
    # background (ftcjax.warming), so the step alone would leave out compilation it waits for.
    first = lambda p: None if p is None else p["init_s"] + p["first_step_s"]  # noqa: E731
    return {
        "tuner step 64 x 20000, float64 (s) <= 3": get(p64, "step_s"),
        "tuner step 1024 x 20 s, float64 (s) <= 30": get(p1024, "step_s"),
        "init + first step 64 x 20000, float64, cold cache (s) <= 30": first(p64),
        "init + first step 64 x 20000, float64, warm cache (s) <= 5": first(warm),
    }


def _gauge_cell(p) -> str:
    g = p.get("gauge")
    return "-" if g is None else f"{g['loop_us']:.2f}"


def profile_table(profiles) -> str:
    """Markdown: one row per profile, the step's seconds by piece (median of the timed steps), and
    the machine's gauge over the profile (``experiments.gauge``: microseconds per iteration of its
    fixed loop; lower is a faster hour; "-" in profiles taken before the gauge existed)."""
    head = ("| flights x steps | precision | cache | init (s) | first step (s) | step (s) | gradient | proposal + "
            "projection | descent trials: projection + rollout | bookkeeping | validation per step | host per "
            "step | gauge (us) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for p in profiles:
        m = p["step_pieces_s"]
        descent = m.get("descent_point", 0.0) + m.get("descent_projection", 0.0) + m.get("descent_rollout", 0.0)
        rows.append(f"| {p['B']} x {p['steps']} | {p['precision']} | {p['compilation_cache']} | {p['init_s']:.1f} | "
                    f"{p['first_step_s']:.1f} | {p['step_s']:.2f} | {m.get('estimate', 0.0):.2f} | "
                    f"{m.get('propose', 0.0) + m.get('projection', 0.0):.3f} | {descent:.2f} "
                    f"({m.get('descent_trials', 0):g} trial) | {m.get('finish', 0.0):.3f} | "
                    f"{p['validation_per_step_s']:.2f} | {p['host_per_step_s']:.3f} | {_gauge_cell(p)} |")
    return "\n".join([head] + rows)


QUICK_TUNE_TARGETS = {"cold": 90.0, "warm": 40.0}    # s: the README's quick tune, cold / warm compilation cache
QUICK_TUNE_FIRST_STEP_SPEEDUP = 5.0     # a second identical run reaches its first step this many times sooner


def targets_table(profiles, quick_tune=None) -> str:
    """Markdown: each target of the tuner's step, its figure from ``profiles`` and met / missed;
    with ``quick_tune`` ({"cold_s", "warm_s"}, the README's quick tune timed end to end) its two
    targets as well."""
    rows = ["| target | measured | verdict |", "|---|---|---|"]
    items = [(name, v, "s") for name, v in targets(profiles).items()]
    if quick_tune:
        items += [(f"README quick tune, {c} compilation cache (s) <= {lim:g}", quick_tune.get(f"{c}_s"), "s")
                  for c, lim in QUICK_TUNE_TARGETS.items()]
        items.append((f"README quick tune, first step, cold / warm (x) >= {QUICK_TUNE_FIRST_STEP_SPEEDUP:g}",
                      quick_tune.get("first_step_speedup"), "x"))
    for name, v, unit in items:
        if "<=" in name:
            limit = float(name.rsplit("<=", 1)[1])
            ok = v is not None and v <= limit
        else:
            limit = float(name.rsplit(">=", 1)[1])
            ok = v is not None and v >= limit
        verdict = "not measured" if v is None else ("met" if ok else "missed")
        rows.append(f"| {name} | {'-' if v is None else f'{v:.1f} {unit}'} | {verdict} |")
    return "\n".join(rows)
