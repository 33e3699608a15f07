"""Throughput, compile time, memory and the machine's limit for the full paper closed loop.

    python -m experiments.benchmark --out results/bench

Measures (float32 unless --float64; proposed controller, RK4, motor lag, wind + drag + CoM):
* forward throughput in sample-steps/s (samples x steps / wall seconds, after compilation, median
  of repeats) for B = 1, 64, 1024, 4096, 16384, on 1 device and on all host devices
  (``--xla_force_host_platform_device_count``, one worker process each);
* the reverse-mode gradient of the tuning loss at B = 1024 on the tuner's own path
  (``tuning.core.sample_costs``), and its ratio to the forward pass in the same run;
* with ``--tuning``: the tuner's step accounted for (``experiments/bench_tuning.py``: init, the first
  step, then each piece of a step: the gradient, the projection, the descent check's rollouts,
  the bookkeeping, a validation's share and the host work) at ``--tune-batches`` x
  ``--tune-steps`` in float64 and float32, from a cold and from a warm compilation cache;
* the first compile time (B = 1024);
* the peak resident memory of a gradient over 1,024 samples x 20 s at dt = 1 ms (``--memory-steps``);
* XLA's flop count per sample-step against a measured float32 matmul rate;
* the NumPy reference (``experiments/reference_numpy.py``) at B = 64 and 4096, in the same run;
* with ``--peer crazyflow``: Crazyflow's closest closed loop (``experiments/peer_crazyflow.py``:
  Mellinger state control + RK4 rigid body, same B, dt, dtype and devices), interleaved round by
  round with ftcjax's forward pass; its interpreter is ``--peer-python`` (Crazyflow pins its own
  JAX, so it lives in its own environment), and the ratio goes into bench.json;
* the machine's gauge (``experiments.gauge``, all devices) at the run's start and end (``settings.gauge``).
Writes DIR/bench.json and DIR/throughput.png, and prints a table.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import ftcjax
from experiments import bench_sweep, bench_tuning, gauge, peer_crazyflow
from experiments.bench_report import derive, plot, report, table  # noqa: F401  (table: the user guide's, re-exported)
from experiments.fusion_census import census, forward_hlo, gradient_hlo, loops
from experiments.reference_numpy import NumpyClosedLoop, x0_from_ftcjax
from ftcjax.cli import add_precision_arg, micro_batch_arg, write_json
from ftcjax.simulate import LoopCarry, closed_loop_step
from tuning import core
from tuning.settings import TuneSettings

BATCHES = (1, 64, 1024, 4096, 16384)


def _steps_for(B, budget):
    return int(min(2000, max(100, budget // B)))


def _setup(float64):
    jax.config.update("jax_enable_x64", bool(float64))

    dtype = jnp.float64 if float64 else jnp.float32
    return jax, jnp, ftcjax, dtype


def _scenarios(ftcjax, jnp, jax, dtype, B):
    sc = ftcjax.Scenario.case2(dtype)
    rng = np.random.default_rng(0)
    scs = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), sc)
    m = jnp.asarray(0.55 * (1 + 0.1 * rng.uniform(-1, 1, B)), dtype)
    return scs.replace(plant=scs.plant.replace(m=m))


def _time_forward(ftcjax, cfg, g, scs, mb, repeats, engine="fused"):
    t0 = time.perf_counter()
    ftcjax.rollout_batch(cfg, g, scs, micro_batch=mb, engine=engine).t.block_until_ready()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ftcjax.rollout_batch(cfg, g, scs, micro_batch=mb, engine=engine).t.block_until_ready()
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times))


def worker_forward(args):
    jax, jnp, ftcjax, dtype = _setup(args.float64)
    out = []
    g = ftcjax.Gains.paper(dtype)
    for B in args.batches:
        steps = _steps_for(B, args.budget)
        cfg = ftcjax.SimConfig(dt=1e-3, duration=steps * 1e-3, log_every=steps)
        scs = _scenarios(ftcjax, jnp, jax, dtype, B)
        mb = ftcjax.resolve_micro_batch(args.micro_batch, B, jax.device_count())
        if B < mb * jax.device_count():
            mb = 0                                                   # no padding of tiny B
        first, t = _time_forward(ftcjax, cfg, g, scs, mb, args.repeats, args.engine)
        row = {"B": B, "steps": steps, "devices": jax.device_count(), "seconds": t, "micro_batch": mb,
               "engine": args.engine, "sample_steps_per_s": B * steps / t, "first_call_s": first,
               "compile_s": first - t}
        if args.engine == "fused" and B in args.engine_batches:
            # the reference engine (jax.vmap of the same per-sample code), same process and layout
            fv, tv = _time_forward(ftcjax, cfg, g, scs, mb, args.repeats, "vmap")
            row["vmap_engine"] = {"seconds": tv, "sample_steps_per_s": B * steps / tv, "compile_s": fv - tv}
        base = args.baseline_micro_batch
        if base and base != mb and B >= base * jax.device_count():
            # the fixed, batch-size-independent layout, timed in the same process
            _, tb = _time_forward(ftcjax, cfg, g, scs, base, args.repeats)
            row["baseline"] = {"micro_batch": base, "seconds": tb, "sample_steps_per_s": B * steps / tb}
        out.append(row)
        print(json.dumps(out[-1]), file=sys.stderr, flush=True)
    print(json.dumps(out))


def worker_census(args):
    """Kernels per step: the forward loop by each engine (groups of 64 and 512), and each loop of
    the tuner's gradient (64 samples, 2 blocks of 100 steps)."""
    out = {"vmap": {}}
    for mb in (64, 512):
        for engine in ("fused", "vmap"):
            txt, B = forward_hlo(args.float64, mb, engine)
            c = census(txt, B)
            c.pop("loop_body")
            (out if engine == "fused" else out["vmap"])[str(mb)] = c
    txt, B = gradient_hlo(args.float64, 64, 200)
    out["gradient_loops"] = [{k: v for k, v in c.items() if k != "loop_body"} for c in loops(txt, B)[:3]]
    print(json.dumps(out))


