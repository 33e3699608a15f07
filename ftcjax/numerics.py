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

import functools

import jax
import jax.numpy as jnp

__all__ = ["sig", "vsig", "safe_norm", "norm_pow", "safe_div", "unit", "sign_pm", "clip_cotangent",
           "pos_pow", "sum_last", "dot_last", "max_last", "real_cbrt", "smooth_cbrt", "smooth_sig", "smooth_vsig"]


# --------------------------------------------------------------------------------------------
# Cheap building blocks. On XLA's CPU backend ``x ** a`` and ``cbrt`` are scalar libm calls
# (8 and 14 ns per float32 element here, against 1.5 ns for exp(a log x), which XLA vectorises),
# and a reduction over a last axis of 3 or 4 becomes a library call outside the surrounding
# fusion. These helpers keep the closed loop's arithmetic in fused, vectorised elementwise code.

def pos_pow(x, a):
    """``x ** a`` for ``x > 0`` as ``exp(a log x)`` (a few ulps of ``x ** a``). Exact for the
    static exponents 0, 1/2 and 1, and for a traced exponent equal to 0 or 1 (so that a traced
    ``alpha1 = 1`` reproduces the BS variant bitwise). The caller guards ``x = 0`` (double-where)."""
    if isinstance(a, (int, float)):
        if a == 0:
            return jnp.ones_like(x)
        if a == 1:
            return x
        if a == 0.5:
            return jnp.sqrt(x)
        return jnp.exp(jnp.asarray(a, x.dtype) * jnp.log(x))
    return _exp_pow(jnp.log(x), x, a)


def _exp_pow(log_x, x, a):
    """exp(a log x) with its value replaced by x where the traced a equals 1 (derivatives, in x
    and in a, are those of exp(a log x); y + (x - y) == x exactly since x and y are within ulps)."""
    y = jnp.exp(a * log_x)
    return y + jax.lax.stop_gradient(jnp.where(a == 1, x - y, jnp.zeros_like(y)))


def _fold_last(x, op, library_op, keepdims):
    """``op``-fold over a short last axis, unrolled (elementwise ops that fuse with their
    neighbours); axes longer than 8 use ``library_op``."""
    n = x.shape[-1]
    if n > 8:
        return library_op(x, -1, keepdims=keepdims)
    s = x[..., 0]
    for i in range(1, n):
        s = op(s, x[..., i])
    return s[..., None] if keepdims else s


def sum_last(x, keepdims=False):
    """Sum over a short last axis, unrolled."""
    return _fold_last(x, jnp.add, jnp.sum, keepdims)


def dot_last(a, b, keepdims=False):
    """Inner product over the last axis (unrolled like ``sum_last``)."""
    return sum_last(a * b, keepdims)


def max_last(x, keepdims=False):
    """Maximum over a short last axis, unrolled."""
    return _fold_last(x, jnp.maximum, jnp.max, keepdims)


def _abs_pow(ax, a):
    """|x|^a for ax >= 0 with the double-where guard: (value at 0, safe value elsewhere)."""
    nz = ax > 0
    safe = jnp.where(nz, ax, jnp.ones_like(ax))
    return nz, pos_pow(safe, a)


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


def real_cbrt(x):
    """Real cube root ``sign(x) |x|^(1/3)`` (0 at 0): ``sig(x, 1/3)``, by exp/log; no derivative
    guard (see ``controller.safe_cbrt``)."""
    return sig(x, 1.0 / 3.0)


def smooth_cbrt(x, eps):
    """The real root y of ``y^3 + eps^2 y = x`` (eps > 0): odd, infinitely differentiable, slope
    1/eps^2 at 0 and at most that everywhere, and within eps^2/(3 |y|) relative of ``cbrt(x)``
    once |y| >> eps. Closed form (one real root since eps^2 > 0):
    y = (2 eps/sqrt 3) sinh(arsinh(3 sqrt(3) x / (2 eps^3)) / 3)."""
    x = jnp.asarray(x)
    eps = jnp.asarray(eps, x.dtype)
    r3 = jnp.sqrt(jnp.asarray(3.0, x.dtype))
    return (2.0 * eps / r3) * jnp.sinh(jnp.arcsinh(x * (1.5 * r3 / eps ** 3)) / 3.0)


