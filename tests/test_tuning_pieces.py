"""The tuner's pieces: a crash raises the objective, the projection wrapper keeps any optax
optimizer inside the constraint, every estimator takes the one update path (a non-finite estimate
leaves both states unchanged), an infeasible start is restored (or refused in one line), and the
gradient check separates a wrong gradient from a rough loss."""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import ftcjax
import tuning
from examples.pd_controller import PDGains
from ftcjax.controllers.open_loop import open_loop_init
from ftcjax.soa import soa_vmap
from tests.test_tuning import _nan_grad_step, _OneGain
from tuning import gradcheck
from tuning.gradcheck import direction_row

jax.config.update("jax_enable_x64", True)

PD_SIM = ftcjax.SimConfig(dt=2.5e-3, duration=0.25, log_every=10, diverge_pos_error=3.0)


@functools.partial(jax.jit, static_argnums=0)
def _reverse_costs(tuner, gains, theta, batch):
    """Per-sample costs and reverse-mode gradients (tuning.sample_costs), one compiled program per
    tuner and batch shape that every test here shares (a lambda closing over its batch is one
    program per test)."""
    return tuning.sample_costs(tuner, gains, theta, batch, "reverse")


def _pd_batch():
    """Two Case 1 hover scenarios: one starts on the reference, one 5 m off it (beyond the 3 m
    divergence threshold of PD_SIM, so it crashes at the first step)."""
    sc = ftcjax.Scenario.case1().replace(ref=ftcjax.Reference.step((0.0, 0.0, -1.0)),
                                         dist=ftcjax.DisturbanceParams.none())
    sc = sc.replace(x0=sc.x0.replace(pos_w=jnp.asarray([0.0, 0.0, -1.0])))
    far = sc.replace(x0=sc.x0.replace(pos_w=jnp.asarray([5.0, 0.0, -1.0])))
    return ftcjax.stack([sc, far])


def test_a_crash_raises_the_objective_above_any_flight():
    """The 5 m start crashes; its cost is D^2 T + its own frozen cost (exactly, to round-off),
    larger than the surviving flight's; it keeps its weight in the mean (the loss is the mean over
    both, not the survivor's alone); its per-sample gradient is exactly zero and finite, the
    survivor's is not zero."""
    tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None)
    g = PDGains.default(jnp.float64)
    batch = _pd_batch()
    theta = tuning.parametrization(tuner, g).to_theta(g)
    sc, G = _reverse_costs(tuner, g, theta, batch)
    crashed, J, G = np.asarray(sc.crashed), np.asarray(sc.J), np.asarray(G)
    assert crashed.tolist() == [False, True]
    D2T = PD_SIM.diverge_pos_error ** 2 * PD_SIM.duration
    assert tuning.crash_cost(PD_SIM) == D2T
    log = ftcjax.rollout_batch(PD_SIM.replace(controller="pd_example"), g, batch)
    raw, _ = tuning.per_sample_cost(log, batch, PD_SIM, tuning.Objective(crash_weight=1.0))
    assert J[1] >= D2T and J[1] > J[0] and np.isclose(J[1] - D2T, float(raw.J[1]) - D2T, rtol=1e-12)
    assert np.isclose(float(tuning.Objective().aggregate(sc.J)), J.mean(), rtol=1e-14)
    assert float(tuning.Objective().aggregate(sc.J)) > D2T / 2       # a crash of 2 flights costs >= D^2 T / 2
    assert np.all(G[1] == 0) and np.all(np.isfinite(G)) and np.linalg.norm(G[0]) > 0
    # CVaR: the crashed flight is the tail
    w = np.asarray(tuning.Objective(cvar=0.5).weights(sc.J))
    assert w.tolist() == [0.0, 1.0]
    with pytest.raises(ValueError, match="crash_weight"):
        tuning.Objective(crash_weight=0.5)


def test_the_gradient_group_keeps_a_block_of_residuals_small():
    """``gradient_group``: the whole batch when its block of residuals is within the budget, else
    the largest divisor in (g_max / 2, g_max], else (no such divisor) the whole batch."""
    g = tuning.costs.gradient_group
    assert g(32, 100, 8) == 32 and g(256, 100, 8) == 256
    assert g(512, 100, 8) == 256 and g(512, 100, 4) == 512 and g(4096, 100, 8) == 256
    assert g(500, 100, 8) == 250 and g(1000, 50, 8) == 500
    assert g(509, 100, 8) == 509                                    # a prime: no group divides it


