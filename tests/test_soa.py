"""ftcjax.soa: the component-major evaluation equals jax.vmap of the same per-sample code.

The fused program performs the same arithmetic in the same order per element; what differs is
how XLA groups it into kernels, which may contract a multiply and an add into one rounding or
sum a vector's three components in another order. Each such difference is one rounding
(1.1e-16 relative in float64) per operation, so one closed-loop step (a few thousand operations,
most of them not chained) agrees to 1e-12 relative; over many steps the paper's sliding-mode
observers amplify round-off (docs/performance.md, "The fused step"), so rollouts are compared
to 1e-8 over a few hundred steps.
"""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from ftcjax import CONTROLLERS
from ftcjax.closed_loop import closed_loop_step, initial_carry
from ftcjax.devices import CPU_COLLECTIVE_FLAGS, MULTI_OUTPUT_FUSION_FLAG
from ftcjax.numerics import vsig
from ftcjax.sampling import ScenarioRanges, sample_scenarios
from ftcjax.soa import soa_vmap
from ftcjax.validation import resolved


def _close(a, b, rtol):
    """Every leaf of a equals b's to rtol relative to the leaf's largest magnitude (with 1 as a
    floor, so that values round-off-close to 0 are compared absolutely)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype, (x.shape, y.shape, x.dtype, y.dtype)
        if np.issubdtype(x.dtype, np.floating):
            scale = max(1.0, float(np.max(np.abs(y), initial=0.0)))
            err = float(np.max(np.abs(x - y), initial=0.0)) / scale
            assert err <= rtol, (err, rtol, x.shape)
        else:
            np.testing.assert_array_equal(x, y)


@functools.partial(jax.jit, static_argnums=0)
def _reference_step(cfg, gains, scs, carry, k):
    """The reference: jax.vmap of one closed-loop step, with the gains and the step index k as
    arguments, so that one compiled program per controller advances the warm-up
    (``_random_carries``) and gives the reference step."""
    return jax.vmap(lambda sc, c: closed_loop_step(cfg, gains, sc, c, k))(scs, carry)


def _random_carries(cfg, gains, scs):
    """One loop carry per sample, at the sampled (random) initial states, advanced 7 steps by the
    reference so that the controllers' observers and filters hold nonzero states."""
    c = jax.jit(jax.vmap(lambda sc: initial_carry(cfg, gains, sc)[0]))(scs)
    for k in range(7):
        c = _reference_step(cfg, gains, scs, c, jnp.asarray(k, jnp.int32))[0]
    return c


# Random initial errors, wind, turbulence, CoM offsets, plant multipliers and sensor noise and delay
# (the sensor buffer's delayed read is a gather at a run-time index: the one operation of the step
# that the fused path applies whole, by vmap).
SENSING = ScenarioRanges.sensing(noise=1.0, delay=(0, 2))


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_one_step_of_every_controller_equals_vmap_on_random_states(name):
    cfg = resolved(ftcjax.SimConfig(dt=1e-3, duration=0.01, controller=name))
    gains = CONTROLLERS[name].default_gains(jnp.float64)
    scs, _ = sample_scenarios(3, 4, ranges=SENSING)
    carry = _random_carries(cfg, gains, scs)
    k = jnp.asarray(7, jnp.int32)
    ref = _reference_step(cfg, gains, scs, carry, k)
    got = jax.jit(soa_vmap(lambda sc, c: closed_loop_step(cfg, gains, sc, c, k)))(scs, carry)
    _close(got, ref, 1e-12)


