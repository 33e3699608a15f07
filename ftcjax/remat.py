"""Reverse mode through checkpointed blocks, with residual buffers the reverse pass owns.

``blocks_vjp(step, params, carry0, n_blocks, L)`` runs ``n_blocks`` blocks of ``L`` steps of
``step(params, carry, k) -> (carry, rec)``, keeping the record of each block's first step, and
returns them with a pullback. It is the schedule of ``lax.scan`` over ``jax.checkpoint`` of each
block (the forward pass keeps each block's first carry; the pullback recomputes a block, keeping
each step's residuals, then runs back over its steps), written as an explicit pullback so that it
can own the residuals (docs/performance.md, "The residual buffers, owned"):

- their buffers are allocated once per pullback and carried from block to block (JAX's scan
  allocates and zeroes them again for every block);
- a residual that depends on neither the carry nor the step index (a function of the parameters
  alone) is computed once, not stored per step;
- a step's residuals are packed into a few rows of up to ``ROW_VALUES`` values of one dtype.

It is an explicit pullback rather than a ``jax.custom_vjp``, so that the rollout it serves
(``ftcjax.closed_loop.rollout_vjp``, the tuner's reverse mode) leaves ``rollout_impl`` open to
every JAX transformation, forward mode included.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .soa import depends_on_inputs

__all__ = ["blocks_vjp"]


def _floating(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _floats(tree) -> list:
    """The floating leaves of ``tree``, in order (the ones a cotangent carries)."""
    return [x for x in jax.tree_util.tree_leaves(tree) if _floating(x)]


def _cotangent(like, floats):
    """A cotangent shaped like ``like``: ``floats`` at its floating leaves, float0 zeros elsewhere."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    it = iter(floats)
    out = [next(it) if _floating(x) else np.zeros(jnp.shape(x), jax.dtypes.float0) for x in leaves]
    return jax.tree_util.tree_unflatten(treedef, out)


def _index(tree, i):
    """Row i of every leaf (a float0 cotangent's row is float0 zeros: it holds no values)."""
    return jax.tree_util.tree_map(
        lambda a: np.zeros(a.shape[1:], a.dtype) if a.dtype == jax.dtypes.float0 else a[i], tree)


def _run_block(step, params, carry, k0, L):
    """The block's L steps from ``carry``: (carry after them, the record of its first step)."""
    carry, rec0 = step(params, carry, k0)
    carry = jax.lax.fori_loop(1, L, lambda i, c: step(params, c, k0 + i)[0], carry)
    return carry, rec0


def _forward(step, params, carry0, n_blocks, L, keep):
    def body(carry, kb):
        new, rec = _run_block(step, params, carry, kb * L, L)
        return new, ((carry if keep else None), rec)

    carry, (firsts, recs) = jax.lax.scan(body, carry0, jnp.arange(n_blocks, dtype=jnp.int32))
    return carry, recs, firsts


def blocks_vjp(step, params, carry0, n_blocks: int, L: int):
    """``n_blocks`` blocks of ``L`` steps of ``step(params, carry, k) -> (carry, rec)`` (k the
    int32 step index): ((the final carry, the stacked records of each block's first step),
    pullback). ``pullback(ct_carry, ct_recs, rec_used=None)`` returns the cotangents of (params,
    carry0); integer and boolean leaves take and give float0 cotangents. rec_used: the indices of
    the record's floating leaves whose cotangents may be nonzero (None: all); the others'
    cotangents are ignored, and their derivatives neither stored nor run. The forward pass keeps
    each block's first carry; the pullback recomputes a block at a time into buffers it allocates
    once."""
    carry, recs, firsts = _forward(step, params, carry0, n_blocks, L, keep=True)

    def pullback(ct_carry, ct_recs, rec_used=None):
        return _reverse(step, n_blocks, L, params, firsts, ct_carry, ct_recs, rec_used)

    return (carry, recs), pullback


class _StepVJP:
    """One step's derivative with respect to the carry and the parameters' floating leaves, of the
    carry and the record leaves ``rec_used``: ``__call__`` gives (the carry after step k, the VJP's
    array leaves, a function that rebuilds the VJP from them; ``jax.vjp``'s VJP is a pytree)."""

    def __init__(self, step, params, rec_used):
        self.step, self.rec_used = step, rec_used
        self.p_leaves, self.p_def = jax.tree_util.tree_flatten(params)
        self.diff = [i for i, x in enumerate(self.p_leaves) if _floating(x)]

    def __call__(self, carry, k):
        def f(c, pd):
            leaves = list(self.p_leaves)
            for i, v in zip(self.diff, pd, strict=True):
                leaves[i] = v
            new, rec = self.step(jax.tree_util.tree_unflatten(self.p_def, leaves), c, k)
            rec_leaves = jax.tree_util.tree_leaves(rec)
            return new, [rec_leaves[i] for i in self.rec_used]

        (new, _), vjp = jax.vjp(f, carry, [self.p_leaves[i] for i in self.diff])
        leaves, treedef = jax.tree_util.tree_flatten(vjp)
        arrays = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array)]

        def rebuild(values):
            full = list(leaves)
            for i, v in zip(arrays, values, strict=True):
                full[i] = v
            return jax.tree_util.tree_unflatten(treedef, full)

        return new, [leaves[i] for i in arrays], rebuild

    def layout(self, carry_like):
        """For each of the VJP's array leaves, the index of its per-step buffer, or None when it
        depends on neither the carry nor k (the same at every step: JAX's scan hoists those too);
        a value that appears twice is kept once. Also the number of buffers."""
        closed = jax.make_jaxpr(lambda c, k: self(c, k)[1])(carry_like, jnp.int32(0))
        dep = depends_on_inputs(closed.jaxpr)
        slots, where = {}, []
        for v, d in zip(closed.jaxpr.outvars, dep, strict=True):
            where.append(slots.setdefault(v, len(slots)) if d else None)
        return where, len(slots)