def worker_grad(args):
    """Reverse-mode gradient throughput of the tuning loss, on the tuner's own path
    (``tuning.core.sample_costs``: per-sample gradients, vmapped and split over the devices)."""
    jax, jnp, ftcjax, dtype = _setup(args.float64)


    B, steps = args.grad_batch, args.grad_steps
    s = TuneSettings(dt=1e-3, duration=steps * 1e-3, log_every=min(steps, 100), float32=not args.float64,
                     samples=B).tuner()
    scs = _scenarios(ftcjax, jnp, jax, dtype, B)
    if jax.device_count() > 1 and B % jax.device_count() == 0:
        scs = ftcjax.shard_samples(scs)
    g = ftcjax.Gains.paper(dtype)
    theta = core.parametrization(s, g).to_theta(g)
    f = jax.jit(lambda th: core.sample_costs(s, g, th, scs, "reverse")[1])
    f = functools.partial(f, theta)
    t0 = time.perf_counter()
    jax.block_until_ready(f())
    first = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats if args.repeats_grad is None else args.repeats_grad):
        t0 = time.perf_counter()
        gr = f()
        jax.block_until_ready(gr)
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    finite = bool(np.all(np.isfinite(np.asarray(gr))))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2  # KiB -> GiB
    print(json.dumps({"B": B, "steps": steps, "devices": jax.device_count(), "seconds": t,
                      "sample_steps_per_s": B * steps / t, "first_call_s": first,
                      "what": "gradient (tuning.core.sample_costs)", "peak_rss_GiB": rss, "finite": finite}))