def test_the_backward_pass_equals_the_vjp_of_the_reference_step():
    # Reverse mode through soa_vmap is the transpose of the per-sample JVP of the step, evaluated
    # component-wise; it must equal jax.vjp of the vmapped reference, for the gains (shared:
    # summed over the samples) and for the carry (per sample). Forward mode likewise equals
    # jax.jvp of the reference.
    cfg = resolved(ftcjax.SimConfig(dt=1e-3, duration=0.01))
    gains = ftcjax.Gains.paper(jnp.float64)
    scs, _ = sample_scenarios(5, 4)
    carry = _random_carries(cfg, gains, scs)
    k = jnp.asarray(7, jnp.int32)

    def step(g, sc, c):
        out, rec = closed_loop_step(cfg, g, sc, c, k)
        return out.plant, rec.u_cmd

    ct = jax.tree_util.tree_map(lambda x: jnp.cos(jnp.arange(x.size, dtype=x.dtype).reshape(x.shape)),
                                jax.eval_shape(jax.vmap(step, (None, 0, 0)), gains, scs, carry))

    def pull(vm):
        def f(g, c):
            return vm(step, (None, 0, 0))(g, scs, c)
        _, vjp = jax.vjp(f, gains, carry)
        return vjp(ct)

    ref = jax.jit(lambda: pull(jax.vmap))()
    got = jax.jit(lambda: pull(soa_vmap))()
    # float0 cotangents of the integer and boolean carry leaves are compared by shape only
    fl = lambda t: [x for x in jax.tree_util.tree_leaves(t) if x.dtype != jax.dtypes.float0]  # noqa: E731
    _close(fl(got), fl(ref), 1e-10)

    tg = jax.tree_util.tree_map(lambda x: 0.1 * jnp.sin(jnp.arange(x.size, dtype=x.dtype).reshape(x.shape)), gains)

    def push(vm):
        return jax.jvp(lambda g: vm(step, (None, 0, 0))(g, scs, carry), (gains,), (tg,))

    _close(fl(jax.jit(lambda: push(soa_vmap))()), fl(jax.jit(lambda: push(jax.vmap))()), 1e-10)


@pytest.mark.parametrize("name", ["proposed", "se3"])
def test_a_rollout_batch_by_the_fused_engine_equals_the_vmap_engine(name):
    cfg = ftcjax.SimConfig(dt=1e-3, duration=0.3, controller=name, log_every=10)
    gains = CONTROLLERS[name].default_gains(jnp.float64)
    scs, _ = sample_scenarios(11, 6)
    a = ftcjax.rollout_batch(cfg, gains, scs, engine="fused", micro_batch=2)
    b = ftcjax.rollout_batch(cfg, gains, scs, engine="vmap", micro_batch=2)
    _close(a, b, 1e-8)


def test_gradients_through_the_fused_engine_equal_the_vmap_engine():
    cfg = ftcjax.SimConfig(dt=1e-3, duration=0.2, log_every=20, remat=True)
    gains = ftcjax.Gains.paper(jnp.float64)
    scs, _ = sample_scenarios(2, 4)

    def loss(g, engine):
        log = ftcjax.rollout_batch(cfg, g, scs, engine=engine, micro_batch=2)
        return jnp.mean(jnp.sum((log.state.pos_w - log.ref_pos) ** 2, -1))

    grad = jax.jit(jax.grad(loss), static_argnums=1)     # one program per engine, forward and reverse
    a = grad(gains, "fused")
    b = grad(gains, "vmap")
    _close(a, b, 1e-8)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(a))


def test_fractional_powers_keep_finite_exact_derivatives_at_zero():
    # vsig's custom JVP gives 0 (a < 1) and the identity (a = 1) at x = 0; the component-wise
    # program must keep that rule, in the per-sample gradient and through the custom JVP (reverse mode).
    x = jnp.array([[0.0, 0.0, 0.0], [1e-30, 0.0, -2e-30], [0.3, -0.4, 1.2]])
    a = jnp.array([0.5, 1.0, 0.75])

    def f(x, a):
        return jnp.sum(vsig(x, a) ** 2 + vsig(x, a))

    ref = jax.vmap(jax.grad(f, argnums=(0, 1)))(x, a)
    got = jax.jit(soa_vmap(jax.grad(f, argnums=(0, 1))))(x, a)
    _close(got, ref, 1e-15)
    through = jax.grad(lambda x, a: jnp.sum(soa_vmap(f)(x, a)), argnums=(0, 1))(x, a)
    _close(through, ref, 1e-15)
    assert all(bool(jnp.all(jnp.isfinite(t))) for t in jax.tree_util.tree_leaves(got))