def test_the_gradient_in_groups_is_the_gradient_of_one_vmap(monkeypatch):
    """With a budget of one sample per group, the per-sample costs and gradients (``lax.map`` over
    groups of 1) equal the one-vmap program's. Tolerance 1e-12 relative: a group of another size
    is vectorised differently by XLA, so only the last bits may move (0.25 s of a PD hover, no
    sliding-mode term to amplify them); the crashed flight's gradient stays exactly 0."""
    tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None)
    g = PDGains.default(jnp.float64)
    batch = _pd_batch()
    theta = tuning.parametrization(tuner, g).to_theta(g)
    sc0, G0 = _reverse_costs(tuner, g, theta, batch)
    monkeypatch.setattr(tuning.costs, "GROUP_RESIDUAL_BYTES", PD_SIM.log_every * 8)
    assert tuning.costs.gradient_group(2, PD_SIM.log_every, 8) == 1
    sc1, G1 = jax.jit(lambda th, b: tuning.sample_costs(tuner, g, th, b, "reverse"))(theta, batch)
    np.testing.assert_array_equal(sc1.crashed, sc0.crashed)
    np.testing.assert_allclose(sc1.J, sc0.J, rtol=1e-12)
    np.testing.assert_allclose(G1, G0, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(G0))))
    assert np.all(np.asarray(G1[1]) == 0) and np.linalg.norm(G1[0]) > 0


def test_a_large_group_takes_the_gradient_by_the_fused_engine(monkeypatch):
    """``gradient_engine``: groups from FUSED_GRADIENT_MIN_GROUP rows are vectorised by the fused
    engine, smaller ones by vmap. With the threshold lowered to 2 rows the PD batch's costs and
    gradients come from the fused program and equal the vmapped ones: J to 1e-12 relative and G to
    1e-12 of its largest entry (the two programs round differently in the last bits; a 0.25 s hover
    with no sliding-mode term to amplify them); the crashed flight's gradient stays exactly 0."""
    assert tuning.costs.gradient_engine(tuning.costs.FUSED_GRADIENT_MIN_GROUP) is soa_vmap
    assert tuning.costs.gradient_engine(tuning.costs.FUSED_GRADIENT_MIN_GROUP - 1) is jax.vmap
    tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None)
    g = PDGains.default(jnp.float64)
    batch = _pd_batch()
    theta = tuning.parametrization(tuner, g).to_theta(g)
    sc0, G0 = _reverse_costs(tuner, g, theta, batch)
    calls = []
    real = tuning.costs.soa_vmap
    monkeypatch.setattr(tuning.costs, "FUSED_GRADIENT_MIN_GROUP", 2)
    monkeypatch.setattr(tuning.costs, "soa_vmap", lambda *a, **k: calls.append(1) or real(*a, **k))
    sc1, G1 = jax.jit(lambda th, b: tuning.sample_costs(tuner, g, th, b, "reverse"))(theta, batch)
    assert calls                                       # the fused engine built this program
    np.testing.assert_array_equal(sc1.crashed, sc0.crashed)
    np.testing.assert_allclose(sc1.J, sc0.J, rtol=1e-12)
    np.testing.assert_allclose(G1, G0, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(G0))))
    assert np.all(np.asarray(G1[1]) == 0) and np.linalg.norm(G1[0]) > 0


def test_the_near_crash_term_adds_its_bounded_soft_maximum_and_a_gradient():
    """Objective(w_near > 0): J grows by exactly w_near x T x near_crash (ftcjax.metrics) of each
    flight: 0 for the flight that starts on its reference, positive but at most 3 T for the one
    that starts 2.5 m off with the term starting at 1 m (it stays below the 3 m crash threshold);
    with the term off the parts hold no "near" and J is unchanged. Its gradient moves the gains:
    the per-sample gradient of the off-reference flight differs from the one without the term."""
    g = PDGains.default(jnp.float64)
    sc = _pd_batch()
    one = ftcjax.scenarios.index(sc, 0)
    batch = ftcjax.stack([one, one.replace(x0=one.x0.replace(pos_w=jnp.asarray([2.5, 0.0, -1.0])))])
    on = tuning.Objective(w_near=2.0, near_error=1.0)
    log = ftcjax.rollout_batch(PD_SIM.replace(controller="pd_example"), g, batch)
    off_sc, off_parts = tuning.per_sample_cost(log, batch, PD_SIM, tuning.Objective())
    on_sc, on_parts = tuning.per_sample_cost(log, batch, PD_SIM, on)
    span = log.t.shape[-1] * PD_SIM.dt * PD_SIM.log_every
    near = np.asarray(ftcjax.metrics.near_crash(log, 1.0)) * span
    assert "near" not in off_parts and not np.asarray(on_sc.crashed).any()
    np.testing.assert_allclose(np.asarray(on_parts["near"]), near, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(on_sc.J) - np.asarray(off_sc.J), 2.0 * near, rtol=1e-12, atol=1e-15)
    assert near[0] == 0.0 and 0.0 < near[1] <= 3 * span
    grads = []
    for obj in (tuning.Objective(), on):
        tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None, objective=obj)
        theta = tuning.parametrization(tuner, g).to_theta(g)
        grads.append(np.asarray(_reverse_costs(tuner, g, theta, batch)[1]))
    assert np.all(np.isfinite(grads[1])) and not np.allclose(grads[0][1], grads[1][1])
    np.testing.assert_array_equal(grads[0][0], grads[1][0])          # on its reference: the term is 0
    with pytest.raises(ValueError, match="near_tilt"):
        tuning.Objective(near_tilt=180)


