"""Count the XLA fusions in the compiled forward rollout's step loop.

    python -m experiments.fusion_census [--float64] [--micro-batch 64] [--engine fused|vmap] [--json FILE]

Compiles the forward rollout of the benchmark's case (Case 2 with wind, drag, CoM offset, motor
lag, RK4; the paper's gains) exactly as ``ftcjax.rollout_batch`` does on one device, reads XLA's
optimised HLO and reports, for the innermost loop (one closed-loop step per iteration): the
number of fusions and other kernels it launches per step, how many are small (3 operations or
fewer), the elementwise operations inside them, and the bytes each step materialises between
kernels (the outputs of every instruction of the body, per sample). On a CPU each kernel is a
separate pass over its operands, so these counts, not the flops, bound a step's cost.
"""

from __future__ import annotations

import argparse
import json
import re

import jax
import jax.numpy as jnp

import ftcjax
from ftcjax import batching
from ftcjax.cli import add_precision_arg, write_json
from tuning import core
from tuning.settings import TuneSettings

_BYTES = {"f16": 2, "bf16": 2, "f32": 4, "f64": 8, "s32": 4, "u32": 4, "s64": 8, "u64": 8, "pred": 1,
          "s8": 1, "u8": 1}
_SKIP = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast", "copy-start", "copy-done",
         "after-all", "opt-barrier"}


def _computations(txt):
    comps, cur = {}, None
    for line in txt.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
        elif cur is not None and line.startswith("  "):
            comps[cur].append(line.strip())
    return comps


def _instr(line):
    """(name, result shape text, opcode, the rest) of one HLO instruction line."""
    m = re.match(r"^(?:ROOT )?%?([\w.\-]+) = (.+?) ([a-z][\w\-]*)\((.*)$", line)
    return m.groups() if m else None


def _shape_bytes(shape, per):
    total = 0
    for dt, dims in re.findall(r"\b(pred|[fsu]\d+|bf16)\[([\d,]*)\]", shape):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * _BYTES.get(dt, 4)
    return total / per


def _innermost(txt):
    """The bodies of the while loops of ``txt`` that run no loop inside (directly, or in a fusion,
    a branch of a conditional or any other computation they call)."""
    comps = _computations(txt)
    bodies = re.findall(r"while\(.*?body=%?([\w.\-]+)", txt)
    if not bodies:
        raise ValueError("no while loop in the compiled program")

    def callees(name):
        text = "\n".join(comps.get(name, []))
        refs = re.findall(r"(?:calls|body|condition|to_apply)=%?([\w.\-]+)", text)
        for group in re.findall(r"branch_computations=\{([^}]*)\}", text):
            refs += [r.strip().lstrip("%") for r in group.split(",")]
        return refs

    def nested(name, seen=None):
        """Whether a while loop runs inside ``name`` (directly, or in a fusion, a branch of a
        conditional or any other computation it calls)."""
        seen = set() if seen is None else seen
        for c in callees(name):
            if c in seen:
                continue
            seen.add(c)
            if c in body_set or nested(c, seen):
                return True
        return False

    body_set = set(bodies)
    return list(dict.fromkeys(b for b in bodies if not nested(b)))


def census(txt: str, per_step_samples: int, body: str | None = None) -> dict:
    """The kernels of a while body in optimised HLO text ``txt`` (default: the innermost loop with
    the most instructions, one closed-loop step per iteration); byte counts divided by
    ``per_step_samples`` (the vectorised group size)."""
    comps = _computations(txt)
    if body is None:
        body = max(_innermost(txt), key=lambda b: len(comps[b]))
    kernels, small, ops, bytes_out, kinds = 0, 0, 0, 0.0, {}
    for line in comps[body]:
        p = _instr(line)
        if p is None:
            continue
        _, shape, opcode, rest = p
        if opcode in _SKIP:
            continue
        kernels += 1
        bytes_out += _shape_bytes(shape, per_step_samples)
        if opcode == "fusion":
            called = re.search(r"calls=%?([\w.\-]+)", rest).group(1)
            n = sum(1 for l in comps.get(called, []) if _instr(l) and _instr(l)[2] not in ("parameter", "constant"))
            kind = re.search(r"kind=(\w+)", rest).group(1)
        else:
            n, kind = 1, opcode
        kinds[kind] = kinds.get(kind, 0) + 1
        ops += n
        small += n <= 3
    return {"loop_body": body, "kernels_per_step": kernels, "fusions_per_step": kinds.get("kLoop", 0)
            + kinds.get("kInput", 0) + kinds.get("kOutput", 0) + kinds.get("kCustom", 0),
            "small_kernels_le3_ops": small, "ops_per_step": ops,
            "bytes_materialised_per_sample_step": bytes_out, "by_kind": kinds}


