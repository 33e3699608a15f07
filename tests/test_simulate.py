"""The rollout engine: batching, sharding, compilation caching, dtypes, bad input, divergence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from experiments.fusion_census import census
from ftcjax import closed_loop, simulate
from ftcjax.closed_loop import exogenous
from ftcjax.validation import resolved

CFG = ftcjax.SimConfig(dt=1e-3, duration=1.0, log_every=50)


def _batch(n, seed=0):
    rng = np.random.default_rng(seed)
    base = ftcjax.Scenario.case2()
    items = []
    for _ in range(n):
        p = base.plant.replace(m=jnp.asarray(0.55 * (1 + 0.1 * rng.uniform(-1, 1))))
        x0 = base.x0.replace(pos_w=jnp.asarray(rng.normal(size=3) * 0.3))
        items.append(base.replace(plant=p, x0=x0))
    return ftcjax.stack(items)


def test_vmap_equals_single():
    scs = _batch(4)
    logs = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), scs)
    assert logs.state.pos_w.shape == (4, CFG.n_log, 3)
    for i in range(4):
        one = ftcjax.rollout(CFG, ftcjax.Gains.paper(), ftcjax.index(scs, i))
        # Scalar and vectorised code round differently (~1e-16); the observers' discontinuous
        # sign amplifies that round-off, measured at up to 2.5e-5 m after 1 s (float64) on these
        # ~1 m trajectories: 1e-4 m bounds it while still catching any real difference.
        np.testing.assert_allclose(logs.state.pos_w[i], one.state.pos_w, rtol=0, atol=1e-4)


def test_batch_results_independent_of_batch_size_and_position():
    # micro-batching makes every sample's arithmetic independent of the batch layout: exact.
    scs = _batch(8)
    g = ftcjax.Gains.paper()
    full = ftcjax.rollout_batch(CFG, g, scs, micro_batch=4)
    part = ftcjax.rollout_batch(CFG, g, jax.tree_util.tree_map(lambda x: x[4:7], scs), micro_batch=4)
    np.testing.assert_array_equal(full.state.pos_w[4:7], part.state.pos_w)


@pytest.mark.parametrize("devices", [1, 2, 4])
def test_auto_micro_batch_pads_by_at_most_an_eighth(devices):
    # The rule, checked over every batch size up to 20,000: "auto" is the largest listed size
    # whose padding is <= B/8; where none qualifies, 64, or for fewer than 64 samples per device
    # the smallest of 8, 16, 32 that holds a device's share in one group (less padding than 64).
    sizes = simulate.MICRO_BATCH_SIZES
    for B in range(1, 20001):
        mb = ftcjax.resolve_micro_batch("auto", B, devices, "cpu")
        pad = lambda s, B=B: -(-B // (s * devices)) * s * devices - B  # noqa: E731
        ok = [s for s in sizes if pad(s) <= B / 8]
        share = -(-B // devices)
        small = min((s for s in simulate.SMALL_MICRO_BATCH_SIZES if share <= s), default=64)
        assert mb == (max(ok) if ok else small), (B, mb)
        if not ok:
            # one group holds a device's share, with no more padding than 64, and less at <= 32
            assert pad(mb) <= pad(64) and (share > 32 or (mb >= share and pad(mb) < pad(64))), (B, mb)
    assert ftcjax.resolve_micro_batch("auto", 4096, 2, "cpu") == 512
    assert ftcjax.resolve_micro_batch("auto", 64, 2, "cpu") == 32        # 2 x 32, not 2 x 64 (half padding)
    assert ftcjax.resolve_micro_batch("auto", 3, 1, "cpu") == 8
    # On an accelerator groups would run one after another: one vmap instead.
    assert ftcjax.resolve_micro_batch("auto", 10 ** 6, 1, "gpu") == 0
    assert ftcjax.resolve_micro_batch(None, 100, 2) == 0
    assert ftcjax.resolve_micro_batch(7, 100, 2) == 7


@pytest.mark.parametrize("bad", [-1, "fast", 2.5, True])
def test_bad_micro_batch_rejected_before_tracing(bad):
    with pytest.raises(ValueError, match="micro_batch must be an int >= 0, None or 'auto'"):
        ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), _batch(2), micro_batch=bad)


def test_auto_micro_batch_is_the_resolved_fixed_layout():
    # "auto" only picks the size: the result is bitwise the explicit size's.
    scs = _batch(3)
    mb = ftcjax.resolve_micro_batch("auto", 3, jax.device_count())
    a = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), scs)
    b = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), scs, micro_batch=mb)
    np.testing.assert_array_equal(a.state.pos_w, b.state.pos_w)


def test_batched_gains():
    scs = _batch(3)
    g = ftcjax.stack([ftcjax.Gains.paper().replace(K_P=jnp.asarray(k)) for k in (0.5, 1.0, 2.0)])
    logs = ftcjax.rollout_batch(CFG, g, scs, gains_batched=True)
    one = ftcjax.rollout(CFG, ftcjax.Gains.paper().replace(K_P=jnp.asarray(2.0)), ftcjax.index(scs, 2))
    np.testing.assert_allclose(logs.state.pos_w[2], one.state.pos_w, atol=1e-4)  # see test_vmap_equals_single


def test_no_recompilation_on_new_values():
    sc = ftcjax.Scenario.case1()
    ftcjax.rollout(CFG, ftcjax.Gains.paper(), sc)
    g2 = ftcjax.Gains.paper().replace(K_V=jnp.asarray(5.0), alpha1=jnp.asarray(0.8))
    sc2 = sc.replace(plant=sc.plant.replace(m=jnp.asarray(0.6)))
    ftcjax.rollout(CFG, g2, sc2)           # same shapes, dtypes and structure as the first call
    n = simulate._rollout_jit._cache_size()
    g3 = g2.replace(K_q=jnp.asarray(20.0))
    ftcjax.rollout(CFG, g3, sc2.replace(dist=sc2.dist.replace(t_wind=jnp.asarray(0.5))))
    assert simulate._rollout_jit._cache_size() == n


def test_float32_in_float32_out():
    sc = ftcjax.Scenario.case1(dtype=jnp.float32)
    g = ftcjax.Gains.paper(dtype=jnp.float32)
    log = ftcjax.rollout(CFG, g, sc)
    for leaf in jax.tree_util.tree_leaves(log):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert leaf.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(log.state.pos_w)))
    log64 = ftcjax.rollout(CFG, ftcjax.Gains.paper(), ftcjax.Scenario.case1())
    # float32 and float64 agree to float32 chatter level on this 1 s transient
    np.testing.assert_allclose(log.state.pos_w, log64.state.pos_w, atol=1e-3)


def test_mixed_dtypes_rejected():
    with pytest.raises(ValueError, match="dtype"):
        ftcjax.rollout(CFG, ftcjax.Gains.paper(dtype=jnp.float32), ftcjax.Scenario.case1())


@pytest.mark.parametrize("kw,match", [
    (dict(dt=0.0), "dt"), (dict(dt=-1e-3), "dt"), (dict(duration=0.0), "duration"),
    (dict(duration=1.00037), "multiple of dt"), (dict(integrator="rk45"), "integrator"),
    (dict(controller="lqr"), "controller"), (dict(log_every=0), "log_every"),
    (dict(log_every=7), "log_every"), (dict(com_model="x"), "com_model"),
])
def test_bad_config(kw, match):
    with pytest.raises(ValueError, match=match):
        ftcjax.rollout(CFG.replace(**kw), ftcjax.Gains.paper(), ftcjax.Scenario.case1())


@pytest.mark.parametrize("kw,match", [(dict(f_chi_t_sign=0), "f_chi_t_sign"), (dict(sign_eps=-1.0), "sign_eps"),
                                      (dict(aux_eps=float("nan")), "aux_eps"), (dict(nope=1), "unknown options")])
def test_bad_paper_options(kw, match):
    """The paper law's options live in its spec (paper_controller), checked there by name."""
    with pytest.raises(ValueError, match=match):
        ftcjax.paper_controller("proposed", **kw)


