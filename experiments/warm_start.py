"""The README's quick tune run twice on one fresh cache folder, with and without the traced
programs kept: how much sooner a second identical run reaches its first step and its end.

    python -m experiments.warm_start --out docs/bench_tuning.json     # 2-8 min on 2 cores, by the hour

Four runs of ``python -m tuning.tune`` (the README's quick tune, checkpointing every step so that
its first step can be seen from outside), each in its own process, in this order:

* ``compiled only``: a fresh folder with ``FTCJAX_NO_TRACE_CACHE=1`` (the compilation cache
  alone), run cold, then warm;
* ``compiled and traced``: another fresh folder, the default (``ftcjax.trace_cache`` too), run
  cold, then warm.

Each run is timed from its start to the first step's checkpoint (``history.json`` holding step 1)
and to its end, with the machine's gauge (``experiments.gauge``) read before and after it, so that
runs from different hours can be compared. All four must write the same tuned gains, byte for
byte; the script refuses to record figures otherwise. The figures go under ``quick_tune`` in
``--out`` (merged into the JSON that is there), which the README's tuner table reads.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

from experiments import gauge
from ftcjax.files import write_json

QUICK = ["--samples", "16", "--val-samples", "64", "--iters", "10", "--duration", "10"]
COMMAND = "python -m tuning.tune " + " ".join(QUICK)


def _first_step_seen(out: str) -> bool:
    try:
        with open(os.path.join(out, "history.json")) as fh:
            return any(h.get("step", 0) >= 1 for h in json.load(fh))
    except (OSError, ValueError):
        return False


def timed_run(cache: str, out: str, trace: bool, timeout: float = 1800.0) -> dict:
    """One quick tune in a fresh process on ``cache``: seconds to its first step and to its end."""
    env = {k: v for k, v in os.environ.items() if k not in ("FTCJAX_NO_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env["FTCJAX_CACHE_DIR"] = cache
    env.pop("FTCJAX_NO_TRACE_CACHE", None)
    if not trace:
        env["FTCJAX_NO_TRACE_CACHE"] = "1"
    argv = [sys.executable, "-m", "tuning.tune", *QUICK, "--ckpt-every", "1", "--no-progress", "--out", out]
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = None
    while proc.poll() is None:
        if first is None and _first_step_seen(out):
            first = time.perf_counter() - t0
        if time.perf_counter() - t0 > timeout:
            proc.kill()
            raise RuntimeError(f"the quick tune ran past {timeout:.0f} s")
        time.sleep(0.05)
    total = time.perf_counter() - t0
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"the quick tune failed (exit {proc.returncode}): {err[-2000:]}")
    if first is None:
        first = total
    with open(os.path.join(out, "tuned_gains.json"), "rb") as fh:
        gains = fh.read()
    return dict(first_step_s=round(first, 2), total_s=round(total, 2), gains=gains)


def measure(work: str, progress=print) -> dict:
    runs = {}
    for label, trace in (("compiled only", False), ("compiled and traced", True)):
        cache = os.path.join(work, f"cache_{int(trace)}")
        for phase in ("cold", "warm"):
            before = gauge.reading()
            r = timed_run(cache, os.path.join(work, f"out_{int(trace)}_{phase}"), trace)
            r["gauge"] = gauge.span(before, gauge.reading())
            runs[(label, phase)] = r
            progress(f"{label:>20s}, {phase}: first step {r['first_step_s']:6.1f} s, end {r['total_s']:6.1f} s "
                     f"(gauge {r['gauge']['loop_us']:.2f} us)")
    gains = {r["gains"] for r in runs.values()}
    if len(gains) != 1:
        raise RuntimeError("the four runs wrote different tuned gains: no figures recorded")
    out = dict(command=COMMAND, precision="float64", devices=len(os.sched_getaffinity(0)),
               how="each run a fresh process, timed from its start to history.json holding step 1 (checkpoint "
                   "every step) and to its end; cold: a fresh FTCJAX_CACHE_DIR, warm: the same folder again; "
                   "'compiled only' with FTCJAX_NO_TRACE_CACHE=1; all four wrote the same tuned gains, byte for byte; "
                   "*_gauge: experiments.gauge read before and after the run")
    for (label, phase), r in runs.items():
        key = "" if label == "compiled and traced" else "compiled_only_"
        out[f"{key}{phase}_s"] = r["total_s"]
        out[f"{key}{phase}_first_step_s"] = r["first_step_s"]
        out[f"{key}{phase}_gauge"] = r["gauge"]
    out["first_step_speedup"] = round(out["cold_first_step_s"] / out["warm_first_step_s"], 2)
    out["compiled_only_first_step_speedup"] = round(out["compiled_only_cold_first_step_s"]
                                                    / out["compiled_only_warm_first_step_s"], 2)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.warm_start", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="docs/bench_tuning.json",
                   help="JSON to merge the figures into, under quick_tune (default docs/bench_tuning.json)")
    args = p.parse_args(argv)
    if os.path.isdir(args.out):
        p.error(f"--out {args.out}: is a folder; give a JSON file")
    existing = {}
    if os.path.exists(args.out):
        try:
            with open(args.out) as fh:
                existing = json.load(fh)
        except (OSError, ValueError) as e:
            p.error(f"--out {args.out}: cannot be read as JSON ({e})")
    work = tempfile.mkdtemp(prefix="ftcjax_warm_start_")
    try:
        fig = measure(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    existing["quick_tune"] = fig
    write_json(args.out, existing)
    print(f"first step {fig['cold_first_step_s']} s cold, {fig['warm_first_step_s']} s warm "
          f"({fig['first_step_speedup']}x; compiled programs alone: {fig['compiled_only_first_step_speedup']}x); "
          f"wrote {args.out}")


if __name__ == "__main__":
    main()
