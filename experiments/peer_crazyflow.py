"""Crazyflow's closest closed loop, timed the way ``experiments.benchmark`` times ftcjax.

    python -m experiments.peer_crazyflow --batches 1024,4096 --steps 1000 [--float64]

Run by ``python -m experiments.benchmark --peer crazyflow`` (which interleaves it with ftcjax's
forward pass and writes the ratio into bench.json); it can be run alone with any interpreter that
has Crazyflow installed. Crazyflow (PyPI ``crazyflow``) pins its own JAX (it excludes the one this
project uses), so it is an optional extra kept in its own environment, named by
``--peer-python``; nothing in ``ftcjax`` imports it.

What one Crazyflow world-step computes here: the Mellinger state controller (position and velocity
errors to a thrust and attitude command, then the attitude controller to body torques, then the
motor mixing to rotor speeds), run at every dynamics step (state, attitude and force/torque
frequencies all equal to ``freq`` = 1/dt), and the ``first_principles`` rigid-body dynamics with
rotor-speed dynamics integrated by RK4; one drone per world, a fixed hover-offset setpoint. It has
no disturbance observers, no finite-time filters, no anti-windup, no wind or drag and no
CoM offset, which the ftcjax closed loop it is compared with all computes. Worlds are split over
the devices with Crazyflow's own world mesh. Prints one JSON list, one row per B.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax
import numpy as np

# ``ftcjax.devices.MULTI_OUTPUT_FUSION_FLAG`` (tests/test_benchmark_report.py checks they agree).
# Not imported: this file also runs as the worker in the peer's own environment, where importing
# ftcjax would put the flag back into XLA_FLAGS before Crazyflow's backend starts.
MULTI_OUTPUT_FUSION_FLAG = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"

STEP = ("Mellinger state controller (position/velocity PID to thrust and attitude, attitude PID to "
        "torques, motor mixing) at every step + first-principles rigid body with rotor-speed dynamics, "
        "RK4; no observers, filters, anti-windup, wind, drag or CoM offset")


def peer_xla_flags(flags, devices):
    """The ``XLA_FLAGS`` the peer runs under: this process's, without the CPU multi-output fusion
    flag that ``import ftcjax`` adds (``ftcjax.devices.MULTI_OUTPUT_FUSION_FLAG``) and with
    ``devices`` host devices. The flag is ftcjax's own choice for its step: measured on
    Crazyflow's (two fresh processes each, B = 1024, 2 devices, float32), it ran 5.2-6.0e5
    world-steps/s with the flag against 1.31-1.32e6 without, so the peer runs under its own
    defaults. Other flags the user set are kept (the collective timeouts did not move it:
    1.25-1.29e6)."""
    kept = [f for f in flags.split() if f != MULTI_OUTPUT_FUSION_FLAG
            and not f.startswith("--xla_force_host_platform_device_count")]
    return " ".join(kept + [f"--xla_force_host_platform_device_count={devices}"])


def spawn(python, devices, B, steps, repeats, float64=False):
    """This script's row for one B, run by ``python`` on ``devices`` XLA host devices under
    ``peer_xla_flags`` (recorded in the row as ``xla_flags``)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = peer_xla_flags(env.get("XLA_FLAGS", ""), devices)
    cmd = [python, "-m", "experiments.peer_crazyflow", "--batches", str(B), "--steps", str(steps),
           "--repeats", str(repeats)] + (["--float64"] if float64 else [])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=root)
    if res.returncode != 0:
        raise RuntimeError(f"crazyflow worker failed ({python}):\n{res.stderr[-3000:]}")
    row = json.loads(res.stdout.strip().splitlines()[-1])[0]
    row["xla_flags"] = env["XLA_FLAGS"]
    return row


OURS_STEP = ("the paper's proposed controller (two disturbance observers, finite-time command filters, "
             "anti-windup) + the plant with motor lag, wind (steady + gust), drag and CoM offset, RK4")


