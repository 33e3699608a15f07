"""Cost of one gain-tuning iteration: wall time and peak memory.

    python -m tuning.benchmark --out results/tune_bench

For each batch size B (default 64, 256, 1024) a fresh process runs the tuner's own step
(``tuning.core.init`` and ``tuning.core.step``: the proposed controller on Case 2 samples, the
surrogate training loss, reverse mode through ``lax.scan`` with ``jax.checkpoint`` per logged
block, the Adam update and the projection onto the stability constraint) for ``--duration`` s at
``--dt`` (default 20 s at 1 ms: 20,000 steps), and measures the first call (compile + one step),
then the median of ``--repeats`` further steps, and the process's peak resident memory. Writes
DIR/bench_tuning.json and DIR/bench_tuning.png and prints a table. Default float64 (the tuner's
default); ``--float32`` for single precision.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile


def worker(a):
    import resource
    import time
    from ftcjax.devices import patient_cpu_collectives
    patient_cpu_collectives()
    import jax
    jax.config.update("jax_enable_x64", not a.float32)
    import numpy as np
    import ftcjax
    from ftcjax.sampling import sample_scenarios
    from tuning import core
    from tuning.settings import TuneSettings
    s = TuneSettings(samples=a.batch, duration=a.duration, dt=a.dt, val_dt=a.dt, float32=a.float32)
    dtype = jax.numpy.float32 if a.float32 else jax.numpy.float64
    batch, _ = sample_scenarios(s.seed, a.batch, ftcjax.Scenario.case2(dtype))
    if jax.device_count() > 1 and a.batch % jax.device_count() == 0:
        batch = ftcjax.shard_samples(batch)
    state = core.init(s, ftcjax.Gains.paper(dtype), batch)
    t0 = time.time()
    state, info = core.step(state, batch)
    jax.block_until_ready(state.theta)
    first = time.time() - t0
    times = []
    for _ in range(a.repeats):
        t0 = time.time()
        state, info = core.step(state, batch)
        jax.block_until_ready(state.theta)
        times.append(time.time() - t0)
    g = info["grad_norm"]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024    # Linux: kB
    steps = int(round(a.duration / a.dt))
    res = dict(batch=a.batch, steps=steps, duration=a.duration, dt=a.dt,
               precision="float32" if a.float32 else "float64", devices=jax.device_count(),
               first_call_s=first, iteration_s=float(np.median(times)), iteration_all_s=times,
               sample_steps_per_s=a.batch * steps / float(np.median(times)), peak_rss_bytes=int(rss),
               grad_finite=bool(np.isfinite(float(g))), loss=float(info["loss"]))
    print(json.dumps(res))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/tune_bench")
    p.add_argument("--batches", default="64,256,1024", help="comma-separated batch sizes (default 64,256,1024)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    p.add_argument("--dt", type=float, default=1e-3, help="step, s (default 1e-3)")
    p.add_argument("--repeats", type=int, default=1, help="timed iterations after the first (default 1)")
    p.add_argument("--float32", action="store_true")
    p.add_argument("--devices", type=int, default=None,
                   help="host devices per worker (default: whatever XLA_FLAGS gives)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--batch", type=int, default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return worker(a)
    try:
        batches = [int(b) for b in a.batches.split(",") if b]
    except ValueError:
        p.error(f"--batches must be comma-separated integers, got {a.batches!r}")
    if not batches or min(batches) < 1:
        p.error("--batches must be >= 1")
    if not (a.duration > 0 and a.dt > 0 and a.repeats >= 1):
        p.error("--duration and --dt must be > 0, --repeats >= 1")
    env = dict(os.environ)
    if a.devices:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={a.devices}").strip()
    os.makedirs(a.out, exist_ok=True)
    rows = []
    for B in batches:
        cmd = [sys.executable, "-m", "tuning.benchmark", "--worker", "--batch", str(B), "--duration", str(a.duration),
               "--dt", str(a.dt), "--repeats", str(a.repeats)] + (["--float32"] if a.float32 else [])
        sys.stderr.write(f"B={B}: {a.duration} s at dt {a.dt} ...\n")
        out = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if out.returncode:
            sys.stderr.write(out.stderr[-3000:])
            raise SystemExit(f"worker B={B} failed")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(f"B={B:6d}  steps {r['steps']}  first call {r['first_call_s']:7.1f} s  iteration {r['iteration_s']:7.1f} s"
              f"  {r['sample_steps_per_s']:.3g} sample-steps/s  peak RSS {r['peak_rss_bytes'] / 2**30:.2f} GiB"
              f"  ({r['precision']}, {r['devices']} device(s), grad finite {r['grad_finite']})", flush=True)
    with open(os.path.join(a.out, "bench_tuning.json"), "w") as fh:
        json.dump(rows, fh, indent=2)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    Bs = [r["batch"] for r in rows]
    ax[0].plot(Bs, [r["iteration_s"] for r in rows], "o-", label="iteration (gradient + update)")
    ax[0].plot(Bs, [r["first_call_s"] for r in rows], "s--", label="first call (compile + gradient)")
    ax[0].set_xscale("log"), ax[0].set_yscale("log"), ax[0].set_xlabel("samples per batch")
    ax[0].set_ylabel("wall time (s)"), ax[0].legend(fontsize=8), ax[0].grid(alpha=0.3)
    ax[1].plot(Bs, [r["peak_rss_bytes"] / 2**30 for r in rows], "o-")
    ax[1].set_xscale("log"), ax[1].set_xlabel("samples per batch"), ax[1].set_ylabel("peak RSS (GiB)")
    ax[1].grid(alpha=0.3)
    r0 = rows[0]
    fig.suptitle(f"tuning iteration, {r0['duration']:g} s at dt {r0['dt']:g} s ({r0['steps']} steps), "
                 f"{r0['precision']}, {r0['devices']} device(s)", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, "bench_tuning.png"), dpi=120)
    print(f"wrote {a.out}/bench_tuning.json, bench_tuning.png")


if __name__ == "__main__":
    main()
