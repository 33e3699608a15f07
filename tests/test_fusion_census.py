"""experiments.fusion_census: the HLO reader counts the kernels of a loop whose structure is known."""

import jax
import jax.numpy as jnp

from experiments.fusion_census import census, loops


def _hlo(body, x):
    f = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda i, v: body(v), x))
    return f.lower(x).compile().as_text()


def test_one_elementwise_chain_is_one_kernel():
    # sin(x) * 2 + 1 over a vector fuses into a single loop fusion; the induction variable's
    # increment is a second, scalar fusion: 2 kernels per iteration, no more.
    c = census(_hlo(lambda v: jnp.sin(v) * 2.0 + 1.0, jnp.ones(64)), 64)
    assert 1 <= c["kernels_per_step"] <= 2, c
    assert c["bytes_materialised_per_sample_step"] >= 4          # at least the f32 result per element


def test_a_reduction_adds_a_kernel():
    # A full reduction cannot fuse with the elementwise consumer that broadcasts it back: the
    # census must see more kernels than for the plain chain.
    plain = census(_hlo(lambda v: jnp.sin(v) * 2.0 + 1.0, jnp.ones(64)), 64)
    red = census(_hlo(lambda v: jnp.sin(v) / jnp.sum(jnp.sin(v)), jnp.ones(64)), 64)
    assert red["kernels_per_step"] > plain["kernels_per_step"], (plain, red)


def test_the_loops_of_a_gradient_are_labelled_by_role():
    # jax.grad of a scan: XLA keeps the forward loop and the transposed (reverse) loop; the
    # census labels each from its while's op_name (the transpose marks the reverse pass).
    def f(x):
        return jnp.sum(jax.lax.scan(lambda c, _: (jnp.sin(c) * 1.1, None), x, None, length=10)[0])

    txt = jax.jit(jax.grad(f)).lower(jnp.ones(64)).compile().as_text()
    roles = sorted(c["role"] for c in loops(txt, 64))
    assert roles == ["forward", "reverse"], roles