def smooth_vsig(x, a, eps: float):
    """``vsig(x, a)`` (eps = 0, exact) or its smooth surrogate ``(||x||^2 + eps^2)^((a-1)/2) x``
    (a static choice; for gradient-based tuning only, reported results use eps = 0)."""
    if eps == 0.0:
        return vsig(x, a)
    n2 = sum_last(x * x, keepdims=True) + eps * eps          # > 0: pos_pow needs no guard
    return pos_pow(n2, (a - 1.0) / 2.0) * x


def smooth_sig(x, a, eps: float):
    """``sig(x, a)`` (eps = 0, exact) or its smooth elementwise surrogate
    ``x (x^2 + eps^2)^((a-1)/2)``: infinitely differentiable, slope eps^(a-1) at 0, within a
    relative (1 + eps^2/x^2)^((a-1)/2) - 1 of sig(x, a) (a static choice, for tuning)."""
    if eps == 0.0:
        return sig(x, a)
    x = jnp.asarray(x)
    return x * pos_pow(x * x + eps * eps, (a - 1.0) / 2.0)


def _scaled_polar(x):
    """(nonzero mask, norm, unit vector) over the last axis with keepdims, computed from
    ``y = x / max|x_i|`` so that neither tiny nor huge vectors under/overflow when squared."""
    m = max_last(jnp.abs(x), keepdims=True)
    nz = m > 0
    safe_m = jnp.where(nz, m, jnp.ones_like(m))
    y = x / safe_m
    s = sum_last(y * y, keepdims=True)                   # in [1, n] where x != 0
    r = jnp.sqrt(jnp.where(nz, s, jnp.ones_like(s)))
    n = jnp.where(nz, safe_m * r, jnp.zeros_like(m))
    u = jnp.where(nz, y / r, jnp.zeros_like(y))
    return nz, n, u


@jax.custom_jvp
def _norm(x):
    return _scaled_polar(x)[1][..., 0]


