import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftcjax.numerics import (
    dot_last,
    max_last,
    norm_pow,
    pos_pow,
    real_cbrt,
    safe_norm,
    sig,
    sign_pm,
    smooth_sig,
    smooth_vsig,
    sqrt_pos,
    sum_last,
    unit,
    vsig,
)

EXPONENTS = [0.1, 0.5, 8.0 / 9.0, 0.9, 1.0, 1.5, 2.0]


@pytest.mark.parametrize("a", EXPONENTS)
def test_sig_matches_formula(a):
    x = np.random.default_rng(0).normal(size=50) * 3
    np.testing.assert_allclose(sig(jnp.asarray(x), a), np.abs(x) ** a * np.sign(x), rtol=1e-14)


@pytest.mark.parametrize("a", [0.0] + EXPONENTS)
def test_vsig_matches_formula(a):
    x = np.random.default_rng(1).normal(size=(20, 3))
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    np.testing.assert_allclose(vsig(jnp.asarray(x), a), n ** a * x / n, rtol=1e-13)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("a", EXPONENTS)
@pytest.mark.parametrize("x0", [0.0, 1e-30, -1e-30])
def test_sig_value_and_grad_finite_at_zero(dtype, a, x0):
    x = jnp.asarray(x0, dtype)
    v = sig(x, a)
    gx = jax.grad(sig)(x, a)
    ga = jax.grad(lambda aa: sig(x, aa))(jnp.asarray(a, dtype))
    assert v.dtype == dtype and gx.dtype == dtype
    assert np.isfinite(v) and np.isfinite(gx) and np.isfinite(ga)
    # exact value where defined. x**a is evaluated as exp(a log x): at |x| = 1e-30, |a log x|
    # reaches 138, so float32's relative rounding (6e-8) of that product gives up to ~1e-5 in
    # the result; float64 keeps it at ~3e-14.
    rtol = 1e-5 if dtype == jnp.float32 else 1e-12
    # Results below the dtype's range (1e-60 in float32) must underflow to (sub)normal zero.
    tiny = 2 * float(np.finfo(np.dtype(dtype)).smallest_subnormal)
    np.testing.assert_allclose(float(v), np.sign(x0) * abs(float(x)) ** a, rtol=rtol, atol=tiny)
    if x0 == 0.0:
        assert float(v) == 0.0
        # derivative at 0: the true one where finite (a >= 1), 0 where it is infinite (a < 1)
        assert float(gx) == (1.0 if a == 1.0 else 0.0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("a", [0.0] + EXPONENTS)
@pytest.mark.parametrize("scale", [0.0, 1e-30])
def test_vsig_value_and_grad_finite_at_zero(dtype, a, scale):
    x = jnp.asarray([1.0, -0.5, 0.25], dtype) * scale
    v = vsig(x, a)
    jac = jax.jacobian(vsig)(x, a)
    ga = jax.grad(lambda aa: jnp.sum(vsig(x, aa)))(jnp.asarray(a, dtype))
    assert v.dtype == dtype
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(jac)) and np.isfinite(ga)
    if scale == 0.0:
        assert np.all(np.asarray(v) == 0.0)
        expect = np.eye(3) if a == 1.0 else np.zeros((3, 3))
        np.testing.assert_array_equal(np.asarray(jac), expect)
    else:
        # 1e-30 does not underflow in float32: the norm is scaled before squaring.
        xd = np.asarray([1.0, -0.5, 0.25]) * scale
        n = np.linalg.norm(xd)
        # float32: see test_sig_value_and_grad_finite_at_zero for the 1e-5 tolerance.
        tiny = 2 * float(np.finfo(np.dtype(dtype)).smallest_subnormal)
        np.testing.assert_allclose(np.asarray(v, np.float64), n ** a * xd / n, rtol=1e-5, atol=tiny)