def worker_flops(args):
    jax, jnp, ftcjax, dtype = _setup(args.float64)

    B = 1024
    scs = _scenarios(ftcjax, jnp, jax, dtype, B)
    g = ftcjax.Gains.paper(dtype)
    cfg = ftcjax.SimConfig(dt=1e-3, duration=1.0)
    spec = ftcjax.get_controller("proposed")

    def one(sc):
        ref0 = ftcjax.ref_eval(sc.ref, jnp.zeros((), dtype))
        cs = spec.init(cfg, g, ftcjax.ControllerInfo.from_scenario(sc), sc.x0, ref0)
        carry = LoopCarry(plant=sc.x0, ctrl=cs, diverged=jnp.asarray(False), invalid=jnp.asarray(False))
        return closed_loop_step(cfg, g, sc, carry, jnp.asarray(3, jnp.int32))[0]

    comp = jax.jit(jax.vmap(one)).lower(scs).compile()
    ca = comp.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    flops = float(ca.get("flops", float("nan"))) / B
    # the init's share (a few vector ops) is counted too, so this slightly over-counts one step
    n = 2048
    a = jnp.ones((n, n), dtype)
    mm = jax.jit(lambda x: x @ x)
    mm(a).block_until_ready()
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        mm(a).block_until_ready()
        ts.append(time.perf_counter() - t0)
    peak = 2 * n ** 3 / float(np.min(ts))
    print(json.dumps({"flops_per_sample_step": flops, "matmul_flops_per_s": peak,
                      "devices": jax.device_count(), "matmul_n": n}))


def worker_numpy(args):
    jax, jnp, ftcjax, dtype = _setup(True)
    out = []
    for B in (64, 4096):
        scs = _scenarios(ftcjax, jnp, jax, jnp.float64, B)
        sim = NumpyClosedLoop.from_ftcjax(scs, ftcjax.Gains.paper())
        x0 = x0_from_ftcjax(scs)
        steps = 20 if B > 1000 else 200
        sim.run(x0, 1e-3, 2)
        t0 = time.perf_counter()
        sim.run(x0, 1e-3, steps, log_every=steps)
        t = time.perf_counter() - t0
        out.append({"B": B, "steps": steps, "seconds": t, "sample_steps_per_s": B * steps / t})
    print(json.dumps(out))