def test_paper_options_are_bound_into_one_spec():
    """The same options give the same spec object (one compiled program), no options the
    registered one; a rollout with a spec equals the rollout with its name when the options are
    the defaults, bitwise."""
    a = ftcjax.paper_controller("bs", sign_eps=0.05)
    assert a is ftcjax.paper_controller("bs", sign_eps=0.05) and a.options.sign_eps == 0.05
    assert ftcjax.paper_controller("no_do") is ftcjax.get_controller("no_do")
    sc = ftcjax.Scenario.case1()
    cfg = CFG.replace(duration=0.2)
    x = ftcjax.rollout(cfg, ftcjax.Gains.paper(), sc)
    y = ftcjax.rollout(cfg.replace(controller=ftcjax.paper_controller("proposed")), ftcjax.Gains.paper(), sc)
    np.testing.assert_array_equal(np.asarray(x.state.pos_w), np.asarray(y.state.pos_w))


@pytest.mark.parametrize("change,match", [
    (lambda s: s.replace(plant=s.plant.replace(m=jnp.asarray(-1.0))), "PlantParams.m"),
    (lambda s: s.replace(plant=s.plant.replace(J=jnp.asarray([1e-3, -1e-3, 1e-3]))), "PlantParams.J"),
    (lambda s: s.replace(plant=s.plant.replace(Tr=jnp.asarray(0.0))), "PlantParams.Tr"),
    (lambda s: s.replace(plant=s.plant.replace(u_min=jnp.asarray([3.0, -1, -1, -1]))), "u_min"),
    (lambda s: s.replace(plant=s.plant.replace(J=jnp.ones(4))), "shape"),
    (lambda s: s.replace(x0=s.x0.replace(quat=jnp.ones(3))), "quat"),
    (lambda s: s.replace(coeffs=s.coeffs.replace(kt0=jnp.asarray(-10.0))), "kt0"),
])
def test_bad_scenario(change, match):
    with pytest.raises(ValueError, match=match):
        ftcjax.rollout(CFG, ftcjax.Gains.paper(), change(ftcjax.Scenario.case1()))