def _disk(theta):
    """1 - ||theta - c||^2 / r^2 >= 0: a disk of radius 1 around c = (2, 0) (relative margin)."""
    return jnp.stack([1.0 - jnp.sum((theta - jnp.asarray([2.0, 0.0])) ** 2)])


@pytest.mark.parametrize("make", [lambda: optax.sgd(0.5), lambda: optax.adam(0.3), lambda: optax.lion(0.3),
                                  lambda: optax.chain(optax.clip_by_global_norm(1.0), optax.adabelief(0.4))],
                         ids=["sgd", "adam", "lion", "clip+adabelief"])
def test_projected_keeps_any_optimizer_inside_the_disk(make):
    """Descending f(theta) = theta_0 (pulls to theta_0 -> -inf, out of the disk): every iterate of
    every optimizer keeps the constraint >= floor, and the iterates reach the boundary point
    (1, 0) where the projected gradient vanishes (the analytic constrained minimum; 1e-3 is the
    projection's BUFFER in the margin, ~5e-4 in theta)."""
    floor = 0.0
    opt = tuning.projected(make(), _disk, floor=floor)
    theta = jnp.asarray([2.0, 0.5])
    state = opt.init(theta)
    upd = jax.jit(opt.update)
    for _ in range(60):
        u, state = upd(jnp.asarray([1.0, 0.0]), state, theta)
        theta = optax.apply_updates(theta, u)
        assert float(_disk(theta)[0]) >= floor - 1e-12
    assert int(state.refused) == 0
    np.testing.assert_allclose(np.asarray(theta), [1.0, 0.0], atol=0.05)


def test_restore_refuses_in_one_line():
    """A constraint no point satisfies (the disk's margin minus 2, at most -1): RestoreError, one
    line naming what to change; a start inside is returned unchanged, one outside is projected."""
    with pytest.raises(tuning.RestoreError) as e:
        tuning.restore(lambda th: _disk(th) - 2.0, jnp.asarray([0.0, 0.0]), 0.0, iters=20)
    assert "\n" not in str(e.value) and "margin floor" in str(e.value)
    x, sm, how = tuning.restore(_disk, jnp.asarray([2.0, 0.5]), 0.0)
    assert how == "unchanged" and np.array_equal(np.asarray(x), [2.0, 0.5])
    x, sm, how = tuning.restore(_disk, jnp.asarray([4.0, 0.0]), 0.0)
    assert how == "projected" and sm >= 0 and abs(float(x[0]) - 3.0) < 1e-3


class _BrokenES(tuning.Antithetic):
    """ES whose estimate is unusable (a stand-in for every candidate failing)."""

    def __call__(self, *a, **k):
        return super().__call__(*a, **k)._replace(finite=jnp.asarray(False))


