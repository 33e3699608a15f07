"""Guarded fractional powers, norms and divisions.

The paper's controller is built from two fractional powers (paper, "Notations"):

* ``sig(x, a) = |x|^a sign(x)`` elementwise (the paper's ``x^a``), and
* ``vsig(x, a) = ||x||^a x/||x||`` (the paper's ``||x||^a sign(x)``, multivariable sign).

Both are singular at 0: in value for ``a = 0`` (0/0) and in derivative for ``a < 1``. They are
implemented with the double-``where`` trick: the forward value is the exact formula wherever
``x != 0`` and exactly 0 at ``x = 0``; the derivative is the exact one wherever ``x != 0``, and at
exactly ``x = 0`` it is the true derivative where that is finite (``a > 1``: 0; ``a = 1``: 1, the
identity) and 0 where the true derivative is infinite (``a < 1``). Derivatives with respect to the
exponent ``a`` are exact away from 0 and 0 at 0 (their limit). Nothing here produces NaN or inf
for finite input, in float32 or float64; norms are computed with scaling so that tiny vectors
(1e-30 in float32) do not underflow.

Exponents may be Python floats or traced arrays (``alpha1`` is a tunable gain).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["sig", "vsig", "safe_norm", "norm_pow", "safe_div", "unit", "sign_pm"]


def _abs_pow(ax, a):
    """|x|^a for ax >= 0 with the double-where guard: (value at 0, safe value elsewhere)."""
    nz = ax > 0
    safe = jnp.where(nz, ax, jnp.ones_like(ax))
    return nz, safe ** a


def _one_if_linear(a, like):
    """1 where the exponent equals 1 (derivative of |x|^1 sign x at 0), else 0; no gradient."""
    return jnp.where(jnp.asarray(a) == 1, jnp.ones_like(like), jnp.zeros_like(like))


def sig(x, a):
    """Elementwise signed power ``|x|^a sign(x)``; 0 at 0.

    Args:
      x: array of any shape.
      a: exponent >= 0 (scalar, Python float or traced).
    Returns:
      array of ``x``'s shape and dtype.
    """
    x = jnp.asarray(x)
    nz, p = _abs_pow(jnp.abs(x), a)
    # At x == 0 the value is x * [a == 1] == 0 exactly; its x-derivative is 1 for a == 1, else 0.
    return jnp.where(nz, jnp.sign(x) * p, x * _one_if_linear(a, x))


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm over ``axis``, scaled against under/overflow; gradient 0 at x = 0."""
    x = jnp.asarray(x)
    m = jnp.max(jnp.abs(x), axis=axis, keepdims=True)
    nz = m > 0
    safe_m = jnp.where(nz, m, jnp.ones_like(m))
    y = x / safe_m
    n = safe_m * jnp.sqrt(jnp.sum(y * y, axis=axis, keepdims=True))
    n = jnp.where(nz, n, jnp.zeros_like(n))
    return n if keepdims else jnp.squeeze(n, axis=axis)


def _norm_parts(x):
    """(nonzero mask, safe norm) of the last axis, both with keepdims."""
    n = safe_norm(x, keepdims=True)
    nz = n > 0
    return nz, jnp.where(nz, n, jnp.ones_like(n))


def vsig(x, a):
    """Multivariable signed power ``||x||^a x/||x||`` over the last axis; 0 at 0.

    ``a = 0`` gives the paper's multivariable ``sign(x) = x/||x||`` (0 at 0); ``a = 1`` is the
    identity.

    Args:
      x: (..., n) array.
      a: exponent >= 0.
    Returns:
      (..., n) array of ``x``'s dtype.
    """
    x = jnp.asarray(x)
    nz, n = _norm_parts(x)
    out = (n ** a) * (x / n)
    return jnp.where(nz, out, x * _one_if_linear(a, x))


def unit(x):
    """``x / ||x||`` over the last axis, 0 at 0 (the paper's multivariable sign)."""
    return vsig(x, 0.0)


def norm_pow(x, p):
    """``||x||^p`` over the last axis for p >= 0, with ``0^0 = 1`` and a finite gradient at 0.

    Used for the prefactors ``||V_e||^(2/alpha1 - 2)`` of Eq. (30) and (43), whose exponent is 0
    for the BS variant (alpha1 = 1), where the value must be 1 (hazard H5).
    """
    x = jnp.asarray(x)
    nz, n = _norm_parts(x)
    n = jnp.squeeze(n, -1)
    nz = jnp.squeeze(nz, -1)
    at_zero = jnp.where(jnp.asarray(p) == 0, jnp.ones_like(n), jnp.zeros_like(n))
    return jnp.where(nz, n ** p, at_zero)


def safe_div(num, den, floor):
    """``num / max(den, floor)`` for ``den >= 0``: a documented floor instead of a 0 division."""
    den = jnp.maximum(den, floor)
    return num / den


def sign_pm(x):
    """Scalar sign with ``sign(0) := +1`` (anti-unwinding law, Eq. 39; hazard H11). No gradient."""
    x = jnp.asarray(x)
    return jnp.where(x >= 0, jnp.ones_like(x), -jnp.ones_like(x))