def loop_role(op_name: str) -> str:
    """What a while loop of a differentiated rollout does, from its ``op_name``."""
    if "rematted_computation" in op_name:
        return "recomputation"
    if "transpose(" in op_name or "reverse_pass" in op_name:    # JAX's transpose, ftcjax.remat's pullback
        return "reverse"
    return "forward"


def while_ops(txt: str) -> dict:
    """Per while-loop body of optimised HLO text ``txt``: (the while instruction, its ``op_name``)."""
    out = {}
    for lines in _computations(txt).values():
        for line in lines:
            p = _instr(line)
            if p is not None and p[2] == "while":
                op = re.search(r'op_name="([^"]*)"', p[3])
                out[re.search(r"body=%?([\w.\-]+)", p[3]).group(1)] = (p[0], op.group(1) if op else "")
    return out


def loops(txt: str, per_step_samples: int) -> list:
    """The census of every innermost while loop of ``txt`` (one that runs no loop inside), largest
    first, each with its ``role`` (``loop_role`` of the while's op_name: for a gradient, the forward
    pass, the block's recomputation or the reverse pass)."""
    whiles = while_ops(txt)
    out = [census(txt, per_step_samples, body) | {"role": loop_role(whiles.get(body, ("", ""))[1])}
           for body in _innermost(txt)]
    return sorted(out, key=lambda c: -c["kernels_per_step"])


def _case(float64, batch):
    """(the paper's gains, ``batch`` copies of Case 2) in the requested precision."""
    jax.config.update("jax_enable_x64", bool(float64))

    dtype = jnp.float64 if float64 else jnp.float32
    sc = ftcjax.Scenario.case2(dtype)
    return (ftcjax.Gains.paper(dtype),
            jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), sc))


def gradient_program(float64=False, batch=64, steps=200):
    """(compiled program, its arguments): the tuner's per-sample gradient
    (``tuning.core.sample_costs(..., "reverse")``) on one device, the benchmark's case, ``steps``
    steps in blocks of 100."""
    g, scs = _case(float64, batch)
    tuner = TuneSettings(dt=1e-3, duration=steps * 1e-3, log_every=min(steps, 100), float32=not float64,
                         samples=batch).tuner()
    theta = core.parametrization(tuner, g).to_theta(g)
    f = jax.jit(lambda th, b: core.sample_costs(tuner, g, th, b, "reverse")[1])
    return f.lower(theta, scs).compile(), (theta, scs)


def forward_program(float64=False, batch=64, steps=100, micro_batch=64, engine="fused"):
    """(compiled program, its arguments): the forward rollout of ``batch`` samples of the
    benchmark's case as ``rollout_batch`` runs it on one device in groups of ``micro_batch``."""
    g, scs = _case(float64, batch)
    cfg = ftcjax.SimConfig(dt=1e-3, duration=steps * 1e-3, log_every=min(steps, 100))
    lowered = batching.lower_rollout_batch(cfg, g, scs, micro_batch, engine=engine)
    return lowered.compile(), (g, scs)


def gradient_hlo(float64=False, batch=64, steps=200):
    """The optimised HLO of ``gradient_program`` and the batch."""
    return gradient_program(float64, batch, steps)[0].as_text(), batch


def forward_hlo(float64=False, micro_batch=64, engine="fused"):
    """The optimised HLO of one group's forward rollout (100 steps) and the group's size."""
    B = max(micro_batch, 1)
    return forward_program(float64, B, 100, micro_batch, engine)[0].as_text(), B


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_precision_arg(ap, "float32")
    ap.add_argument("--micro-batch", type=int, default=64)
    ap.add_argument("--engine", choices=["fused", "vmap"], default="fused",
                    help="the batching engine (ftcjax.rollout_batch's engine; default fused)")
    ap.add_argument("--json", default=None, help="also write the counts to this file")
    a = ap.parse_args(argv)
    if a.micro_batch < 1:
        ap.error("--micro-batch must be >= 1")
    txt, B = forward_hlo(a.float64, a.micro_batch, a.engine)
    out = census(txt, B)
    out.update(float64=a.float64, micro_batch=a.micro_batch, engine=a.engine)
    print(json.dumps(out, indent=1))
    if a.json:
        write_json(a.json, out, indent=1)
    return out


if __name__ == "__main__":
    main()