@_norm.defjvp
def _norm_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    _, n, u = _scaled_polar(x)
    return n[..., 0], dot_last(u, dx)                      # d||x|| = u . dx (0 at x = 0)


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm over ``axis``, scaled against under/overflow; gradient 0 at x = 0."""
    x = jnp.moveaxis(jnp.asarray(x), axis, -1)
    n = _norm(x)
    return jnp.moveaxis(n[..., None], -1, axis) if keepdims else n


def _norm_parts(x):
    """(nonzero mask, safe norm) of the last axis, both with keepdims."""
    n = safe_norm(x, keepdims=True)
    nz = n > 0
    return nz, jnp.where(nz, n, jnp.ones_like(n))


def _polar_safe(x):
    """(nonzero mask, norm with 1 at x = 0, unit vector) over the last axis, keepdims."""
    nz, n, u = _scaled_polar(x)
    return nz, jnp.where(nz, n, jnp.ones_like(n)), u


def _vsig_dx(p, safe_n, u, dx, a):
    """x-part of d vsig = ||x||^(a-1) (dx + (a - 1) u (u . dx)) for x != 0 (p = ||x||^a)."""
    return (p / safe_n) * (dx + (a - 1.0) * u * dot_last(u, dx, keepdims=True))


@jax.custom_jvp
def _vsig(x, a):
    nz, safe_n, u = _polar_safe(x)
    return jnp.where(nz, _vsig_value(x, pos_pow(safe_n, a) * u, a), jnp.zeros_like(x))


def _vsig_value(x, pu, a):
    """||x||^a u, with x itself where the traced a equals 1 (the identity exactly, as for a
    static 1; derivatives come from the custom JVP)."""
    return jnp.where(a == 1, x, pu)


@_vsig.defjvp
def _vsig_jvp(primals, tangents):
    x, a = primals
    dx, da = tangents
    nz, safe_n, u = _polar_safe(x)
    log_n = jnp.log(safe_n)
    p = _exp_pow(log_n, safe_n, a)    # one log serves the value, the x- and the a-derivative
    out = jnp.where(nz, _vsig_value(x, p * u, a), jnp.zeros_like(x))
    # d vsig = (x-part) + vsig log||x|| da   (x != 0)
    t = _vsig_dx(p, safe_n, u, dx, a) + out * log_n * da
    # at x = 0: the derivative of the identity (a = 1), else 0 (infinite or zero true derivative)
    t0 = dx * _one_if_linear(a, x)
    return out, jnp.where(nz, t, t0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _vsig_static(x, a):
    """``_vsig`` for a Python-number exponent other than 1 (no exponent derivative; the static
    fast paths of ``pos_pow``)."""
    nz, safe_n, u = _polar_safe(x)
    return jnp.where(nz, pos_pow(safe_n, a) * u, jnp.zeros_like(x))


@_vsig_static.defjvp
def _vsig_static_jvp(a, primals, tangents):
    (x,), (dx,) = primals, tangents
    nz, safe_n, u = _polar_safe(x)
    p = pos_pow(safe_n, a)
    out = jnp.where(nz, p * u, jnp.zeros_like(x))
    return out, jnp.where(nz, _vsig_dx(p, safe_n, u, dx, a), jnp.zeros_like(dx))   # a != 1: 0 at x = 0


def vsig(x, a):
    """Multivariable signed power ``||x||^a x/||x||`` over the last axis; 0 at 0.

    ``a = 0`` gives the paper's multivariable ``sign(x) = x/||x||`` (0 at 0); ``a = 1`` is the
    identity. Custom JVP: exact derivative for x != 0, computed without squaring tiny numbers
    (finite at 1e-30 in float32); at x = 0 the identity for a = 1 and 0 otherwise.

    Args:
      x: (..., n) array.
      a: exponent >= 0.
    Returns:
      (..., n) array of ``x``'s dtype.
    """
    x = jnp.asarray(x)
    if isinstance(a, (int, float)):
        if a == 1:
            return x                  # the identity, exactly (the BS variant's exponents)
        return _vsig_static(x, float(a))
    return _vsig(x, jnp.asarray(a, x.dtype))


def unit(x):
    """``x / ||x||`` over the last axis, 0 at 0 (the paper's multivariable sign)."""
    return vsig(x, 0.0)


def norm_pow(x, p):
    """``||x||^p`` over the last axis for p >= 0, with ``0^0 = 1`` and a finite gradient at 0.

    Used for the prefactors ``||V_e||^(2/alpha1 - 2)`` of Eq. (30) and (43), whose exponent is 0
    for the BS variant (alpha1 = 1), where the value must be 1.
    """
    x = jnp.asarray(x)
    nz, n = _norm_parts(x)
    n = jnp.squeeze(n, -1)
    nz = jnp.squeeze(nz, -1)
    at_zero = jnp.where(jnp.asarray(p) == 0, jnp.ones_like(n), jnp.zeros_like(n))
    return jnp.where(nz, pos_pow(n, p), at_zero)


def safe_div(num, den, floor):
    """``num / max(den, floor)`` for ``den >= 0``: a documented floor instead of a 0 division."""
    den = jnp.maximum(den, floor)
    return num / den


def sqrt_pos(x):
    """``sqrt(max(x, 0))`` with a finite gradient everywhere: 0 where ``x <= 0`` (double where:
    ``jnp.sqrt(jnp.maximum(x, 0))`` has derivative inf * 0 = NaN there), 1 / (2 sqrt x) above."""
    x = jnp.asarray(x)
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, jnp.ones_like(x))), jnp.zeros_like(x))


def sign_pm(x):
    """Scalar sign with ``sign(0) := +1`` (anti-unwinding law, Eq. 39; docs/readings.md). No gradient."""
    x = jnp.asarray(x)
    return jnp.where(x >= 0, jnp.ones_like(x), -jnp.ones_like(x))


@jax.custom_vjp
def clip_cotangent(x, c):
    """Identity forward; in reverse mode the incoming cotangent is clipped elementwise to
    [-c, c] (gradient clipping through time, for one carried state). No effect on values or on
    forward-mode derivatives of the forward pass."""
    return x


def _clip_fwd(x, c):
    return x, c


def _clip_bwd(c, g):
    return jnp.clip(g, -c, c), jnp.zeros_like(c)


clip_cotangent.defvjp(_clip_fwd, _clip_bwd)