def measure(args, res, ours_forward, steps_for):
    """For ``experiments.benchmark --peer crazyflow``: ftcjax's forward pass (``ours_forward(B)``,
    its benchmark row) and Crazyflow's, alternately, ``--peer-rounds`` times at each of
    ``--peer-batches`` (the same steps, dt, dtype and device count): ratio = ours / theirs."""
    rounds = []
    for r in range(args.peer_rounds):
        for B in args.peer_batches:
            steps = steps_for(B, args.budget)
            ours = ours_forward(B)
            theirs = spawn(args.peer_python, args.devices, B, steps, args.repeats, args.float64)
            rounds.append({"round": r, "B": B, "steps": steps, "ftcjax_sample_steps_per_s": ours["sample_steps_per_s"],
                           "peer_world_steps_per_s": theirs["world_steps_per_s"], "peer": theirs,
                           "ratio": ours["sample_steps_per_s"] / theirs["world_steps_per_s"]})
            sys.stderr.write(f"  round {r} B={B}: ftcjax {ours['sample_steps_per_s']:.3g}, {args.peer} "
                             f"{theirs['world_steps_per_s']:.3g} ({rounds[-1]['ratio']:.2f}x)\n")
    res["peer"] = {"name": args.peer, "python": args.peer_python, "devices": args.devices,
                   "peer_step": STEP, "ftcjax_step": OURS_STEP, "rounds": rounds,
                   "ratio_median": {str(B): float(np.median([x["ratio"] for x in rounds if x["B"] == B]))
                                    for B in args.peer_batches}}


def table(peer, target=4.0, target_B=4096) -> str:
    """docs/guide/benchmark.md's peer table (markdown) from a ``bench.json``'s ``peer``: per B, the
    median of each side's rounds, the median and range of the per-round ratios, and the verdict
    against ``target`` at ``target_B``."""
    lines = ["| B | ftcjax sample-steps/s | Crazyflow world-steps/s | ftcjax / Crazyflow, median [range] | target |",
             "|---|---|---|---|---|"]
    for B, med in peer["ratio_median"].items():
        rs = [x for x in peer["rounds"] if str(x["B"]) == B]
        ours = float(np.median([x["ftcjax_sample_steps_per_s"] for x in rs]))
        theirs = float(np.median([x["peer_world_steps_per_s"] for x in rs]))
        lo, hi = min(x["ratio"] for x in rs), max(x["ratio"] for x in rs)
        verdict = (f">= {target:g}x: {'met' if med >= target else 'missed'}" if int(B) == target_B else "")
        lines.append(f"| {B} | {ours:.3g} | {theirs:.3g} | {med:.2f}x [{lo:.2f}, {hi:.2f}] | {verdict} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="1024,4096")
    p.add_argument("--steps", type=int, default=1000, help="world-steps per timed call")
    p.add_argument("--dt", type=float, default=1e-3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--float64", action="store_true")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", bool(args.float64))
    try:
        import crazyflow  # noqa: PLC0415  (an optional peer, in its own interpreter: refused in one line if absent)
        from crazyflow.sim import Sim  # noqa: PLC0415
        from crazyflow.sim.sharding import world_mesh  # noqa: PLC0415
    except ImportError as e:
        sys.exit(f"crazyflow is not importable by {sys.executable} ({e}); install it in its own "
                 "environment (pip install crazyflow) and pass that interpreter as --peer-python")
    freq = int(round(1.0 / args.dt))
    out = []
    for B in [int(b) for b in args.batches.split(",")]:
        devs = jax.devices()
        mesh = world_mesh(devs) if len(devs) > 1 and B % len(devs) == 0 else None
        sim = Sim(n_worlds=B, n_drones=1, control="state", integrator="rk4", dynamics="first_principles",
                  freq=freq, state_freq=freq, attitude_freq=freq, force_torque_freq=freq, device="cpu", mesh=mesh)
        cmd = np.zeros((B, 1, 16), np.float64 if args.float64 else np.float32)
        cmd[..., 2] = 0.3                                               # climb to 0.3 m and hold
        cmd[..., 12] = 1.0                                              # identity attitude (qw)
        sim.state_control(cmd)
        t0 = time.perf_counter()
        for _ in range(2):        # the second call compiles again (the first one changes SimData's static part)
            sim.step(args.steps)
            jax.block_until_ready(sim.data.states.pos)
        first = time.perf_counter() - t0
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            sim.step(args.steps)
            jax.block_until_ready(sim.data.states.pos)
            ts.append(time.perf_counter() - t0)
        t = float(np.median(ts))
        pos = np.asarray(sim.data.states.pos)
        out.append({"B": B, "steps": args.steps, "devices": len(devs), "seconds": t,
                    "world_steps_per_s": B * args.steps / t, "first_two_calls_s": first,
                    "finite": bool(np.all(np.isfinite(pos))), "mean_z_m": float(pos[..., 2].mean()),
                    "crazyflow": getattr(crazyflow, "__version__", "unknown"), "jax": jax.__version__,
                    "dtype": "float64" if args.float64 else "float32"})
        print(json.dumps(out[-1]), file=sys.stderr, flush=True)
        sim.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
