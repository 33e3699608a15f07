"""ftcjax.remat.blocks_vjp: reverse mode through checkpointed blocks whose pullback owns its
residual buffers.

Its pullback is compared with JAX's own reverse mode of the same computation: on a toy loop whose
carry and parameters hold integer and boolean leaves (a plain scan), and on the closed loop in the
tuner's configuration (``tuning.objective.sample_cost_grad`` against ``jax.grad`` of
``sample_cost`` through ``lax.scan`` over ``jax.checkpoint`` of each logged block).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from ftcjax import remat
from ftcjax.sampling import sample_scenarios
from ftcjax.validation import canonical
from tuning.objective import differentiated_leaves, sample_cost, sample_cost_grad


def _toy_step(p, carry, k):
    """A nonlinear step with an integer counter, a boolean flag and a vector in its carry."""
    x, n, flag = carry
    y = p["a"] * x + p["b"] * jnp.sin(x[::-1]) + 0.01 * k.astype(x.dtype) * p["scale"]
    flag = flag | (jnp.sum(y) > 3.0)
    y = jnp.where(flag, 0.5 * y, y)
    return (y, n + p["inc"], flag), {"x2": jnp.sum(x ** 2), "count": n}


def _toy_reference(p, carry0, n_blocks, L):
    """The same loop unrolled step by step in a plain scan (JAX's reverse mode, no checkpoint)."""
    def body(c, k):
        new, rec = _toy_step(p, c, k)
        return new, rec

    carry, recs = jax.lax.scan(body, carry0, jnp.arange(n_blocks * L, dtype=jnp.int32))
    return carry, jax.tree_util.tree_map(lambda r: r[::L], recs)


def _toy_cost(recs_weight=1.0):
    def cost(carry, recs):
        x, n, _ = carry
        return jnp.sum(x ** 3) + recs_weight * jnp.sum(jnp.cos(recs["x2"]))
    return cost


def _carry0(x0):
    return (x0, jnp.int32(0), jnp.asarray(False))


_P = {"a": jnp.asarray(0.9), "b": jnp.asarray([0.3, -0.2, 0.1]), "scale": jnp.asarray(1.5), "inc": jnp.int32(2)}
_X0 = jnp.asarray([0.4, -0.7, 0.2])


@pytest.mark.parametrize("n_blocks, L, recs_weight", [(3, 4, 1.0), (2, 1, 1.0), (4, 3, 0.0)])
def test_blocks_pullback_equals_plain_reverse_mode(n_blocks, L, recs_weight):
    cost = _toy_cost(recs_weight)
    (carry, recs), pullback = remat.blocks_vjp(_toy_step, _P, _carry0(_X0), n_blocks, L)
    v1 = cost(carry, recs)
    _, cost_vjp = jax.vjp(cost, carry, recs)
    gp1, gc1 = pullback(*cost_vjp(jnp.ones(())))

    def ref(p, x0):
        return cost(*_toy_reference(p, _carry0(x0), n_blocks, L))

    v0, (gp0, gx0) = jax.value_and_grad(ref, argnums=(0, 1), allow_int=True)(_P, _X0)
    # Same operations in another order (the pullback sums the parameters' cotangents block by
    # block): float64 round-off of a few ulps on O(1) values.
    np.testing.assert_allclose(v1, v0, rtol=1e-14)
    for k in ("a", "b", "scale"):
        np.testing.assert_allclose(gp1[k], gp0[k], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(gc1[0], gx0, rtol=1e-12, atol=1e-14)   # the carry's x is x0
    assert gp1["inc"].dtype == jax.dtypes.float0 and gc1[1].dtype == jax.dtypes.float0
    # The records' integer counter is the plain loop's.
    np.testing.assert_array_equal(recs["count"], _toy_reference(_P, _carry0(_X0), n_blocks, L)[1]["count"])


def test_the_tuners_gradient_equals_jax_reverse_mode_through_checkpointed_blocks():
    """The tuner's configuration (remat per logged block) on a sampled scenario (sensor noise,
    turbulence, gusts: integer keys and flags in the scenario and the carry):
    ``sample_cost_grad``'s gradient with respect to the gains equals ``jax.grad`` of
    ``sample_cost`` (JAX's reverse mode through ``jax.checkpoint`` of each block) to 1e-10, the
    costs to 1e-13 (float64 round-off of two summation orders)."""
    cfg = ftcjax.SimConfig(dt=2e-3, duration=0.12, log_every=20, remat=True)
    scs, _ = sample_scenarios(5, 1)
    sc = jax.tree_util.tree_map(lambda x: x[0], scs)
    gains, sc = canonical(ftcjax.Gains.paper(jnp.float64), sc)
    ours = jax.jit(lambda g: sample_cost_grad(cfg, g, sc))
    ref = jax.jit(jax.value_and_grad(lambda g: sample_cost(cfg, g, sc).J))
    out, g1 = ours(gains)
    v0, g0 = ref(gains)
    np.testing.assert_allclose(out.J, v0, rtol=1e-13)
    l1, l0 = jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g0)
    scale = max(float(np.max(np.abs(x))) for x in l0)
    assert scale > 0
    for a, b in zip(l1, l0, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * scale)


def test_differentiated_leaves_marks_the_leaves_a_gradient_can_reach():
    """``differentiated_leaves`` (which Log leaves the pullback differentiates): a leaf read only
    through ``isfinite`` or not read at all has a constant-zero gradient (False); a leaf the value
    depends on is True even where its gradient happens to be 0 at the point (x ** 2 at x = 0), and
    an integer leaf is True (its cotangent is float0 either way, never dropped)."""
    tree = {"used": jnp.zeros(3), "tested": jnp.ones(2), "unread": jnp.ones(4), "count": jnp.int32(3)}

    def f(t):
        return jnp.sum(t["used"] ** 2) + jnp.sum(jnp.isfinite(t["tested"])) + 0.0 * t["count"]

    marks = differentiated_leaves(f, tree)
    names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]
    assert dict(zip(names, marks, strict=True)) == {"['count']": True, "['tested']": False, "['unread']": False,
                                                     "['used']": True}
