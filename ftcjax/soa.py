"""Component-major evaluation: ``vmap`` over samples with every small array split into its
scalar components, each a contiguous ``(B,)`` array (struct of arrays).

``soa_vmap(f)`` computes the same thing as ``jax.vmap(f)`` (inputs batched on axis 0 or not at
all, outputs batched on axis 0). It traces ``f`` for one sample, then evaluates that program
again with every per-sample value of at most ``SPLIT_MAX`` elements held as a NumPy object array
of its components: a 3-vector is three ``(B,)`` arrays, a quaternion four. The readable
per-sample code (``(..., 3)`` vectors, ``jnp.cross``, concatenations, norms over the last axis)
then reaches XLA as elementwise arithmetic on ``(B,)`` arrays only:

- data movement (slices, concatenations, reshapes, broadcasts, transposes, gathers and scatters
  at constant indices) is resolved while tracing and costs no operation at run time;
- reductions over a vector's components become sums of its ``(B,)`` components;
- every remaining operation is elementwise over contiguous arrays, which XLA's CPU backend
  vectorises and fuses; a ``(B, 3)`` array's columns are strided, and each concatenation and
  reduction of the vmapped program ends a kernel.

Loops (``scan``, ``fori_loop``), ``cond``, ``jit``, ``checkpoint`` and custom derivative rules
are followed inside; larger values (a loop's stacked outputs, a log) are kept whole, batch axis
last, and any operation this module has no component rule for is applied to them by ``vmap``
(correct for every primitive, just not split). Where a derivative is taken *through*
``soa_vmap`` (forward or reverse mode), it is the per-sample JVP of ``f`` evaluated the same way
(and, in reverse mode, its transpose), so the library's custom JVP rules (the guarded
fractional powers) hold in the fused program too.

docs/architecture.md ("The fused engine") explains why the readable functions stay the only
source and this transformation derives the fused program from them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

__all__ = ["soa_vmap", "SPLIT_MAX"]

SPLIT_MAX = 64          # per-sample values with more elements than this are kept whole

_ELEMENTWISE = frozenset({
    "add", "sub", "mul", "div", "neg", "abs", "sign", "exp", "exp2", "log", "log1p", "expm1",
    "sqrt", "rsqrt", "cbrt", "sin", "cos", "tan", "tanh", "asin", "acos", "atan", "atan2", "sinh",
    "cosh", "asinh", "acosh", "atanh", "logistic", "pow", "integer_pow", "max", "min", "eq", "ne",
    "gt", "ge", "lt", "le", "and", "or", "not", "xor", "is_finite", "select_n",
    "convert_element_type", "stop_gradient", "add_any", "floor", "ceil", "round", "rem", "clamp",
    "square", "erf", "erfc", "erf_inv", "nextafter", "copy", "copy_p", "reduce_precision",
    "shift_left", "shift_right_logical", "shift_right_arithmetic", "population_count", "imag",
    "real", "conj",
})
_MOVEMENT = frozenset({"slice", "squeeze", "reshape", "broadcast_in_dim", "concatenate", "transpose",
                       "stack", "split", "unstack", "rev", "pad", "gather", "scatter", "dynamic_slice",
                       "dynamic_update_slice", "expand_dims"})
_REDUCE = {"reduce_sum": lax.add_p, "reduce_max": lax.max_p, "reduce_min": lax.min_p,
           "reduce_and": lax.and_p, "reduce_or": lax.or_p, "reduce_prod": lax.mul_p}
_INLINE = frozenset({"jit", "pjit", "closed_call", "core_call", "remat2", "checkpoint", "custom_jvp_call",
                     "custom_vjp_call"})


class _Dense:
    """A per-sample value kept whole: ``x`` has the per-sample shape, plus a last axis of B
    samples when ``batched``."""

    __slots__ = ("x", "batched")

    def __init__(self, x, batched):
        self.x, self.batched = x, batched


def _objects(shape):
    return np.empty(shape, dtype=object)


def _lit(value):
    a = np.asarray(value)
    out = _objects(a.shape)
    for i in np.ndindex(a.shape):
        out[i] = a[i]
    return out


def _as(e, dtype):
    """``e`` as an array of ``dtype``: a tracer of that dtype as it is, a constant by NumPy."""
    if isinstance(e, jax.core.Tracer) or isinstance(e, jax.Array):
        return e if e.dtype == dtype else lax.convert_element_type(e, dtype)
    return np.asarray(e, dtype)


def _is_const(e):
    return not isinstance(e, jax.core.Tracer) and np.ndim(e) == 0


class _Ctx:
    def __init__(self, B):
        self.B = B

    def is_b(self, e):
        return np.shape(e) == (self.B,) and self.B != 0

    def widen(self, e, dtype):
        e = _as(e, dtype)
        return e if e.shape == (self.B,) else lax.broadcast_in_dim(e, (self.B,), ())

    # -- conversions between the two forms -------------------------------------------------
    def split(self, v, aval):
        if not isinstance(v, _Dense):
            return v
        shape = tuple(aval.shape)
        out = _objects(shape)
        for i in np.ndindex(shape):
            out[i] = v.x[i]
        return out

    def dense(self, v, aval):
        if isinstance(v, _Dense):
            return v
        shape, dtype = tuple(aval.shape), aval.dtype
        els = v.ravel().tolist()
        batched = any(self.is_b(e) for e in els)
        if not els:
            return _Dense(jnp.zeros(shape + ((self.B,) if batched else ()), dtype), batched)
        if batched:
            x = jnp.stack([self.widen(e, dtype) for e in els]).reshape(shape + (self.B,))
        else:
            x = jnp.stack([jnp.asarray(e, dtype) for e in els]).reshape(shape)
        return _Dense(x, batched)

    def batched(self, v):
        if isinstance(v, _Dense):
            return v.batched
        return any(self.is_b(e) for e in v.ravel().tolist())

    # -- flat lists of arrays for loop carries and branch operands ---------------------------
    def flatten(self, v, aval, batched):
        """The arrays that hold ``v`` (its components, or the whole array), widened to B
        samples where ``batched``."""
        dtype = aval.dtype
        if isinstance(v, _Dense):
            x = v.x
            if batched and not v.batched:
                x = jnp.broadcast_to(x[..., None], tuple(aval.shape) + (self.B,))
            return [jnp.asarray(x, dtype)]
        if batched:
            return [self.widen(e, dtype) for e in v.ravel().tolist()]
        return [jnp.asarray(e, dtype) for e in v.ravel().tolist()]

    def unflatten(self, arrays, aval, whole):
        shape = tuple(aval.shape)
        if whole:
            a = arrays[0]
            return _Dense(a, a.ndim > len(shape)), 1
        n = int(np.prod(shape, dtype=int))
        out = _objects(n)
        for i in range(n):
            out[i] = arrays[i]
        return out.reshape(shape), n


def _whole(aval):
    return int(np.prod(aval.shape, dtype=int)) > SPLIT_MAX


# -- the evaluator ---------------------------------------------------------------------------------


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
    if any(isinstance(a, _Dense) and _whole(v.aval) for a, v in zip(ins, eqn.invars, strict=True)) or \
            any(_whole(v.aval) for v in eqn.outvars):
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


_NP_CONST = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "neg": np.negative, "max": np.maximum,
             "min": np.minimum, "eq": np.equal, "ne": np.not_equal, "lt": np.less, "le": np.less_equal,
             "gt": np.greater, "ge": np.greater_equal, "and": np.logical_and, "or": np.logical_or,
             "not": np.logical_not, "abs": np.abs}


def _const_elementwise(prim, params, es, dtypes):
    """A constant operation, folded by NumPy where its result is exact and the same as XLA's (so
    that index arithmetic stays constant for the movement rules); None otherwise."""
    name = prim.name
    if any(np.dtype(d).kind not in "biu" for d in dtypes) and name not in ("select_n", "convert_element_type"):
        return None                      # floating constants: left to XLA's own folding
    xs = [np.asarray(e, d) for e, d in zip(es, dtypes, strict=True)]
    if name in _NP_CONST:
        f = _NP_CONST[name]
        if name in ("and", "or", "not") and xs[0].dtype != np.bool_:
            return None
        return np.asarray(f(*xs)).astype(xs[0].dtype if name not in ("eq", "ne", "lt", "le", "gt", "ge")
                                          else np.bool_)
    if name == "select_n":
        return xs[1 + int(xs[0])]
    if name == "convert_element_type" and np.dtype(params["new_dtype"]).kind in "biu" \
            and xs[0].dtype.kind in "biu":
        return xs[0].astype(params["new_dtype"])
    return None


def _elementwise(ctx, prim, params, ins, dtypes):
    shape = np.broadcast_shapes(*[a.shape for a in ins])
    ins = [np.broadcast_to(a, shape) for a in ins]
    out = _objects(shape)
    for i in np.ndindex(shape):
        es = [a[i] for a in ins]
        if all(_is_const(e) for e in es):
            c = _const_elementwise(prim, params, es, dtypes)
            if c is not None:
                out[i] = c
                continue
        if any(ctx.is_b(e) for e in es):
            es = [e if ctx.is_b(e) else ctx.widen(e, d) for e, d in zip(es, dtypes, strict=True)]
        else:
            es = [_as(e, d) for e, d in zip(es, dtypes, strict=True)]
        out[i] = prim.bind(*es, **params)
    return out


def _np_movement(eqn, ins):
    """Data movement of object arrays by NumPy (no JAX dispatch); None where not covered."""
    name, p = eqn.primitive.name, eqn.params
    a = ins[0]
    if name == "slice":
        strides = p["strides"] or (1,) * a.ndim
        return a[tuple(slice(lo, hi, st) for lo, hi, st in zip(p["start_indices"], p["limit_indices"], strides,
                                                                strict=True))]
    if name == "squeeze":
        return a.reshape(tuple(eqn.outvars[0].aval.shape))
    if name == "reshape" and p.get("dimensions") is None:
        return a.reshape(tuple(p["new_sizes"]))
    if name == "expand_dims":
        return a.reshape(tuple(eqn.outvars[0].aval.shape))
    if name == "broadcast_in_dim":
        shape = tuple(p["shape"])
        view = [1] * len(shape)
        for src, dst in enumerate(p["broadcast_dimensions"]):
            view[dst] = a.shape[src]
        return np.broadcast_to(a.reshape(view), shape)
    if name == "concatenate":
        return np.concatenate(ins, axis=p["dimension"])
    if name == "transpose":
        return np.transpose(a, p["permutation"])
    if name == "rev":
        return np.flip(a, axis=tuple(p["dimensions"])) if p["dimensions"] else a
    if name == "stack":
        return np.stack(ins, axis=p["axis"])
    if name == "unstack":
        ax = p["axis"]
        return [a[(slice(None),) * ax + (slice(i, i + 1),)].reshape(a.shape[:ax] + a.shape[ax + 1:])
                for i in range(a.shape[ax])]
    if name == "split":
        cuts = np.cumsum([int(k) for k in p["sizes"]])[:-1]
        return np.split(a, cuts, axis=p["axis"])
    if name == "pad" and all(lo >= 0 and hi >= 0 for lo, hi, _ in p["padding_config"]):
        fill = ins[1].reshape(())[()]
        shape = tuple(eqn.outvars[0].aval.shape)
        out = _objects(shape)
        out[...] = _objects(())
        for i in np.ndindex(shape):
            out[i] = fill
        idx = tuple(slice(lo, lo + (n - 1) * (it + 1) + 1 if n else lo, it + 1)
                    for (lo, _, it), n in zip(p["padding_config"], a.shape, strict=True))
        out[idx] = a
        return out
    return None


def _data_operands(name, n):
    return {"gather": {0}, "dynamic_slice": {0}, "scatter": {0, 2}, "dynamic_update_slice": {0, 1},
            "pad": {0, 1}}.get(name, set(range(n)))


def _movement(eqn, ins):
    """Data movement resolved while tracing: the primitive is applied to arrays of element ids
    (every index operand must be a constant), and each output element is the input element
    whose id lands there."""
    prim = eqn.primitive
    data = _data_operands(prim.name, len(ins))
    pool, id_ins, offset = [], [], 0
    for k, (a, v) in enumerate(zip(ins, eqn.invars, strict=True)):
        if k in data:
            pool.extend(a.ravel().tolist())
            id_ins.append(np.arange(offset, offset + a.size, dtype=np.int32).reshape(a.shape))
            offset += a.size
        elif all(_is_const(e) for e in a.ravel().tolist()):
            id_ins.append(np.asarray([e for e in a.ravel().tolist()], v.aval.dtype).reshape(a.shape))
        else:
            return None                      # an index known only at run time
    with jax.ensure_compile_time_eval():
        res = prim.bind(*[jnp.asarray(x) for x in id_ins], **eqn.params)
        res = [np.asarray(r) for r in (res if prim.multiple_results else [res])]
    outs = []
    for r in res:
        o = _objects(r.shape)
        for i in np.ndindex(r.shape):
            o[i] = pool[int(r[i])]
        outs.append(o)
    return outs if prim.multiple_results else outs[0]


def _reduce(ctx, eqn, ins):
    (a,) = ins
    axes = tuple(eqn.params["axes"])
    keep = [d for d in range(a.ndim) if d not in axes]
    at = np.transpose(a, keep + list(axes))
    oshape = at.shape[:len(keep)]
    at = at.reshape(oshape + (-1,))
    prim, dtype = _REDUCE[eqn.primitive.name], eqn.invars[0].aval.dtype
    out = _objects(oshape)
    for i in np.ndindex(oshape):
        es = at[i].tolist()
        acc = np.empty((), object)
        acc[()] = es[0]
        for e in es[1:]:
            b = np.empty((), object)
            b[()] = e
            acc = _elementwise(ctx, prim, {}, [acc, b], [dtype, dtype])
        out[i] = acc[()]
    return out


def _fallback(ctx, eqn, ins):
    """Any primitive on whole values: ``vmap`` with the batch axis last."""
    dense = [ctx.dense(a, v.aval) for a, v in zip(ins, eqn.invars, strict=True)]

    def f(*xs):
        return eqn.primitive.bind(*xs, **eqn.params)

    if any(d.batched for d in dense):
        axes = [-1 if d.batched else None for d in dense]
        res = jax.vmap(f, in_axes=axes, out_axes=-1)(*[d.x for d in dense])
        batched = True
    else:
        res = f(*[d.x for d in dense])
        batched = False
    res = res if eqn.primitive.multiple_results else [res]
    outs = []
    for r, v in zip(res, eqn.outvars, strict=True):
        d = _Dense(r, batched)
        outs.append(d if _whole(v.aval) else ctx.split(d, v.aval))
    return outs if eqn.primitive.multiple_results else outs[0]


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


# -- the transformation ----------------------------------------------------------------------------


def _const_value(c):
    """A jaxpr constant as a value: split (NumPy scalars, or a traced array's elements) or whole."""
    if np.size(c) > SPLIT_MAX:
        return _Dense(jnp.asarray(c), False)
    if isinstance(c, (jax.core.Tracer, jax.Array)):
        out = _objects(np.shape(c))
        for i in np.ndindex(np.shape(c)):
            out[i] = c[i]
        return out
    return _lit(c)


def _run(jaxpr, B, leaves, batched, out_avals):
    """Evaluate ``jaxpr`` (one sample's program; its constants are the first inputs) for B
    samples: inputs batch-first where ``batched``, outputs batch-first."""
    ctx = _Ctx(B)
    ins = []
    for x, b, v in zip(leaves, batched, list(jaxpr.constvars) + list(jaxpr.invars), strict=True):
        if not b:
            ins.append(_const_value(x))
            continue
        d = _Dense(jnp.moveaxis(jnp.asarray(x), 0, -1), True)
        ins.append(d if _whole(v.aval) else ctx.split(d, v.aval))
    nc = len(jaxpr.constvars)
    outs = _eval_jaxpr(ctx, jaxpr, ins[:nc], ins[nc:])
    res = []
    for o, s in zip(outs, out_avals, strict=True):
        d = ctx.dense(o, s)
        x = d.x if d.batched else jnp.broadcast_to(d.x[..., None], tuple(s.shape) + (B,))
        res.append(jnp.moveaxis(jnp.asarray(x, s.dtype), -1, 0))
    return res


def _trace(f, leaves, batched):
    """One sample's program of ``f`` over the flat ``leaves``: (jaxpr, its constants, output avals,
    output tree)."""
    avals = [jax.ShapeDtypeStruct(jnp.shape(x)[1:] if b else jnp.shape(x), jnp.result_type(x))
             for x, b in zip(leaves, batched, strict=True)]
    closed, out_shape = jax.make_jaxpr(f, return_shape=True)(*avals)
    flat_out, out_tree = jax.tree_util.tree_flatten(out_shape)
    return closed.jaxpr, list(closed.consts), flat_out, out_tree


def soa_vmap(f, in_axes=0):
    """``jax.vmap(f, in_axes)`` for ``in_axes`` made of 0 and None (one per positional argument,
    or one for all), evaluated component by component (this module's docstring). Outputs are
    batched on axis 0. Derivatives through it (forward and reverse mode) are those of the
    per-sample JVP of ``f``, evaluated the same way (values ``f`` closes over included)."""

    @functools.wraps(f)
    def wrapped(*args):
        axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(f"soa_vmap: in_axes has {len(axes)} entries for {len(args)} arguments")
        leaves, in_tree = jax.tree_util.tree_flatten(tuple(args))
        batched = []
        for a, ax in zip(args, axes, strict=True):
            if ax not in (0, None):
                raise ValueError(f"soa_vmap: in_axes entries must be 0 or None, not {ax!r}")
            batched += [ax == 0] * len(jax.tree_util.tree_leaves(a))
        sizes = {jnp.shape(x)[0] for x, b in zip(leaves, batched, strict=True) if b}
        if len(sizes) != 1:
            raise ValueError(f"soa_vmap: the batched arguments need one common leading size, got {sorted(sizes)}")
        (B,) = sizes
        jaxpr, consts, out_avals, out_tree = _trace(
            lambda *xs: f(*jax.tree_util.tree_unflatten(in_tree, xs)), leaves, batched)
        run = _differentiable(jaxpr, B, (False,) * len(consts) + tuple(batched), out_avals)
        return jax.tree_util.tree_unflatten(out_tree, run(*consts, *leaves))

    return wrapped


def _differentiable(jaxpr, B, batched, out_avals):
    """The batched evaluation of ``jaxpr`` (constants first) as a ``custom_jvp`` whose rule is the
    per-sample JVP of the same program, evaluated component by component; reverse mode is JAX's
    transpose of that (linear, elementwise) rule."""
    nc = len(jaxpr.constvars)
    out_inexact = [jnp.issubdtype(a.dtype, jnp.inexact) for a in out_avals]

    def one(*xs):                            # one sample: constants, then inputs
        return jax.core.eval_jaxpr(jaxpr, xs[:nc], *xs[nc:])

    @jax.custom_jvp
    def run(*leaves):
        return _run(jaxpr, B, leaves, batched, out_avals)

    @run.defjvp
    def run_jvp(primals, tangents):
        n = len(primals)
        inexact = [jnp.issubdtype(jnp.result_type(x), jnp.inexact) for x in primals]
        diff_t = [jnp.asarray(t, jnp.result_type(x)) for x, t, m in zip(primals, tangents, inexact, strict=True) if m]

        def per_sample_jvp(*flat):               # one sample's inputs and input tangents
            xs, ts = flat[:n], flat[n:]

            def g(*diff):
                it = iter(diff)
                return one(*[next(it) if m else x for x, m in zip(xs, inexact, strict=True)])

            out, tout = jax.jvp(g, [x for x, m in zip(xs, inexact, strict=True) if m], list(ts))
            return list(out) + [t for t, m in zip(tout, out_inexact, strict=True) if m]

        flat_in = list(primals) + diff_t
        mask = tuple(batched) + tuple(b for b, m in zip(batched, inexact, strict=True) if m)
        fj, fconsts, f_avals, _ = _trace(per_sample_jvp, flat_in, mask)
        res = _run(fj, B, fconsts + flat_in, (False,) * len(fconsts) + mask, f_avals)
        outs, touts = res[:len(out_avals)], iter(res[len(out_avals):])
        tangents_out = [next(touts) if m else np.zeros(o.shape, jax.dtypes.float0)
                        for o, m in zip(outs, out_inexact, strict=True)]
        return outs, tangents_out

    return run