def test_data_movement_control_flow_and_whole_values_match_vmap_exactly():
    # The component rules (cross products, concatenation, scatter at a constant index, norms),
    # a gather at a run-time index (applied whole), a cond on a per-sample predicate and one on
    # a shared one, and a scan whose stacked outputs are kept whole.
    def f(v, w, i, n):
        c = jnp.cross(v, w)
        m = jnp.concatenate([c, v[:1] * w[2:]]).at[1].set(jnp.linalg.norm(v))
        big = jnp.outer(jnp.arange(10.0), v).reshape(-1)              # 30 elements, split
        table = jnp.tile(m, 20)                                      # 80 elements: kept whole
        pick = table[i] + big[i]
        br = jax.lax.cond(pick > 0, lambda q: q * 2.0, lambda q: -q, m)
        sh = jax.lax.cond(n > 1, lambda q: q + 1.0, lambda q: q - 1.0, m)

        def body(carry, x):
            return carry * 0.5 + x * v[0], carry[:2]

        last, ys = jax.lax.scan(body, m[:3], jnp.ones((5, 3)) * w[None])
        return br, sh, last, ys, table * pick

    key = jax.random.PRNGKey(0)
    v = jax.random.normal(key, (6, 3))
    w = jax.random.normal(jax.random.fold_in(key, 1), (6, 3))
    i = jnp.array([0, 5, 17, 29, 3, 11])
    ref = jax.jit(jax.vmap(f, (0, 0, 0, None)))(v, w, i, 2)
    got = jax.jit(soa_vmap(f, (0, 0, 0, None)))(v, w, i, 2)
    _close(got, ref, 1e-15)


def test_random_draws_are_jaxs_bits_with_the_hash_written_out():
    # jax.random on threefry keys: the fused engine evaluates fold_in and the bits with the hash
    # written out (ftcjax.soa._threefry). uint32 arithmetic is exact, so every draw must equal
    # jax.vmap's bit for bit: per-sample keys, a shared key folded with per-sample counters, bits,
    # uniforms and normals; and the compiled program must hold no loop (JAX's CPU lowering of the
    # hash is one). Another key implementation (rbg) is left to the generic rule, also exact.
    keys = jax.random.split(jax.random.PRNGKey(3), 9)
    ks = jnp.arange(9, dtype=jnp.int32) * 1000 + 5

    def draws(key, k):
        sub = jax.random.fold_in(key, k)
        shared = jax.random.fold_in(jax.random.PRNGKey(7), k)
        return (jax.random.normal(sub, (4, 3)), jax.random.uniform(shared, (5,), jnp.float32),
                jax.random.bits(sub, (3,)), jax.random.normal(jax.random.fold_in(sub, 2), (2,)))

    ref = jax.jit(jax.vmap(draws))(keys, ks)
    fused = jax.jit(soa_vmap(draws))
    for a, b in zip(jax.tree_util.tree_leaves(fused(keys, ks)), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)
    assert " while(" not in fused.lower(keys, ks).compile().as_text()
    rbg = jax.vmap(lambda s: jax.random.key_data(jax.random.key(s, impl="rbg")))(ks)
    other = lambda kd: jax.random.normal(jax.random.wrap_key_data(kd, impl="rbg"), (3,))  # noqa: E731
    np.testing.assert_array_equal(jax.jit(soa_vmap(other))(rbg), jax.jit(jax.vmap(other))(rbg))


