"""The fused engine's rules for ``jax.random`` on threefry keys: ``random_fold_in`` and
``random_bits`` evaluated through the key implementation's own functions, down to
``threefry2x32``, the hash (Salmon et al., "Parallel random numbers: as easy as 1, 2, 3", SC 2011:
Threefry-2x32, 20 rounds), written out here on each ``(B,)`` component.

JAX lowers the hash on the CPU as a while loop over its five groups of four rounds, so every
random draw inside the step (the sensor model's noise: ``ftcjax.sensors``) is a loop of its own,
19 kernels per iteration, run five times per draw. Written out, the 20 rounds fuse with the step's
other kernels. The arithmetic is on uint32, exact, so the bits are JAX's (tests/test_soa.py
compares them; docs/performance.md, "The sensor noise's hash, written out")."""

from __future__ import annotations

import jax
import jax.extend.random as jrandom
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from ._values import _Dense, _objects

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)      # the key schedule's constant


def _rotl(x, d):
    return lax.shift_left(x, np.uint32(d)) | lax.shift_right_logical(x, np.uint32(32 - d))


def threefry2x32_words(k1, k2, x1, x2):
    """Threefry-2x32 of the counter words (x1, x2) under the key (k1, k2), all uint32 arrays of one
    shape: the two output words."""
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    a, b = x1 + ks[0], x2 + ks[1]
    for g in range(5):
        for r in _ROTATIONS[g % 2]:
            a = a + b
            b = _rotl(b, r) ^ a
        a = a + ks[(g + 1) % 3]
        b = b + ks[(g + 2) % 3] + np.uint32(g + 1)
    return a, b


def _hash_written_out(jaxpr, consts, *args):
    """Evaluate ``jaxpr`` with every ``threefry2x32`` replaced by ``threefry2x32_words`` (nested
    ``jit`` calls followed inside)."""
    env = dict(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    read = lambda v: v.val if isinstance(v, jcore.Literal) else env[v]  # noqa: E731
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        if eqn.primitive is jrandom.threefry2x32_p:
            outs = threefry2x32_words(*ins)
        elif eqn.primitive.name in ("jit", "pjit", "closed_call"):
            cj = eqn.params["jaxpr"] if "jaxpr" in eqn.params else eqn.params["call_jaxpr"]
            outs = _hash_written_out(cj.jaxpr, cj.consts, *ins)
        else:
            outs = eqn.primitive.bind(*ins, **eqn.params)
            outs = outs if eqn.primitive.multiple_results else [outs]
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def random_rule(ctx, eqn, ins):
    """``random_fold_in`` / ``random_bits`` of one threefry key per sample (an object array of
    shape () holding a ``(B,)`` key array, or an unbatched key): the implementation's function,
    vmapped over the key data with the hash written out. Outputs whole (``_Dense``; the bits) or a
    key; None (the caller's fallback) for any other key implementation or shape."""
    (key,) = ins[0].ravel().tolist() if ins[0].shape == () else (None,)
    if key is None or not jnp.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key) \
            or jax.random.key_impl(key) != "threefry2x32" or key.shape not in ((), (ctx.B,)):
        return None
    impl, p = jrandom.threefry_prng_impl, eqn.params
    if eqn.primitive.name == "random_bits":
        f = lambda kd: impl.random_bits(kd, p["bit_width"], tuple(p["shape"]))  # noqa: E731
        rest = []
    else:
        f, rest = impl.fold_in, [ctx.dense(ins[1], eqn.invars[1].aval)]
    closed = jax.make_jaxpr(f)(jax.ShapeDtypeStruct((2,), np.uint32), *[v.aval for v in eqn.invars[1:]])
    run = lambda kd, *r: _hash_written_out(closed.jaxpr, closed.consts, kd, *r)[0]  # noqa: E731
    data = jax.random.key_data(key)
    batched = key.shape == (ctx.B,) or any(d.batched for d in rest)
    if batched:
        data = data if key.shape else jnp.broadcast_to(data, (ctx.B, 2))
        out = jax.vmap(run, in_axes=[0] + [-1 if d.batched else None for d in rest])(data, *[d.x for d in rest])
    else:
        out = run(data, *[d.x for d in rest])
    if eqn.primitive.name == "random_bits":
        return _Dense(jnp.moveaxis(out, 0, -1) if batched else out, batched)
    res = _objects(())
    res[()] = jax.random.wrap_key_data(out, impl="threefry2x32")
    return res
