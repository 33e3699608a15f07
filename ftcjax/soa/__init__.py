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

from ._evaluate import _batched_vars, _eval_jaxpr
from ._values import SPLIT_MAX, _const_value, _Ctx, _Dense, _whole

__all__ = ["soa_vmap", "SPLIT_MAX", "depends_on_inputs"]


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


def depends_on_inputs(jaxpr) -> list:
    """For each output of ``jaxpr``: whether it can depend on any of its inputs (not only on its
    constants and literals); the dataflow pass that decides which values are batched, through
    loops and branches."""
    return _batched_vars(jaxpr, [True] * len(jaxpr.invars))