def test_bad_gains():
    with pytest.raises(ValueError, match="alpha1"):
        ftcjax.rollout(CFG, ftcjax.Gains.paper().replace(alpha1=jnp.asarray(0.4)), ftcjax.Scenario.case1())
    with pytest.raises(ValueError, match="K_V"):
        ftcjax.rollout(CFG, ftcjax.Gains.paper().replace(K_V=jnp.asarray(-4.0)), ftcjax.Scenario.case1())
    with pytest.raises(ValueError, match="Gains"):
        ftcjax.rollout(CFG, ftcjax.OpenLoopGains.default(), ftcjax.Scenario.case1())
    with pytest.raises(ValueError, match="leading sample axis"):
        ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), ftcjax.Scenario.case1())


def test_divergence_flagged_frozen_and_finite():
    sc = ftcjax.Scenario.case1()
    bad = sc.replace(dist=sc.dist.replace(wind_w=jnp.asarray([400.0, 0, 0]), t_wind=jnp.asarray(0.1)))
    scs = ftcjax.stack([sc, bad])
    cfg = CFG.replace(duration=2.0)
    logs = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), scs)
    assert not bool(logs.diverged[0]) and bool(logs.diverged[1])
    for leaf in jax.tree_util.tree_leaves(logs):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    k = int(np.argmax(np.asarray(logs.diverged_t[1])))
    np.testing.assert_array_equal(
        logs.state.pos_w[1, k:], np.broadcast_to(logs.state.pos_w[1, k], logs.state.pos_w[1, k:].shape)
    )