def _spawn(kind, devices, args, extra=(), cache_dir=None, env_extra=None):
    """Run a worker in a fresh process with ``devices`` host devices. Compile times are measured
    cold: no persistent compilation cache unless ``cache_dir`` names one (the tuning profile's).
    ``env_extra``: more environment (``FTCJAX_NO_FUSION_FLAG=1`` for the runs without XLA's
    multi-output fusion)."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "FTCJAX_CACHE_DIR")}
    env.update(env_extra or {})
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    if cache_dir is None:
        env["FTCJAX_NO_CACHE"] = "1"
    else:
        env.pop("FTCJAX_NO_CACHE", None)
        env["FTCJAX_CACHE_DIR"] = cache_dir
    cmd = [sys.executable, "-m", "experiments.benchmark", "--worker", kind, "--budget", str(args.budget),
           "--repeats", str(args.repeats), "--grad-batch", str(args.grad_batch),
           "--grad-steps", str(args.grad_steps), "--micro-batch", str(args.micro_batch),
           "--baseline-micro-batch", str(args.baseline_micro_batch),
           "--engine-batches", ",".join(map(str, args.engine_batches)),
           "--batches", ",".join(map(str, args.batches))] + list(extra)
    if args.float64 and "--precision" not in extra:
        cmd.append("--float64")
    t0 = time.time()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"worker {kind} failed:\n{res.stderr[-4000:]}")
    sys.stderr.write(f"  [{kind}, {devices} device(s): {time.time() - t0:.0f} s]\n")
    return json.loads(res.stdout.strip().splitlines()[-1])


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/bench")
    add_precision_arg(p, "float32")
    p.add_argument("--batches", default=",".join(map(str, BATCHES)))
    p.add_argument("--budget", type=int, default=4_000_000, help="sample-steps per forward timing (default 4e6)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--repeats-grad", type=int, default=None)
    p.add_argument("--grad-batch", type=int, default=1024)
    p.add_argument("--grad-steps", type=int, default=500)
    p.add_argument("--memory-steps", type=int, default=20000,
                   help="horizon of the peak-memory gradient (20000 = 20 s at dt = 1 ms; 0 skips it)")
    p.add_argument("--micro-batch", type=micro_batch_arg, default="auto",
                   help="forward runs' micro_batch (default auto, as ftcjax.rollout_batch; tiny B: one vmap)")
    p.add_argument("--engine", choices=["fused", "vmap"], default="fused", help=argparse.SUPPRESS)
    p.add_argument("--engine-batches", default="64,1024,4096",
                   help="batch sizes at which the vmap engine is timed beside the fused one (default 64,1024,4096)")
    p.add_argument("--no-previous", dest="previous", action="store_false",
                   help="skip the runs without XLA's multi-output fusion (the engine before the fused step)")
    p.add_argument("--baseline-micro-batch", type=int, default=64,
                   help="also time each forward B (>= this x devices) with this fixed micro_batch (0: skip)")
    p.add_argument("--devices", type=int, default=os.cpu_count() or 1, help="'all devices' count (default: cores)")
    p.add_argument("--tuning", action="store_true",
                   help="also profile the tuner's step (experiments/bench_tuning.py) at --tune-batches x --tune-steps")
    p.add_argument("--tune-batches", default=",".join(map(str, bench_tuning.TUNE_BATCHES)),
                   help="training flights of the tuner profiles (default 64,1024)")
    p.add_argument("--tune-steps", type=int, default=20000)
    p.add_argument("--tune-repeats", type=int, default=3, help="timed steps after the first (default 3)")
    p.add_argument("--tune-val-samples", type=int, default=256,
                   help="held-out flights of the profiled validation (default 256)")
    p.add_argument("--tune-precisions", default="float64,float32", help="precisions of the tuner profiles")
    p.add_argument("--no-tune-warm", dest="tune_warm", action="store_false",
                   help="skip the warm-cache rerun of the first tuner profile")
    p.add_argument("--tuning-only", action="store_true", help="only the tuner profiles (with --tuning)")
    p.add_argument("--sweep", action="store_true",
                   help="also time a Monte Carlo sweep against the forward pass in one process (bench_sweep)")
    p.add_argument("--sweep-only", action="store_true", help="only the sweep timing (with --sweep)")
    p.add_argument("--sweep-samples", type=int, default=bench_sweep.SWEEP_SAMPLES)
    p.add_argument("--sweep-steps", type=int, default=bench_sweep.SWEEP_STEPS)
    p.add_argument("--peer", choices=["crazyflow"], default=None,
                   help="also time a peer simulator's closest closed loop, interleaved with ftcjax's forward pass")
    p.add_argument("--peer-python", default=sys.executable,
                   help="the interpreter that has the peer installed (default: this one)")
    p.add_argument("--peer-batches", default="1024,4096")
    p.add_argument("--peer-rounds", type=int, default=3)
    p.add_argument("--peer-only", action="store_true", help="only the peer comparison (with --peer)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.batches = [int(b) for b in str(args.batches).split(",")]
    args.engine_batches = [int(b) for b in str(args.engine_batches).split(",")]
    args.peer_batches = [int(b) for b in str(args.peer_batches).split(",")]
    if args.peer_only and not args.peer:
        p.error("--peer-only needs --peer")
    if args.tuning_only and not args.tuning:
        p.error("--tuning-only needs --tuning")
    if args.sweep_only and not args.sweep:
        p.error("--sweep-only needs --sweep")
    for name in ("sweep_samples", "sweep_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    bad = [q for q in str(args.tune_precisions).split(",") if q not in ("float32", "float64")]
    if bad or not str(args.tune_precisions).strip(","):
        p.error(f"--tune-precisions must list float32 and/or float64, got {args.tune_precisions!r}")
    if args.peer_rounds < 1:
        p.error(f"--peer-rounds must be >= 1, got {args.peer_rounds}")
    return args


def measure(args, res):
    """Every timing, each in a fresh subprocess (its own XLA device count and memory high-water)."""
    sys.stderr.write("forward throughput...\n")
    res["forward"] = {str(d): _spawn("forward", d, args) for d in sorted({1, args.devices})}
    sys.stderr.write("gradient throughput...\n")
    res["grad"] = {str(d): _spawn("grad", d, args) for d in sorted({1, args.devices})}
    if args.previous:
        # The engine before the fused step: jax.vmap without XLA's multi-output fusion, all devices.
        sys.stderr.write("the previous engine (vmap, no multi-output fusion)...\n")
        off = {"FTCJAX_NO_FUSION_FLAG": "1"}
        res["previous"] = {
            "what": "engine='vmap' with FTCJAX_NO_FUSION_FLAG=1 (the engine before the fused step)",
            "forward": _spawn("forward", args.devices, args, ["--engine", "vmap", "--batches", "64,1024,4096",
                                                              "--baseline-micro-batch", "0"], env_extra=off),
            "grad": _spawn("grad", args.devices, args, env_extra=off)}
    if args.memory_steps:
        sys.stderr.write(f"gradient peak memory (1024 x {args.memory_steps} steps)...\n")
        res["grad_memory"] = _spawn("grad", 1, args, ["--grad-steps", str(args.memory_steps), "--grad-batch", "1024",
                                                      "--repeats-grad", "1"])
    sys.stderr.write("flops and machine peak...\n")
    res["flops"] = _spawn("flops", 1, args)
    sys.stderr.write("fusion census...\n")
    res["fusion_census"] = _spawn("census", 1, args)
    sys.stderr.write("numpy reference...\n")
    res["numpy"] = _spawn("numpy", 1, args)


def measure_tuning(args, res):
    """The tuner's profiles (``experiments.bench_tuning``), their targets, and the user guide's one-line
    figure (``tuning_step``: the first batch in float64 from a cold cache)."""
    res["tuning_profile"] = bench_tuning.measure(args, _spawn)
    res["tuning_targets"] = bench_tuning.targets(res["tuning_profile"])
    p = res["tuning_profile"][0]
    res["tuning_step"] = {"B": p["B"], "steps": p["steps"], "devices": p["devices"], "seconds": p["step_s"],
                          "first_call_s": p["first_step_s"], "peak_rss_GiB": p["peak_rss_GiB"],
                          "what": "tuning.step (experiments.bench_tuning, float64, cold cache)"}


def main(argv=None):
    args = parse(argv)
    if args.worker:
        {"forward": worker_forward, "grad": worker_grad, "flops": worker_flops, "numpy": worker_numpy,
         "census": worker_census, "tuning": bench_tuning.worker_tuning,
         "sweep": bench_sweep.worker_sweep, "gauge": gauge.worker}[args.worker](args)
        return
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    gauge_before = _spawn("gauge", args.devices, args)
    res = {"settings": {"dtype": "float64" if args.float64 else "float32", "dt": 1e-3, "controller": "proposed",
                        "scenario": "case2 (wind, drag, CoM), RK4, motor lag", "micro_batch": args.micro_batch,
                        "cores": os.cpu_count(), "budget": args.budget, "repeats": args.repeats}}
    only = args.peer_only or args.tuning_only or args.sweep_only
    if not only:
        measure(args, res)
        derive(args, res)
    if args.tuning and not (args.peer_only or args.sweep_only):
        measure_tuning(args, res)
    if args.sweep and not (args.peer_only or args.tuning_only):
        sys.stderr.write("a Monte Carlo sweep against the forward pass, one process...\n")
        res["sweep"] = bench_sweep.measure(args, _spawn)
    if args.peer:
        sys.stderr.write(f"peer {args.peer}, interleaved with ftcjax's forward pass...\n")
        peer_crazyflow.measure(args, res, lambda B: _spawn("forward", args.devices, args, [
            "--batches", str(B), "--baseline-micro-batch", "0"])[0], _steps_for)
    res["settings"]["gauge"] = gauge.span(gauge_before, _spawn("gauge", args.devices, args))
    res["settings"]["wall_time_s"] = round(time.time() - t0, 1)
    write_json(os.path.join(args.out, "bench.json"), res)
    full = not only
    try:
        if full:
            plot(res, os.path.join(args.out, "throughput.png"))
    except Exception as e:  # figures are a convenience; the JSON is the result
        sys.stderr.write(f"figure skipped: {e}\n")
    if full:
        report(res, args)
        print("\n" + table(res))
    if "tuning_profile" in res:
        print("\n" + bench_tuning.profile_table(res["tuning_profile"]))
    if "sweep" in res:
        print("\n" + bench_sweep.table(res["sweep"]))
    if args.peer:
        for B, r in res["peer"]["ratio_median"].items():
            print(
                f"ftcjax / {args.peer} at B = {B}, {args.devices} device(s): {r:.2f}x "
                f"(median of {args.peer_rounds} rounds)"
            )
    print(f"written {args.out}/bench.json ({res['settings']['wall_time_s']} s)")


if __name__ == "__main__":
    main()