def test_bad_arguments_are_refused_before_tracing():
    f = soa_vmap(lambda x: x, in_axes=(1,))
    with pytest.raises(ValueError, match="in_axes entries must be 0 or None"):
        f(jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="one common leading size"):
        soa_vmap(lambda x, y: x + y)(jnp.ones(2), jnp.ones(3))
    with pytest.raises(ValueError, match="engine must be one of"):
        ftcjax.rollout_batch(ftcjax.SimConfig(duration=0.01), ftcjax.Gains.paper(),
                             sample_scenarios(0, 2)[0], engine="numba")


def test_the_fused_engine_keeps_micro_batch_reproducibility():
    # rollout_batch's promise with an int micro_batch: a sample's result depends only on its own
    # inputs and its position modulo micro_batch, so the first four samples of a batch of 8 are
    # bitwise those of the batch of 4.
    cfg = ftcjax.SimConfig(dt=1e-3, duration=0.1, log_every=10)
    scs, _ = sample_scenarios(4, 8)
    a = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), scs, micro_batch=4, shard=False)
    b = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), ftcjax.index(scs, slice(0, 4)), micro_batch=4, shard=False)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x)[:4], np.asarray(y))



def test_the_fusion_flag_is_set_at_import_and_can_be_refused():
    # import ftcjax appends XLA's CPU multi-output fusion to XLA_FLAGS (before the backend
    # starts); FTCJAX_NO_FUSION_FLAG=1 keeps it off, even when a parent process passed it down;
    # a user's own xla_backend_extra_options is left as it is.


    def flags_after_import(**env):
        e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "FTCJAX_NO_FUSION_FLAG")}
        e.update(env)
        out = subprocess.run([sys.executable, "-c", "import os, ftcjax; print(os.environ.get('XLA_FLAGS', ''))"],
                             env=e, capture_output=True, text=True, check=True)
        flags = out.stdout.split()
        # the patient collectives are set at import too, whatever the fusion flag does
        assert all(f in flags for f in CPU_COLLECTIVE_FLAGS), flags
        return " ".join(f for f in flags if f not in CPU_COLLECTIVE_FLAGS)

    assert MULTI_OUTPUT_FUSION_FLAG in flags_after_import()
    assert flags_after_import(FTCJAX_NO_FUSION_FLAG="1", XLA_FLAGS=f"--x=1 {MULTI_OUTPUT_FUSION_FLAG}") == "--x=1"
    own = "--xla_backend_extra_options=xla_cpu_flatten_after_fusion"
    assert flags_after_import(XLA_FLAGS=own) == own


def test_rows_written_and_read_at_a_loop_counter_stay_in_the_batch_last_buffer():
    """A buffer too large to split (a loop's per-step record, as ``ftcjax.remat`` keeps one),
    written and read a row at a time at the loop's counter: the same values as ``jax.vmap``, bit
    for bit (data movement only), with no transposition of the buffer in the compiled program
    (the generic rule would move the batch axis to the front and back at every write)."""
    L, K = 12, 40                       # L x K > SPLIT_MAX: kept whole

    def f(x, w):
        def write(i, buf):
            row = jnp.sin(x * (i + 1).astype(x.dtype)) + w
            return jax.lax.dynamic_update_index_in_dim(buf, row, i, 0)

        buf = jax.lax.fori_loop(0, L, write, jnp.zeros((L, K), x.dtype))

        def read(i, acc):
            return acc + jax.lax.dynamic_index_in_dim(buf, L - 1 - i, 0, keepdims=False) * i

        return buf, jax.lax.fori_loop(0, L, read, jnp.zeros((K,), x.dtype))

    x = jnp.linspace(-1.0, 1.0, 6 * K).reshape(6, K)
    w = jnp.linspace(0.0, 0.5, K)
    a = jax.jit(soa_vmap(f, in_axes=(0, None)))(x, w)
    b = jax.vmap(f, in_axes=(0, None))(x, w)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    hlo = jax.jit(soa_vmap(f, in_axes=(0, None))).lower(x, w).compile().as_text()
    assert " transpose(" not in hlo
