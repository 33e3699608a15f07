"""The fused engine's two forms of a per-sample value: split (a NumPy object array of its
components, each a ``(B,)`` array or a constant) and whole (``_Dense``, batch axis last), and the
conversions between them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

SPLIT_MAX = 64          # per-sample values with more elements than this are kept whole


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
