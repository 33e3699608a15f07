"""The fused engine's evaluator: a jaxpr run equation by equation on split and whole values, with
``scan`` and ``cond`` followed inside (their bodies evaluated the same way, their carries and
operands flattened to lists of arrays)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from ._primitives import (
    _ELEMENTWISE,
    _INLINE,
    _MOVEMENT,
    _REDUCE,
    _dynamic_rows,
    _elementwise,
    _fallback,
    _movement,
    _np_movement,
    _reduce,
)
from ._threefry import random_rule
from ._values import _const_value, _Dense, _lit, _whole


def _eval_jaxpr(ctx, jaxpr, consts, args):
    env = {}

    def read(v):
        return _lit(v.val) if isinstance(v, jcore.Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = c
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        outs = _apply(ctx, eqn, [read(v) for v in eqn.invars])
        if not eqn.primitive.multiple_results:
            outs = [outs]
        for v, o in zip(eqn.outvars, outs, strict=True):
            if not isinstance(v, jcore.DropVar):
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _closed(cj):
    """(jaxpr, consts as values) of a ClosedJaxpr or an open Jaxpr."""
    if hasattr(cj, "consts"):
        return cj.jaxpr, [_const_value(c) for c in cj.consts]
    return cj, []


def _apply(ctx, eqn, ins):
    name = eqn.primitive.name
    if name in _INLINE:
        cj = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
        if cj is None:
            return _fallback(ctx, eqn, ins)
        jaxpr, consts = _closed(cj)
        return _eval_jaxpr(ctx, jaxpr, consts, ins)
    if name == "scan":
        return _scan(ctx, eqn, ins)
    if name == "cond":
        return _cond(ctx, eqn, ins)
    if name in ("random_bits", "random_fold_in"):
        r = random_rule(ctx, eqn, [ctx.split(a, v.aval) for a, v in zip(ins, eqn.invars, strict=True)])
        if r is not None:
            return r
    whole = any(isinstance(a, _Dense) and _whole(v.aval) for a, v in zip(ins, eqn.invars, strict=True)) or \
        any(_whole(v.aval) for v in eqn.outvars)
    if whole and name in ("dynamic_slice", "dynamic_update_slice"):
        r = _dynamic_rows(ctx, eqn, ins)
        if r is not None:
            return r
    if whole:
        return _fallback(ctx, eqn, ins)
    ins = [ctx.split(a, v.aval) for a, v in zip(ins, eqn.invars, strict=True)]
    if name in _ELEMENTWISE:
        return _elementwise(ctx, eqn.primitive, eqn.params, ins, [v.aval.dtype for v in eqn.invars])
    if name in _MOVEMENT:
        r = _np_movement(eqn, ins)
        if r is not None:
            return r
        r = _movement(eqn, ins)
        return _fallback(ctx, eqn, ins) if r is None else r
    if name in _REDUCE:
        return _reduce(ctx, eqn, ins)
    if name == "iota":
        p = eqn.params
        with jax.ensure_compile_time_eval():
            return _lit(np.asarray(lax.broadcasted_iota(p["dtype"], p["shape"], p["dimension"])))
    return _fallback(ctx, eqn, ins)


# -- which values depend on the sample (a dataflow pass over the jaxpr, no tracing) ----------------


def _batched_vars(jaxpr, in_mask):
    """For each output of ``jaxpr``: whether it can depend on a batched input."""
    env = {}
    for v, m in zip(jaxpr.invars, in_mask, strict=True):
        env[v] = m
    read = lambda v: False if isinstance(v, jcore.Literal) else env.get(v, False)  # noqa: E731
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name == "scan":
            outs = _scan_mask(eqn, ins)
        elif name == "cond":
            outs = _cond_mask(eqn, ins)
        else:
            outs = [any(ins)] * len(eqn.outvars)
        for v, m in zip(eqn.outvars, outs, strict=True):
            env[v] = m
    return [read(v) for v in jaxpr.outvars]


def _scan_mask(eqn, ins):
    p = eqn.params
    nc, nk = p["num_consts"], p["num_carry"]
    consts, carry, xs = ins[:nc], list(ins[nc:nc + nk]), ins[nc + nk:]
    body = p["jaxpr"].jaxpr
    while True:
        out = _batched_vars(body, consts + carry + xs)
        new = [a or b for a, b in zip(carry, out[:nk], strict=True)]
        if new == carry:
            return carry + out[nk:]
        carry = new


def _cond_mask(eqn, ins):
    idx, ops = ins[0], ins[1:]
    outs = None
    for br in eqn.params["branches"]:
        o = _batched_vars(br.jaxpr, ops)
        outs = o if outs is None else [a or b for a, b in zip(outs, o, strict=True)]
    return [idx or m for m in outs]


# -- control flow ----------------------------------------------------------------------------------


def _scan(ctx, eqn, ins):
    p = eqn.params
    nc, nk = p["num_consts"], p["num_carry"]
    body = p["jaxpr"]
    jaxpr, bconsts = _closed(body)
    avals_in = [v.aval for v in jaxpr.invars]
    consts, carry, xs = ins[:nc], ins[nc:nc + nk], ins[nc + nk:]
    in_mask = [ctx.batched(a) for a in ins]
    mask = _scan_mask(eqn, in_mask)
    carry_mask, ys_mask = mask[:nk], mask[nk:]
    carry_avals = avals_in[nc:nc + nk]
    carry_whole = [isinstance(c, _Dense) or _whole(a) for c, a in zip(carry, carry_avals, strict=True)]
    flat0 = []
    for c, a, m, w in zip(carry, carry_avals, carry_mask, carry_whole, strict=True):
        flat0 += ctx.flatten(ctx.dense(c, a) if w else c, a, m)
    xs_dense = [ctx.dense(x, v.aval) for x, v in zip(xs, eqn.invars[nc + nk:], strict=True)]
    # the scan runs over the leading axis; the batch axis is last
    xs_arrays = [d.x for d in xs_dense]
    xs_batched = [d.batched for d in xs_dense]
    x_avals = avals_in[nc + nk:]
    y_avals = [v.aval for v in jaxpr.outvars[nk:]]

    def step(flat, x_t):
        vals, i = [], 0
        for a, w in zip(carry_avals, carry_whole, strict=True):
            v, n = ctx.unflatten(flat[i:], a, w)
            vals.append(v)
            i += n
        xv = []
        for x, b, a in zip(x_t, xs_batched, x_avals, strict=True):
            d = _Dense(x, b)
            xv.append(d if _whole(a) else ctx.split(d, a))
        outs = _eval_jaxpr(ctx, jaxpr, bconsts, list(consts) + vals + xv)
        new = []
        for o, a, m, w in zip(outs[:nk], carry_avals, carry_mask, carry_whole, strict=True):
            new += ctx.flatten(ctx.dense(o, a) if w else (ctx.split(o, a) if isinstance(o, _Dense) else o), a, m)
        ys = []
        for o, a, m in zip(outs[nk:], y_avals, ys_mask, strict=True):
            d = ctx.dense(o, a)
            x = d.x
            if m and not d.batched:
                x = jnp.broadcast_to(x[..., None], tuple(a.shape) + (ctx.B,))
            ys.append(jnp.asarray(x, a.dtype))
        return new, ys

    # the loop keeps the scan's place in the program's name stack (a remat's recomputation, a
    # transpose), which profiles read off the compiled loop's op_name (experiments.kernel_profile)
    with jax.named_scope(str(eqn.source_info.name_stack) or "scan"):
        flat, ys = lax.scan(step, flat0, xs_arrays, length=p["length"], reverse=p["reverse"], unroll=p["unroll"])
    outs, i = [], 0
    for a, w in zip(carry_avals, carry_whole, strict=True):
        v, n = ctx.unflatten(flat[i:], a, w)
        outs.append(v)
        i += n
    for y, v, m in zip(ys, eqn.outvars[nk:], ys_mask, strict=True):
        d = _Dense(y, m)
        outs.append(d if _whole(v.aval) else ctx.split(d, v.aval))
    return outs


def _cond(ctx, eqn, ins):
    branches = eqn.params["branches"]
    idx, ops = ins[0], ins[1:]
    op_avals = [v.aval for v in eqn.invars[1:]]
    out_avals = [v.aval for v in eqn.outvars]
    mask = _cond_mask(eqn, [ctx.batched(a) for a in ins])
    idx_el = ctx.split(idx, eqn.invars[0].aval)[()]
    if ctx.is_b(idx_el):                                  # per-sample branch: all, then select
        outs = [_eval_jaxpr(ctx, *_closed(br), list(ops)) for br in branches]
        sel, idx_s, idx_dt = [], ctx.split(idx, eqn.invars[0].aval), eqn.invars[0].aval.dtype
        for k, a in enumerate(out_avals):
            cases = [ctx.split(o[k], a) for o in outs]
            sel.append(_elementwise(ctx, lax.select_n_p, {}, [np.broadcast_to(idx_s, a.shape)] + cases,
                                    [idx_dt] + [a.dtype] * len(cases)))
        return sel
    whole_in = [isinstance(o, _Dense) or _whole(a) for o, a in zip(ops, op_avals, strict=True)]
    in_mask = [ctx.batched(o) for o in ops]
    flat_ops = []
    for o, a, m, w in zip(ops, op_avals, in_mask, whole_in, strict=True):
        flat_ops += ctx.flatten(ctx.dense(o, a) if w else o, a, m)
    whole_out = [_whole(a) for a in out_avals]

    def branch(br):
        def run(flat):
            vals, i = [], 0
            for a, w in zip(op_avals, whole_in, strict=True):
                v, n = ctx.unflatten(flat[i:], a, w)
                vals.append(v)
                i += n
            outs = _eval_jaxpr(ctx, *_closed(br), vals)
            res = []
            for o, a, m, w in zip(outs, out_avals, mask, whole_out, strict=True):
                res += ctx.flatten(ctx.dense(o, a) if w else ctx.split(o, a), a, m)
            return res
        return run

    index = jnp.asarray(idx_el, jnp.int32)
    res = lax.switch(index, [branch(br) for br in branches], flat_ops)
    outs, i = [], 0
    for a, w in zip(out_avals, whole_out, strict=True):
        v, n = ctx.unflatten(res[i:], a, w)
        outs.append(v)
        i += n
    return outs