@pytest.mark.parametrize("estimator", [_BrokenES(2, 0.1)], ids=["es"])
def test_a_nonfinite_estimate_leaves_both_states_unchanged(estimator):
    """The one update path: for an unusable ES estimate (as for a non-finite reverse-mode gradient,
    test_tuning.test_nonfinite_gradients_are_skipped_counted_and_stop_the_run), theta and the
    projected optimizer's whole state are bitwise unchanged, the step is counted as non-finite,
    not as refused."""
    name = "nan_grad_pieces"
    ftcjax.register_controller(ftcjax.ControllerSpec(name, open_loop_init, _nan_grad_step, _OneGain, tunable=("k",)))
    try:
        ctrl = name if isinstance(estimator, tuning.PerSample) else "pd_example"
        g = _OneGain.default(jnp.float64) if ctrl == name else PDGains.default(jnp.float64)
        tuner = tuning.Tuner(controller=ctrl, sim=PD_SIM.replace(diverge_pos_error=100.0), estimator=estimator,
                             optimizer=optax.adam(0.1))
        batch = _pd_batch()
        st = tuning.init(tuner, g, batch)
        new, info = tuning.step(st, batch)
        assert not bool(info.finite) and int(new.nonfinite) == 1 and not bool(info.refused)
        assert np.array_equal(np.asarray(new.theta), np.asarray(st.theta))
        for a, b in zip(jax.tree_util.tree_leaves(new.opt), jax.tree_util.tree_leaves(st.opt), strict=True):
            assert np.array_equal(np.asarray(a), np.asarray(b))
    finally:
        ftcjax.unregister_controller(name)


def test_gradcheck_verdicts():
    """The verdict separates the three cases on known numbers."""
    fd_flat = {1e-4: 1.0, 1e-5: 1.0 + 1e-7, 1e-6: 1.0 - 1e-7}
    fd_rough = {1e-4: 1.01, 1e-5: 0.99, 1e-6: 1.003}
    assert direction_row(0, 1.0, 1.0 + 1e-9, fd_flat, (), 1e-4, 1e-6)["verdict"] == "exact"
    r = direction_row(0, 1.0, 1.0 + 1e-9, fd_rough, (), 1e-4, 1e-6)
    assert r["passed"] and r["rough"] and r["verdict"].startswith("rough loss")
    r = direction_row(0, 1.0, 1.0 + 1e-3, fd_flat, (), 1e-4, 1e-6)
    assert not r["passed"] and r["verdict"].startswith("wrong gradient")
    assert not direction_row(0, 1.1, 1.1, fd_flat, (), 1e-4, 1e-6)["passed"]
    # seed 9137's direction 5: differences spread 1.1e-3, reverse 2.9e-4 from their median: passes
    r = direction_row(5, -4.49472663e-01, -4.49472622e-01,
                      {1e-4: -4.49367618e-01, 1e-5: -4.49343008e-01, 1e-6: -4.48890841e-01}, (), 1e-4, 1e-6)
    assert r["passed"] and r["rough"] and r["fd_distance"] < r["fd_spread"]
    # the same direction measured on later code: the central differences agree with each other to
    # 4.8e-5 and lie 2.6e-4 from the gradient, while the one-sided ones at h = 1e-6 bracket it
    # (the loss is rough at that scale): rough, not farther than the spread
    fd_later = {1e-4: -4.49365766e-01, 1e-5: -4.49357178e-01, 1e-6: -4.49344071e-01}
    r = direction_row(5, -4.49472655e-01, -4.49472644e-01, fd_later, (-4.49643889e-01, -4.49044254e-01), 1e-4, 1e-6)
    assert r["passed"] and r["rough"] and r["one_sided"] == [-4.49643889e-01, -4.49044254e-01]
    assert not direction_row(5, -4.49472655e-01, -4.49472644e-01, fd_later, (), 1e-4, 1e-6)["passed"]
    # one-sided differences that agree with the central ones leave a smooth direction exact
    assert direction_row(0, 1.0, 1.0, fd_flat, (1.0 + 2e-7, 1.0 - 2e-7), 1e-4, 1e-6)["verdict"] == "exact"


def test_gradcheck_records_forward_mode(tmp_path):
    """The command on the example PD controller (cheap to compile; the paper law's gradient is
    checked in test_tuning): 0.5 s, 2 samples, 2 directions, float64: reverse equals forward mode to
    1e-6 (both exact up to round-off) and the JSON has the forward values."""
    rc = gradcheck.main(["--horizon", "0.5", "--dt", "2.5e-3", "--log-every", "20", "--samples", "2",
                         "--directions", "2", "--h", "1e-5,1e-6", "--seed", "3", "--controller", "pd_example",
                         "--out", str(tmp_path)])
    out = json.load(open(tmp_path / "gradcheck.json"))
    assert rc == 0 and out["passed"]
    assert all("forward" in r and r["forward_rel_error"] <= 1e-6 for r in out["directions"])
    assert "worst_forward_rel_error" in out


