"""The fused engine's rules for single primitives on split values: elementwise arithmetic on
``(B,)`` components, data movement resolved while tracing, reductions as sums of components,
and ``vmap`` on whole values for everything else."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._values import _as, _Dense, _is_const, _objects, _whole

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


def _dynamic_rows(ctx, eqn, ins):
    """``dynamic_slice`` and ``dynamic_update_slice`` of a whole value at indices that are the
    same for every sample (a loop's counter): applied to the batch-last array directly, the batch
    axis taken whole, so a buffer written row by row stays in place (``_fallback``'s ``vmap``
    would move the batch axis to the front and back). None when an index depends on the sample."""
    name = eqn.primitive.name
    n_data = 2 if name == "dynamic_update_slice" else 1
    dense = [ctx.dense(a, v.aval) for a, v in zip(ins, eqn.invars, strict=True)]
    if any(d.batched for d in dense[n_data:]):
        return None
    idx = [d.x for d in dense[n_data:]]
    zero = jnp.zeros((), idx[0].dtype) if idx else 0
    if name == "dynamic_slice":
        op = dense[0]
        sizes = tuple(eqn.params["slice_sizes"])
        if op.batched:
            res = _Dense(lax.dynamic_slice(op.x, idx + [zero], sizes + (ctx.B,)), True)
        else:
            res = _Dense(lax.dynamic_slice(op.x, idx, sizes), False)
    else:
        op, up = dense[0], dense[1]
        batched = op.batched or up.batched
        x, u = op.x, up.x
        if batched and not op.batched:
            x = jnp.broadcast_to(x[..., None], x.shape + (ctx.B,))
        if batched and not up.batched:
            u = jnp.broadcast_to(u[..., None], u.shape + (ctx.B,))
        res = _Dense(lax.dynamic_update_slice(x, u, idx + ([zero] if batched else [])), batched)
    v = eqn.outvars[0]
    return res if _whole(v.aval) else ctx.split(res, v.aval)