ROW_VALUES = 32
"""The most residual values one buffer row holds: one step's ~400 kept residuals (float64, the
benchmark's case) are written as ~15-20 rows of one dtype, not one buffer each. Against JAX's
checkpointed scan, alternated in one process, one buffer per residual took 0.97x, 0.95x and 1.19x
of its time (64 flights fused, 256 fused, 32 under vmap), rows of 32 0.82x, 0.87x and 0.90x, rows
of 16 and 64 no better (docs/performance.md, "The residual buffers, owned")."""


class _Packing:
    """Where each kept residual of a step lives: a slice of a flat row of one dtype holding up to
    ``ROW_VALUES`` values, so that a step writes (and the reverse pass reads) a few buffer rows,
    not one per residual."""

    def __init__(self, like):
        self.like = like
        self.sizes = [int(np.prod(jnp.shape(x), dtype=int)) for x in like]
        groups, filling = [], {}
        for j, (x, n) in enumerate(zip(like, self.sizes, strict=True)):
            dt = jnp.result_type(x)
            g = filling.get(dt)
            if g is None or g[2] + n > ROW_VALUES:
                g = filling[dt] = [dt, [], 0]
                groups.append(g)
            g[1].append(j)
            g[2] += n
        self.groups = groups

    def buffers(self, L):
        """The zeroed buffers of L steps, allocated once per reverse pass."""
        return [jnp.zeros((L, n), dt) for dt, _, n in self.groups]

    def rows(self, values):
        """One step's kept residuals as the buffers' rows."""
        return [jnp.concatenate([jnp.ravel(values[j]) for j in js]) for _, js, _ in self.groups]

    def values(self, rows):
        """The kept residuals back from one step's rows."""
        out = [None] * len(self.like)
        for (_, js, _), r in zip(self.groups, rows, strict=True):
            o = 0
            for j in js:
                out[j] = r[o:o + self.sizes[j]].reshape(jnp.shape(self.like[j]))
                o += self.sizes[j]
        return out


def _kept(where, values, n_kept):
    """The per-step residuals among one step's ``values``, each once, in buffer order."""
    kept = [None] * n_kept
    for w, x in zip(where, values, strict=True):
        if w is not None:
            kept[w] = x
    return kept


def _reverse(step, n_blocks, L, params, firsts, ct_carry, ct_recs, rec_used):
    """The pullback of ``blocks_vjp``: the blocks in reverse, each recomputed into the buffers
    (allocated here, once) and then run back over step by step."""
    carry_like = _index(firsts, 0)
    rec_leaves = jax.tree_util.tree_leaves(ct_recs)
    if rec_used is None:
        rec_used = [i for i, x in enumerate(rec_leaves) if _floating(x)]
    sv = _StepVJP(step, params, list(rec_used))
    where, n_kept = sv.layout(carry_like)
    # One step's residuals: the invariant ones serve every step; the others give the buffers' shapes.
    _, probe, _ = sv(carry_like, jnp.int32(0))
    pack = _Packing(_kept(where, probe, n_kept))
    bufs0 = pack.buffers(L)
    ct_c0 = _floats(ct_carry)
    # zeros of the leaves' shapes, not zeros_like: a parameter may carry a sharding from outside
    # the shard_map that runs this pullback
    ct_p0 = [jnp.zeros(jnp.shape(x), jnp.result_type(x)) for x in _floats(params)]
    built = {}

    def one_block(j, c):
        kb = n_blocks - 1 - j
        ct_c, ct_p, bufs = c
        k0 = kb * L

        def record(i, cb):
            carry, bufs = cb
            new, values, built["rebuild"] = sv(carry, k0 + i)
            rows = pack.rows(_kept(where, values, n_kept))
            return new, [jax.lax.dynamic_update_index_in_dim(b, x, i, 0) for b, x in zip(bufs, rows, strict=True)]

        with jax.named_scope("rematted_computation"):       # the loop's role, as JAX's remat names it
            _, bufs = jax.lax.fori_loop(0, L, record, (_index(firsts, kb), bufs))
        ct_r = [rec_leaves[i][kb] for i in sv.rec_used]

        def back(jj, cc):
            i = L - 1 - jj
            ct_c, ct_p = cc
            rows = pack.values([jax.lax.dynamic_index_in_dim(b, i, 0, keepdims=False) for b in bufs])
            vjp = built["rebuild"]([x if w is None else rows[w] for w, x in zip(where, probe, strict=True)])
            ct_rec = [jnp.where(i == 0, r, jnp.zeros(jnp.shape(r), r.dtype)) for r in ct_r]
            d_c, d_p = vjp((_cotangent(carry_like, ct_c), ct_rec))
            return _floats(d_c), [a + b for a, b in zip(ct_p, d_p, strict=True)]

        with jax.named_scope("reverse_pass"):                # read by experiments.fusion_census.loop_role
            ct_c, ct_p = jax.lax.fori_loop(0, L, back, (ct_c, ct_p))
        return ct_c, ct_p, bufs

    ct_c, ct_p, _ = jax.lax.fori_loop(0, n_blocks, one_block, (ct_c0, ct_p0, bufs0))
    return _cotangent(params, ct_p), _cotangent(carry_like, ct_c)