# --- user-written pieces through Tuner ---------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _BandObjective:
    """A user's objective: the squared excursion of the position error above a band,
    J = int relu(||P - P_d|| - band)^2 dt, crashes penalised as the built-in objective does."""

    band: float = 0.1

    def costs(self, log, scenarios, cfg):
        e = jnp.linalg.norm(log.state.pos_w - log.ref_pos, axis=-1)
        raw = jnp.sum(jnp.maximum(e - self.band, 0.0) ** 2, -1) * cfg.dt * cfg.log_every
        return tuning.crash_penalized(raw, log, cfg), {}

    def weights(self, J):
        return jnp.full_like(J, 1.0 / J.shape[0])

    def aggregate(self, J):
        return jnp.mean(J)


@dataclasses.dataclass(frozen=True)
class _CentralDifferences:
    """A user's estimator: central differences of the batch loss along each theta axis."""

    h: float = 1e-5
    remat: bool = False

    def __call__(self, costs, theta, batch, key, objective, constraint=None):
        n = theta.shape[0]
        E = self.h * jnp.eye(n, dtype=theta.dtype)
        cands = jnp.concatenate([E, -E]) + theta[None, :]
        losses = jax.lax.map(lambda th: objective.aggregate(costs(th, batch, None).J), cands)
        grad = (losses[:n] - losses[n:]) / (2 * self.h)
        here = costs(theta, batch, None)
        loss = objective.aggregate(here.J)
        z = jnp.asarray(0, jnp.int32)
        return tuning.Estimate(loss=loss, grad=grad, grad_norm=jnp.linalg.norm(grad),
                               finite=jnp.all(jnp.isfinite(grad)) & jnp.isfinite(loss),
                               n_crashed=jnp.sum(here.crashed), rmse=jnp.mean(here.rmse), clipped=z,
                               evals=jnp.asarray(2 * n + 1, jnp.int32))


def test_a_user_objective_and_a_user_estimator_run_through_the_tuner():
    """Any object with the protocol's methods is accepted (tuning.ObjectiveLike, EstimatorLike):
    a band objective and a central-difference estimator run init and two steps of a PD tuner.
    The step's loss is the user's objective recomputed from an independent rollout (1e-12: the
    same arithmetic in another compiled program); the central differences (h = 1e-5: truncation
    ~h^2 |L'''| and round-off ~1e-16 |L| / h, both far below 1e-5 relative) agree with the forward-
    mode derivative of the same objective; the accepted steps do not raise the loss by more than the
    descent check's tolerance. An object without the methods is refused naming the protocol."""
    sc = _pd_batch()
    sc = ftcjax.stack([ftcjax.index(sc, 0).replace(x0=ftcjax.index(sc, 0).x0.replace(
        pos_w=jnp.asarray([0.5, 0.0, -1.0])))])
    obj = _BandObjective()
    tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None, objective=obj,
                         estimator=_CentralDifferences(), optimizer=optax.sgd(0.02))
    g = PDGains.default(jnp.float64)
    st = tuning.init(tuner, g, sc)
    log = ftcjax.rollout_batch(PD_SIM.replace(controller="pd_example"), g, sc)
    direct = float(obj.aggregate(obj.costs(log, sc, PD_SIM)[0].J))
    assert direct > 0
    new, info = tuning.step(st, sc)
    assert np.isclose(float(info.loss), direct, rtol=1e-12, atol=0), (float(info.loss), direct)
    theta = tuning.parametrization(tuner, g).to_theta(g)
    est = _CentralDifferences()(lambda th, b, m=None: tuning.sample_costs(tuner, g, th, b, m), theta, sc,
                                None, obj)
    exact = jax.jit(jax.jacfwd(lambda th: obj.aggregate(tuning.sample_costs(tuner, g, th, sc).J)))(theta)
    np.testing.assert_allclose(np.asarray(est.grad), np.asarray(exact), rtol=1e-5, atol=1e-12)
    new2, info2 = tuning.step(new, sc)
    for i in (info, info2):
        assert bool(i.finite) and (bool(i.rejected) or float(i.new_loss) <= float(i.loss) * (1 + 5e-3))
    with pytest.raises(TypeError, match="ObjectiveLike"):
        tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None, objective=object())
    with pytest.raises(TypeError, match="EstimatorLike"):
        tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None, estimator=lambda *a: None)