SHARD_SCRIPT = r"""
import json, os, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
sys.path.insert(0, os.getcwd())
import ftcjax
from tests.test_simulate import _batch, CFG
assert jax.device_count() == 2, jax.devices()
scs = _batch(5)                      # odd on purpose: padded to 6 and trimmed
a = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), scs, shard=True)
b = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), scs, shard=False)
# inside a user's jit (traced inputs): shard_map alone splits the batch
c = jax.jit(lambda s: ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), s, shard=True).state.pos_w)(scs)
# a batch that needs no padding (6 = 2 devices x micro-batch 1) stays sharded
d = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), _batch(6), shard=True, micro_batch=1)
print(json.dumps({"n": int(a.state.pos_w.shape[0]),
                  "diff": float(np.abs(np.asarray(a.state.pos_w) - np.asarray(b.state.pos_w)).max()),
                  "diff_traced": float(np.abs(np.asarray(c) - np.asarray(a.state.pos_w)).max()),
                  "traced_devices": len(c.sharding.device_set), "traced_n": int(c.shape[0]),
                  "padded_devices": len(a.state.pos_w.sharding.device_set),
                  "unpadded_devices": len(d.state.pos_w.sharding.device_set)}))
"""


def test_sharded_over_two_host_devices_equals_unsharded():
    from conftest import run_on_two_devices  # noqa: PLC0415  (SHARD_SCRIPT imports this module)
    res = run_on_two_devices(SHARD_SCRIPT)
    assert res["n"] == 5
    # XLA compiles the partitioned (2-device) program with different fusion than the 1-device
    # one, so round-off differs (~1e-16) and the observers' sign amplifies it (measured 2.3e-5 m
    # after 1 s); on one device results are bitwise layout-independent (test above).
    assert res["diff"] < 1e-4, res
    # a padded batch is trimmed on the host (no second multi-device program), one that needs no
    # padding is returned as it was computed, split over both devices
    assert res["padded_devices"] == 1 and res["unpadded_devices"] == 2, res
    # the same per-device program, called from inside jit: padded, split over both devices, trimmed
    assert res["traced_n"] == 5 and res["traced_devices"] == 2, res
    assert res["diff_traced"] < 1e-4, res


def test_true_plant_reaches_the_controller_only_through_the_state():
    """The controller is given ControllerInfo (nominal coefficients, input limits, gravity): the
    same for plants of another mass, inertia, thrust and torque coefficients, arms or motor lag;
    and its first command, computed from the measured initial state, has exactly zero derivative
    with respect to the true mass, inertia, k_f, k_q and motor lag, but not to the nominal k_t0."""
    sc = ftcjax.Scenario.case2()
    p = sc.plant
    other = sc.replace(plant=p.replace(m=p.m * 1.3, J=p.J * 0.7, kf=p.kf * 1.1, kq=p.kq * 0.9, Tr=p.Tr * 2,
                                       l1=p.l1 * 1.2, l2=p.l2 * 0.8))
    a, b = ftcjax.ControllerInfo.from_scenario(sc), ftcjax.ControllerInfo.from_scenario(other)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    cfg = ftcjax.SimConfig(dt=1e-3, duration=0.01, log_every=1)

    def first_command(plant, coeffs):
        return jnp.sum(ftcjax.rollout(cfg, ftcjax.Gains.paper(), sc.replace(plant=plant, coeffs=coeffs)).u_cmd[0])

    gp, gc = jax.grad(first_command, argnums=(0, 1))(sc.plant, sc.coeffs)
    for name in ("m", "J", "kf", "kq", "Tr", "l1", "l2"):
        assert np.all(np.asarray(getattr(gp, name)) == 0.0), name
    assert float(gc.kt0) != 0.0


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_all_finite_is_exact(dtype):
    # One scalar test for the whole state: x * 0 is 0 for every finite x (the largest finite
    # number included) and NaN for inf or NaN, so the sum is finite iff every element is.
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs JAX_ENABLE_X64=1")
    big = np.finfo(dtype).max
    tree = {"a": jnp.full((3,), big, dtype), "b": jnp.asarray(-big, dtype), "c": jnp.zeros((2, 4), dtype),
            "flag": jnp.asarray(True)}
    f = jax.jit(simulate._all_finite)
    assert bool(f(tree))
    for leaf, idx in (("a", 1), ("b", ()), ("c", (1, 3))):
        for bad in (np.inf, -np.inf, np.nan):
            t = dict(tree)
            t[leaf] = tree[leaf].at[idx].set(bad)
            assert not bool(f(t)), (leaf, bad)


