"""Where a compiled program's time goes, kernel by kernel, from JAX's profiler.

    python -m experiments.kernel_profile [--what gradient|forward] [--float64] [--batch 256]
                                         [--steps 500] [--top 25] [--json FILE]

``experiments.fusion_census`` counts the kernels a step launches; this module times them. It runs
the program once to warm it, once more under ``jax.profiler.trace`` (a Perfetto trace), and
attributes each kernel's time to the loop whose body launches it, using the optimised HLO:

- ``gradient``: the tuner's per-sample reverse-mode gradient (``tuning.core.sample_costs(...,
  "reverse")``, the benchmark's case, blocks of 100 steps, one device): the forward loop, the
  block's recomputation, the reverse loop and the loop over blocks that holds the last two;
- ``forward``: the fused engine's batched rollout (``ftcjax.rollout_batch``, one device, groups
  of 256, or one vmap below that).

The fractions depend much less on the machine's hour than the seconds do. The profiler records
a bounded number of events; a profile whose loop bodies' kernels ran different numbers of times
lost some and says so (``complete``: false): profile fewer steps.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile

import jax

from experiments.fusion_census import _computations, _instr, forward_program, gradient_program, loop_role, while_ops
from ftcjax.cli import add_precision_arg, write_json

_CONTAINERS = {"while", "call", "conditional"}      # their events hold other kernels' time


def hlo_index(txt: str) -> dict:
    """Per instruction of optimised HLO text: its computation, opcode and ``op_name``; and per
    while-loop body, the while instruction and that instruction's ``op_name``."""
    instr = {}
    for comp, lines in _computations(txt).items():
        for line in lines:
            p = _instr(line)
            if p is None:
                continue
            name, _, opcode, rest = p
            op = re.search(r'op_name="([^"]*)"', rest)
            instr[name] = (comp, opcode, op.group(1) if op else "")
    return {"instructions": instr, "while_bodies": while_ops(txt)}


def kernel_times(events: list, index: dict, top: int = 25) -> dict:
    """Sum the durations (microseconds) of the trace's complete events by kernel, by the loop that
    launches it and by kernel family (the name without its numeric suffix)."""
    instr, whiles = index["instructions"], index["while_bodies"]
    per, count = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name")
        if e.get("ph") == "X" and name in instr and instr[name][1] not in _CONTAINERS:
            per[name] += float(e.get("dur", 0.0))
            count[name] += 1
    total = sum(per.values())
    if total <= 0:
        raise ValueError("the trace holds no kernel of the program (was it run under the profiler?)")
    loops, families, runs = collections.Counter(), collections.Counter(), collections.defaultdict(set)
    for name, us in per.items():
        comp = instr[name][0]
        loop = whiles.get(comp)
        key = f"{loop[0]} ({loop_role(loop[1])})" if loop else "outside any loop"
        loops[key] += us
        runs[key].add(count[name])
        families[re.sub(r"\.\d+$", "", name)] += us
    share = lambda us: round(us / total, 4)  # noqa: E731
    return {
        "kernel_us": round(total, 1),
        "kernels_timed": len(per),
        "complete": all(len(c) == 1 for k, c in runs.items() if k != "outside any loop"),
        "by_loop": {k: {"share": share(v), "us": round(v, 1), "runs_per_kernel": sorted(runs[k])}
                    for k, v in loops.most_common()},
        "by_family": {k: share(v) for k, v in families.most_common(top)},
        "top_kernels": [{"kernel": n, "share": share(v), "runs": count[n], "op": instr[n][2][-120:]}
                        for n, v in per.most_common(top)],
    }


def traced_events(run) -> list:
    """Call ``run()`` under the profiler and return the Perfetto trace's events."""
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            run()
        files = glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True)
        if not files:
            raise RuntimeError("the profiler wrote no Perfetto trace")
        with gzip.open(files[0], "rt") as fh:
            trace = json.load(fh)
    return trace["traceEvents"] if isinstance(trace, dict) else trace


def profile(what="gradient", float64=True, batch=256, steps=500, top=25) -> dict:
    """Time one run of the program kernel by kernel (module docstring)."""
    if what not in ("gradient", "forward"):
        raise ValueError(f"what must be 'gradient' or 'forward', got {what!r}")
    if batch < 1 or steps < 100 or steps % 100:
        raise ValueError(f"batch must be >= 1 and steps a multiple of 100, got {batch} and {steps}")
    if what == "gradient":
        compiled, args = gradient_program(float64, batch, steps)
    else:                                       # groups of 256 where they divide the batch
        compiled, args = forward_program(float64, batch, steps, 256 if batch % 256 == 0 else 0)
    jax.block_until_ready(compiled(*args))                       # warm: allocation, first touch
    out = kernel_times(traced_events(lambda: jax.block_until_ready(compiled(*args))),
                       hlo_index(compiled.as_text()), top)
    out.update(what=what, float64=bool(float64), batch=batch, steps=steps, dt=1e-3)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--what", choices=["gradient", "forward"], default="gradient")
    add_precision_arg(ap, "float64")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=500, help="a multiple of 100 (default 500)")
    ap.add_argument("--top", type=int, default=25, help="kernels and families listed (default 25)")
    ap.add_argument("--json", default=None, help="also write the profile to this file")
    a = ap.parse_args(argv)
    if a.batch < 1:
        ap.error("--batch must be >= 1")
    if a.steps < 100 or a.steps % 100:
        ap.error("--steps must be a positive multiple of 100")
    out = profile(a.what, a.float64, a.batch, a.steps, a.top)
    out["command"] = " ".join(["python -m experiments.kernel_profile", *(sys.argv[1:] if argv is None else argv)])
    print(f"{a.what}, {'float64' if a.float64 else 'float32'}, {a.batch} x {a.steps} steps: "
          f"{out['kernel_us'] / 1e3:.1f} ms in {out['kernels_timed']} kernels"
          + ("" if out["complete"] else " (the profiler dropped events: profile fewer steps)"))
    for k, v in out["by_loop"].items():
        print(f"  {v['share']:6.1%}  {k}")
    for k in out["top_kernels"][:10]:
        print(f"  {k['share']:6.1%}  {k['kernel']}  {k['op'][-70:]}")
    if a.json:
        write_json(a.json, out, indent=1)
    return out


if __name__ == "__main__":
    main()