def test_a_mixture_is_the_weighted_sum_of_its_families():
    """tuning.Mixture of two families of different sizes (2 and 3 flights, different references)
    with weights 1 and 3: the training loss is 1/4 of the first family's plus 3/4 of the second's,
    and the per-sample gradients, weighted as the objective weights them, give the same mixture
    of the families' gradients (float64: 1e-12, the round-off of the sums). Bad weights and names
    are refused by name."""
    g = PDGains.default(jnp.float64)
    a = _pd_batch()
    one = ftcjax.scenarios.index(a, 0)
    b = ftcjax.stack([one.replace(ref=ftcjax.Reference.step((0.5 * k, 0.0, -1.0))) for k in range(3)])
    tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None)
    theta = tuning.parametrization(tuner, g).to_theta(g)
    mix = tuning.Mixture([a, b], weights=(1.0, 3.0), names=("hover", "steps"))
    assert mix.weights == (0.25, 0.75) and mix.scales() == (0.25 * 5 / 2, 0.75 * 5 / 3)
    loss = functools.partial(tuning.train_loss, tuner, g)       # the program init and the descent check run
    la, lb, lm = float(loss(theta, a)), float(loss(theta, b)), float(loss(theta, mix))
    np.testing.assert_allclose(lm, 0.25 * la + 0.75 * lb, rtol=1e-12)
    (sa, Ga), (sb, Gb), (sm, Gm) = (_reverse_costs(tuner, g, theta, bt) for bt in (a, b, mix))
    w = np.asarray(tuner.objective.weights(sm.J))
    np.testing.assert_allclose(w @ np.asarray(Gm), 0.25 * np.asarray(Ga).mean(0) + 0.75 * np.asarray(Gb).mean(0),
                               rtol=1e-12, atol=1e-14)
    assert np.asarray(sm.crashed).tolist() == np.asarray(sa.crashed).tolist() + np.asarray(sb.crashed).tolist()
    for kw, match in ((dict(weights=(1.0,)), "one weight and one name"), (dict(weights=(1.0, -1.0)), "> 0"),
                      (dict(names=("x", "x")), "distinct")):
        with pytest.raises(ValueError, match=match):
            tuning.Mixture([a, b], **kw)


TWO_DEVICE_FUSED_SCRIPT = r"""
import json, os, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
sys.path.insert(0, os.getcwd())
import ftcjax, tuning, tuning.costs
from examples.pd_controller import PDGains
from tests.test_tuning_pieces import PD_SIM, _pd_batch
assert jax.device_count() == 2, jax.devices()
tuner = tuning.Tuner(controller="pd_example", sim=PD_SIM, constraint=None)
g = PDGains.default(jnp.float64)
batch = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x]), _pd_batch())   # 4 flights, 2 per device
theta = tuning.parametrization(tuner, g).to_theta(g)
# The tuner's own placement: gains and theta replicated over the sample mesh (values from outside
# the shard_map then carry that mesh's sharding into it).
g, theta = jax.device_put((g, theta), jax.sharding.NamedSharding(ftcjax.sample_mesh(), jax.sharding.PartitionSpec()))
run = lambda: jax.jit(lambda th, b: tuning.sample_costs(tuner, g, th, b, "reverse"))(theta, batch)
sc0, G0 = run()                                   # groups of 2 rows: vmap, JAX's reverse mode
tuning.costs.FUSED_GRADIENT_MIN_GROUP = 2         # now the fused engine and its explicit pullback
sc1, G1 = run()
J0, J1, G0, G1 = (np.asarray(x) for x in (sc0.J, sc1.J, G0, G1))
print(json.dumps({"dJ": float(np.max(np.abs(J1 - J0) / np.abs(J0))), "dG": float(np.max(np.abs(G1 - G0))),
                  "G": float(np.max(np.abs(G0))), "crashed": np.asarray(sc1.crashed).tolist()}))
"""


def test_the_fused_pullback_under_shard_map_on_two_devices_equals_the_vmapped_gradient():
    """The tuner's gradient split over two host devices (``shard_map``), with the groups on each
    device by the fused engine (its explicit pullback, ``ftcjax.remat``), equals the vmapped
    gradient of JAX's reverse mode: J to 1e-12, G to 1e-12 of its largest entry (the two programs
    round differently in the last bits; a 0.25 s hover without a sliding-mode term)."""
    from conftest import run_on_two_devices  # noqa: PLC0415  (the script imports this module)
    res = run_on_two_devices(TWO_DEVICE_FUSED_SCRIPT)
    assert res["dJ"] < 1e-12 and res["dG"] <= 1e-12 * res["G"] and res["G"] > 0, res
    assert res["crashed"] == [False, True, False, True], res