def test_carried_inputs_are_written_in_place_and_unchanged():
    # A loop shaped like the rollout's: the state reads the carried exogenous inputs of step k,
    # then step k + 1's are computed and carried. Computed independently of the step, XLA's copy
    # insertion cannot order every read of the old inputs before the write of the new ones and
    # copies them (the census counts `copy` kernels); tied to the step's last value (`after`),
    # they are written in place. t + 0 is t, so the two loops compute bitwise the same states.
    cfg = ftcjax.SimConfig(dt=1e-3, duration=0.1)
    scs = _batch(4)

    def run(ordered):
        def one(s):
            def body(k, c):
                x, (t, ref, winds) = c
                x = x + cfg.dt * (ref.pos - x + sum(winds))
                flag = ~jnp.all(jnp.isfinite(x))
                return x, exogenous(cfg, s, k + 1, after=flag if ordered else None)
            return jax.lax.fori_loop(0, 100, body, (s.x0.pos_w, exogenous(cfg, s, 0)))[0]
        compiled = jax.jit(jax.vmap(one)).lower(scs).compile()
        return census(compiled.as_text(), 4)["by_kind"].get("copy", 0), compiled(scs)

    (copies_free, x_free), (copies_tied, x_tied) = run(False), run(True)
    assert copies_free > 0           # the mechanism this guards against is still XLA's behaviour
    assert copies_tied == 0
    np.testing.assert_array_equal(x_tied, x_free)


def test_a_forward_rollout_traces_the_step_once_and_records_from_the_carry(monkeypatch):
    # A forward rollout records each block's first step by step_record (the controller at the
    # carry, no plant) and runs the block's steps unrecorded: one traced step, so RK4's four plant
    # evaluations are traced four times, not eight (the recorded step peeled off the loop was a
    # second copy of the step in every program).
    calls = []
    real = closed_loop.plant_derivative
    monkeypatch.setattr(closed_loop, "plant_derivative", lambda *a, **k: calls.append(1) or real(*a, **k))
    cfg = resolved(ftcjax.SimConfig(dt=1e-3, duration=0.05, log_every=10))
    sc, g = ftcjax.Scenario.case2(), ftcjax.Gains.paper()
    jax.make_jaxpr(lambda gg, s: closed_loop.rollout_impl(cfg, gg, s))(g, sc)
    assert len(calls) == 4
    monkeypatch.undo()
    # step_record is the record closed_loop_step returns, at a carry 20 steps into Case 2. Two
    # programs: XLA may contract a multiply and an add into one fused multiply-add in one and not
    # in the other, an ulp each, so the commands agree to 1e-13 relative, not bit for bit; the
    # state, time and flags are copied from the carry and equal exactly.
    carry = closed_loop.initial_carry(cfg, g, sc)[0]
    step = jax.jit(lambda c, k: closed_loop.closed_loop_step(cfg, g, sc, c, k))
    for k in range(20):
        carry = step(carry, k)[0]
    want = step(carry, 20)[1]
    got = jax.jit(lambda c, k: closed_loop.step_record(cfg, g, sc, c, k))(carry, 20)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * (1 + float(jnp.max(jnp.abs(b)))))
    np.testing.assert_array_equal(got.state.pos_w, carry.plant.pos_w)
    assert float(got.t) == 20 * cfg.dt and not bool(got.diverged)
