"""A Monte Carlo sweep against the forward benchmark, in one process: the benchmark's ``--sweep``.

``ftcjax.sweep.run_sweep`` does more per sample than the forward benchmark's timed rollout: it
draws each chunk's scenarios (wind gusts, Dryden turbulence, sensor models), logs the trajectory
every ``log_every`` steps, brings the log to the host and reduces it to per-sample metrics. This
worker times, on all devices, interleaved round by round (median over ``--repeats`` rounds):

* ``forward (benchmark scenarios)``: the forward benchmark's own batch (Case 2 with a mass spread,
  no turbulence), logged once at the end;
* ``forward (sweep scenarios)``: the sweep's first chunk of scenarios (``ScenarioRanges.paper()``
  around Case 2, turbulence included), logged once at the end: the same scenario family;
* ``forward (sweep scenarios, sweep's log)``: the same, logged every ``log_every`` steps as the
  sweep logs;
* ``sweep``: ``run_sweep``'s chunks themselves (``sweep._run_chunk``), split into drawing the
  scenarios, the rollout, the transfer to the host and the metrics.

The ratio sweep / forward (sweep scenarios) is what the sweep pays beyond the simulation of the
same flights; the two forward rows show what turbulence and logging cost.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from experiments import benchmark  # imports this module too: its names are read at call time
from ftcjax import sweep as sweep_mod
from ftcjax.sampling import sample_scenarios

SWEEP_SAMPLES = 4096
SWEEP_STEPS = 1000
SWEEP_LOG_EVERY = 100       # the Monte Carlo command's default


def _timed(f):
    t0 = time.perf_counter()
    out = f()
    return out, time.perf_counter() - t0


def worker_sweep(args):
    """Prints one JSON line (module docstring)."""
    jax, jnp, ftcjax, dtype = benchmark._setup(args.float64)
    n, steps = args.sweep_samples, args.sweep_steps
    cfg = ftcjax.SimConfig(dt=1e-3, duration=steps * 1e-3, log_every=min(SWEEP_LOG_EVERY, steps))
    cfg_end = cfg.replace(log_every=steps)
    sp = sweep_mod.SweepSpec(n, seed=0, base=ftcjax.Scenario.case2(dtype), chunk=min(2048, n)).check(cfg).resolved()
    g = ftcjax.Gains.paper(dtype)
    family, _ = sample_scenarios(sp.seed, sp.chunk, sp.base, sp.ranges)
    bench = benchmark._scenarios(ftcjax, jnp, jax, dtype, sp.chunk)
    chunks = [(s, min(sp.chunk, n - s)) for s in range(0, n, sp.chunk)]

    def forward(c, scs):
        def run():
            for _ in chunks:
                ftcjax.rollout_batch(c, g, scs, micro_batch=sp.micro_batch).t.block_until_ready()
        return run

    def sweep_run():
        prof = {}
        for start, m in chunks:
            sweep_mod._run_chunk(cfg, g, sp, start, m, profile=prof)
        return prof

    cases = {"forward (benchmark scenarios)": forward(cfg_end, bench),
             "forward (sweep scenarios)": forward(cfg_end, family),
             "forward (sweep scenarios, sweep's log)": forward(cfg, family),
             "sweep": sweep_run}
    first = {k: _timed(f)[1] for k, f in cases.items()}             # compilation
    times = {k: [] for k in cases}
    pieces = []
    for _ in range(args.repeats):
        for k, f in cases.items():
            out, t = _timed(f)
            times[k].append(t)
            if k == "sweep":
                pieces.append(out)
    work = sum(m for _, m in chunks) * steps
    med = {k: float(np.median(v)) for k, v in times.items()}
    rate = {k: work / v for k, v in med.items()}
    piece_med = {name: float(np.median([p[name] for p in pieces])) for name in pieces[0]}
    res = {"samples": n, "steps": steps, "chunk": sp.chunk, "micro_batch": sp.micro_batch, "log_every": cfg.log_every,
           "devices": jax.device_count(), "precision": "float64" if args.float64 else "float32", "dt": 1e-3,
           "seconds": med, "all_seconds": times, "first_call_s": first, "sample_steps_per_s": rate,
           "sweep_pieces_s": piece_med,
           "sweep_over_forward_same_family": rate["sweep"] / rate["forward (sweep scenarios)"],
           "sweep_over_forward_benchmark_scenarios": rate["sweep"] / rate["forward (benchmark scenarios)"]}
    print(json.dumps(res, default=float), file=sys.stderr, flush=True)
    print(json.dumps(res, default=float))


def measure(args, spawn):
    extra = ["--sweep-samples", str(args.sweep_samples), "--sweep-steps", str(args.sweep_steps)]
    return spawn("sweep", args.devices, args, extra)


def table(r) -> str:
    """Markdown: each timed case's sample-steps/s and its ratio to the same family's forward run."""
    ref = r["sample_steps_per_s"]["forward (sweep scenarios)"]
    rows = ["| case | seconds (median) | sample-steps/s | / forward, sweep scenarios |", "|---|---|---|---|"]
    for k, v in r["sample_steps_per_s"].items():
        rows.append(f"| {k} | {r['seconds'][k]:.2f} | {v:.3g} | {v / ref:.2f} |")
    p = r["sweep_pieces_s"]
    total = sum(p.values())
    rows.append("| sweep, by piece | " + ", ".join(f"{name} {sec:.2f} s ({100 * sec / total:.0f} %)"
                                                   for name, sec in p.items()) + " | | |")
    return "\n".join(rows)