@pytest.mark.parametrize("a", [0.5, 0.9, 1.0, 1.9])
def test_vsig_grad_matches_finite_differences(a):
    # away from 0 the function is smooth: central differences with h = 1e-6 are accurate to
    # O(h^2 * |f'''|) ~ 1e-10, so 1e-7 relative leaves a wide margin.
    x = jnp.asarray([0.3, -0.7, 0.2])
    jac = np.asarray(jax.jacobian(vsig)(x, a))
    h = 1e-6
    fd = np.stack([(np.asarray(vsig(x.at[i].add(h), a)) - np.asarray(vsig(x.at[i].add(-h), a))) / (2 * h)
                   for i in range(3)], -1)
    np.testing.assert_allclose(jac, fd, rtol=1e-7, atol=1e-9)


def test_safe_norm_and_unit():
    x = jnp.zeros(3)
    assert float(safe_norm(x)) == 0.0
    assert np.all(np.asarray(jax.grad(safe_norm)(x)) == 0.0)
    assert np.all(np.asarray(unit(x)) == 0.0)
    y = jnp.asarray([3.0, 4.0, 0.0])
    assert float(safe_norm(y)) == 5.0
    np.testing.assert_allclose(jax.grad(safe_norm)(y), [0.6, 0.8, 0.0], rtol=1e-15)
    # overflow-safe: squaring 1e200 would overflow float64
    assert np.isclose(float(safe_norm(jnp.asarray([1e200, 1e200, 0.0]))), np.sqrt(2) * 1e200)


def test_norm_pow_zero_exponent_is_one():
    # The BS variant has exponent 0, where the value must be 1 even at x = 0 (docs/readings.md, Numerics).
    assert float(norm_pow(jnp.zeros(3), 0.0)) == 1.0
    assert float(norm_pow(jnp.zeros(3), 2.0 / 9.0)) == 0.0
    g = jax.grad(lambda x: norm_pow(x, 2.0 / 9.0))(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(float(norm_pow(jnp.asarray([3.0, 4.0, 0.0]), 0.5)), np.sqrt(5.0))


def test_sign_pm():
    np.testing.assert_array_equal(sign_pm(jnp.asarray([-2.0, 0.0, 3.0])), [-1.0, 1.0, 1.0])


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_pos_pow_and_real_cbrt_against_numpy(dtype):
    # exp(a log x) carries the rounding of log x times a into the result: a relative error of
    # about (|a log x| + 2) ulp, i.e. < 40 ulp for x in [1e-6, 1e6] and a <= 2 (float32: 40 x
    # 6e-8 = 2.4e-6 -> 5e-6; float64: 40 x 1.1e-16 -> 1e-14).
    tol = 5e-6 if dtype == jnp.float32 else 1e-14
    x = np.geomspace(1e-6, 1e6, 301)
    for a in (0.1, 1.0 / 3.0, 8.0 / 9.0, 1.7, 2.0):
        for aa in (a, jnp.asarray(a, dtype)):           # static and traced exponents
            np.testing.assert_allclose(np.asarray(pos_pow(jnp.asarray(x, dtype), aa), np.float64), x ** a, rtol=tol)
    for a in (0, 1, 0.5):                               # static fast paths: exact
        np.testing.assert_array_equal(np.asarray(pos_pow(jnp.asarray(x, dtype), a)),
                                      np.asarray(jnp.asarray(x, dtype) ** a))
    for a in (0.0, 1.0):                                # traced 0 and 1: exact too
        np.testing.assert_array_equal(np.asarray(pos_pow(jnp.asarray(x, dtype), jnp.asarray(a, dtype))),
                                      np.asarray(jnp.asarray(x, dtype) ** a))
    # the exponent derivative at a traced a = 1 is still x log x (not 0 from the exact-value fix)
    xs = jnp.asarray(2.5, dtype)
    da = jax.grad(lambda aa: pos_pow(xs, aa))(jnp.asarray(1.0, dtype))
    np.testing.assert_allclose(float(da), 2.5 * np.log(2.5), rtol=tol)
    y = np.concatenate([-x, [0.0], x])
    np.testing.assert_allclose(np.asarray(real_cbrt(jnp.asarray(y, dtype)), np.float64), np.cbrt(y), rtol=tol)
    assert float(real_cbrt(jnp.asarray(0.0, dtype))) == 0.0


def test_short_reductions_match_numpy():
    # unrolled sums/maxima over the last axis: the same additions in a fixed order (1e-15).
    x = np.random.default_rng(3).normal(size=(5, 7, 3))
    y = np.random.default_rng(4).normal(size=(5, 7, 3))
    np.testing.assert_allclose(sum_last(jnp.asarray(x)), x.sum(-1), rtol=1e-15)
    np.testing.assert_allclose(sum_last(jnp.asarray(x), keepdims=True), x.sum(-1, keepdims=True), rtol=1e-15)
    np.testing.assert_allclose(dot_last(jnp.asarray(x), jnp.asarray(y)), (x * y).sum(-1), rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(max_last(jnp.asarray(x)), x.max(-1))
    z = np.random.default_rng(5).normal(size=(4, 12))                  # long axis: library reduction
    np.testing.assert_allclose(sum_last(jnp.asarray(z)), z.sum(-1), rtol=1e-14)


@pytest.mark.parametrize("a", [0.0, 0.5, 0.9, 1.9])
def test_vsig_static_and_traced_exponent_agree(a):
    # a Python-number exponent takes a separate custom-JVP path (no exponent derivative, exact
    # fast paths); it must give the traced path's value and Jacobian (round-off: 1e-14).
    x = jnp.asarray([0.3, -0.7, 0.2])
    f_static = lambda v: vsig(v, a)  # noqa: E731
    f_traced = lambda v, aa: vsig(v, aa)  # noqa: E731
    aa = jnp.asarray(a)
    np.testing.assert_allclose(f_static(x), f_traced(x, aa), rtol=1e-14)
    np.testing.assert_allclose(jax.jacobian(f_static)(x), jax.jacobian(f_traced)(x, aa), rtol=1e-13, atol=1e-15)
    z = jnp.zeros(3)
    np.testing.assert_array_equal(jax.jacobian(f_static)(z), jax.jacobian(f_traced)(z, aa))


def test_sqrt_pos_value_and_gradient():
    """sqrt(max(x, 0)): exact value; gradient 1/(2 sqrt x) above 0 (analytic) and 0, not NaN, at
    0 and below (the double where)."""
    x = jnp.asarray([-1.0, 0.0, 0.25, 4.0])
    np.testing.assert_array_equal(np.asarray(sqrt_pos(x)), [0.0, 0.0, 0.5, 2.0])
    g = jax.vmap(jax.grad(sqrt_pos))(x)
    np.testing.assert_allclose(np.asarray(g), [0.0, 0.0, 1.0, 0.25], rtol=1e-15)


@pytest.mark.parametrize("a", [0.5, 8.0 / 9.0, 1.0, 1.5])
def test_smooth_surrogates_match_formula_and_are_smooth_at_zero(a):
    """The tuner's surrogates (x^2 + eps^2)^((a-1)/2) x and its vector form, computed as
    exp(p log(.)) (vectorised on CPU) against NumPy's power in float64: rtol 1e-13 covers the
    few ulps that exp(p log y) differs from y**p by (|p log y| <= 10 here). At exactly 0 the value
    is 0 and the slope is eps^(a-1), the analytic derivative, for a static and a traced exponent."""
    eps = 0.05
    x = np.random.default_rng(3).normal(size=(40, 3)) * np.array([1e-3, 1.0, 30.0])
    np.testing.assert_allclose(smooth_sig(jnp.asarray(x), a, eps), x * (x * x + eps ** 2) ** ((a - 1) / 2),
                               rtol=1e-13)
    n2 = np.sum(x * x, -1, keepdims=True) + eps ** 2
    np.testing.assert_allclose(smooth_vsig(jnp.asarray(x), a, eps), n2 ** ((a - 1) / 2) * x, rtol=1e-13)
    for exponent in (a, jnp.asarray(a)):
        d = jax.grad(lambda z, exponent=exponent: smooth_sig(z, exponent, eps))(jnp.asarray(0.0))
        np.testing.assert_allclose(d, eps ** (a - 1), rtol=1e-13)
    J = jax.jacobian(lambda z: smooth_vsig(z, a, eps))(jnp.zeros(3))
    np.testing.assert_allclose(J, eps ** (a - 1) * np.eye(3), rtol=1e-13)
