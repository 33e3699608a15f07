"""Refusals instead of silent substitutions, finite logs for every accepted input, clean command-line
errors, and the initial-state gradients' agreement with finite differences on the smooth sign."""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
import ftcjax.sweep as sweep
import tuning
from experiments import paper, stability_map
from experiments.monte_carlo import main
from ftcjax import memory
from ftcjax.cli import scenario_from_arg
from ftcjax.sampling import ScenarioRanges, sample_scenarios
from ftcjax.simulate import validate_config
from tuning import gradcheck, tune
from tuning.objective import batch_loss

CFG = ftcjax.SimConfig(dt=2e-3, duration=0.5, log_every=25)


@pytest.mark.parametrize("bad, match", [
    (lambda sc: sc.replace(x0=sc.x0.replace(pos_w=jnp.asarray([jnp.nan, 0.0, 0.0]))), "x0.*finite"),
    (lambda sc: sc.replace(x0=sc.x0.replace(quat=jnp.asarray([1.0, 0.1, 0.0, 0.0]))), "unit quaternion"),
    (lambda sc: sc.replace(x0=sc.x0.replace(quat=jnp.zeros(4))), "unit quaternion"),
    (lambda sc: sc.replace(x0=sc.x0.replace(u_a=jnp.asarray([-0.1, 0.2, 0.2, 0.2]))), "u_a"),
    (lambda sc: sc.replace(ref=ftcjax.Reference.step((jnp.nan, 0.0, 0.0))), "Reference.*finite"),
])
def test_bad_scenarios_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        ftcjax.rollout(CFG, ftcjax.Gains.paper(), bad(ftcjax.Scenario.case1()))


@pytest.mark.parametrize("field, value", [("xi_t0", -0.01), ("xi_t0", 1e6), ("xi_M0", [0.01, jnp.nan, 0.01])])
def test_bad_initial_anti_windup_states_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        ftcjax.Gains.paper().replace(**{field: jnp.asarray(value)}).validate()


def test_accepted_extremes_give_finite_logs():
    """Inputs at the edge of what is accepted (a 1e8 m/s wind, 1 km from the reference, the
    largest xi(0)) never put NaN in a log: the samples are flagged diverged and frozen."""
    sc = ftcjax.Scenario.case1()
    cases = [sc.replace(dist=sc.dist.replace(wind_w=jnp.asarray([1e8, 0.0, 0.0]), t_wind=jnp.asarray(0.0))),
             sc.replace(x0=sc.x0.replace(pos_w=jnp.asarray([1e3, -1e3, 0.0])))]
    logs = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper().replace(xi_t0=jnp.asarray(1.0)), ftcjax.stack(cases))
    for leaf in jax.tree_util.tree_leaves(logs):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(logs.diverged))
    assert np.all(np.isfinite(np.asarray(ftcjax.metrics.rmse_norm(logs))))


def test_simconfig_takes_numpy_scalars():
    a = ftcjax.SimConfig(dt=np.float32(2e-3), duration=np.float64(0.5), log_every=np.int64(25))
    assert type(a.dt) is float and type(a.log_every) is int and a.dt == float(np.float32(2e-3))
    b = ftcjax.SimConfig(dt=float(np.float32(2e-3)), duration=0.5, log_every=25)
    assert a == b and hash(a) == hash(b)
    validate_config(a)


def test_messages_that_say_what_to_do():
    with pytest.raises(ValueError, match="at least one"):
        ftcjax.stack([])
    sc = ftcjax.stack([ftcjax.Scenario.case1()] * 2)
    with pytest.raises(ValueError, match="gains_batched=True needs one gain set per sample"):
        ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), sc, gains_batched=True)


@pytest.mark.parametrize("content, match", [
    ("[1, 2]", "JSON object"), ('{"gains": {"K_P": null}}', "number"), ('{"gains": {"K_P": "1"}}', "number"),
    ("{not json", "not valid JSON"), ('{"controller_gains": "Gains", "gains": {"K_P": 1.0}}', "missing"),
    ('{"controller_gains": "SE3Gains", "gains": {}}', "holds SE3Gains"),
])
def test_gains_files_are_refused_by_name(tmp_path, content, match):
    f = tmp_path / "g.json"
    f.write_text(content)
    with pytest.raises(ValueError, match=match) as e:
        ftcjax.Gains.from_json(f)
    assert str(f) in str(e.value) or match.startswith("holds")


def test_partial_gains_files_load_only_when_asked(tmp_path):
    f = tmp_path / "g.json"
    f.write_text(json.dumps({"controller_gains": "Gains", "gains": {"K_P": 2.0}}))
    g = ftcjax.Gains.from_json(f, partial=True)
    assert float(g.K_P) == 2.0 and float(g.K_V) == float(ftcjax.Gains.paper().K_V)


def _cli_error(main, argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err
    return err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, flag", [
    (["--dt", "-1"], "--dt"), (["--seed", "-1"], "--seed"), (["--n-turb", "-1"], "--n-turb"),
    (["--log-every", "0"], "--log-every"), (["--controllers", ","], "--controllers"),
    (["--controllers", "nope"], "--controllers"), (["--gains", "/nonexistent.json"], "--gains"),
    (["--scenario", "case9"], "--scenario"), (["--samples", "0"], "--samples"),
    (["--micro-batch", "-2"], "--micro-batch"), (["--micro-batch", "big"], "--micro-batch"),
])
def test_monte_carlo_cli_errors(tmp_path, capsys, argv, flag):
    line = _cli_error(main, argv + ["--out", str(tmp_path / "o")], capsys)
    assert flag in line, line


def test_cli_errors_of_every_command(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{")
    assert "--out" in _cli_error(paper.main, ["--out", str(f)], capsys)
    assert "--dt" in _cli_error(paper.main, ["--dt", "0"], capsys)
    assert "--gains" in _cli_error(paper.main, ["--gains", str(bad_json), "--out", str(tmp_path / "p")], capsys)
    assert "--gains" in _cli_error(
        stability_map.main, ["--gains", "proposed=/none.json", "--out", str(tmp_path / "s")], capsys
    )
    assert "--pairs" in _cli_error(stability_map.main, ["--pairs", "K_q", "--out", str(tmp_path / "s")], capsys)
    assert "--h" in _cli_error(gradcheck.main, ["--h", "0"], capsys)
    assert "lr" in _cli_error(tune.main, ["--lr", "-1", "--out", str(tmp_path / "t")], capsys)
    assert "--gains" in _cli_error(
        tune.main, ["--gains", str(tmp_path / "none.json"), "--out", str(tmp_path / "t")], capsys
    )


def test_initial_state_gradient_on_the_smooth_sign():
    """d loss / d x0. At the exact equilibrium (x0 on the reference, every error of the controller
    exactly 0) the loss is not differentiable in x0: each fractional power |e|^a sign e, a < 1, has
    an infinite derivative at e = 0 (finite differences there change with h; reverse mode returns
    the guarded powers' 0 derivative), and with the exact sign the chattering observers also make
    the reverse pass sensitive to round-off (docs/guide/reliability.md, "Numerics"). There the gradient is finite (the
    guarded powers' 0); away from it (0.3 m off in x, y, z) and on the smooth sign, reverse mode
    with remat (the tuner's configuration) matches central differences (h = 1e-6 m: truncation
    ~1e-12, round-off ~1e-10) to 1e-6 relative."""
    sc = ftcjax.Scenario.case1()
    sc = sc.replace(ref=ftcjax.Reference.step((0.0, 0.0, 0.0)), dist=ftcjax.DisturbanceParams.none())
    batch = ftcjax.stack([sc])

    def loss(p):
        cfg = ftcjax.SimConfig(dt=2e-3, duration=0.5, log_every=25, remat=True,
                               controller=ftcjax.paper_controller("proposed", sign_eps=0.05, aux_eps=0.01))
        b = batch.replace(x0=batch.x0.replace(pos_w=batch.x0.pos_w + p))
        return batch_loss(cfg, ftcjax.Gains.paper(), b)[0]

    grad, f = jax.jit(jax.grad(loss)), jax.jit(loss)
    assert np.all(np.isfinite(np.asarray(grad(jnp.zeros((1, 3))))))
    p0 = jnp.asarray([(0.3, -0.2, 0.1)])
    g0 = np.asarray(grad(p0))
    h = 1e-6
    for i in range(3):
        e = jnp.zeros((1, 3)).at[0, i].set(h)
        fd = (float(f(p0 + e)) - float(f(p0 - e))) / (2 * h)
        assert abs(g0[0, i] - fd) <= 1e-6 * max(abs(fd), 1e-3), (i, g0[0, i], fd)


def test_stack_is_one_host_stack_per_leaf():
    """``ftcjax.stack`` gives exactly what a leafwise ``jnp.stack`` gives (values, dtypes, shapes)
    on sampled scenarios with sensors and turbulence, and stacks 2,000 scenarios without tracing an
    n-operand concatenation (it used to grow superlinearly: 4,096 took 76-99 s; the time is a
    benchmark figure, not asserted here)."""
    b, _ = sample_scenarios(0, 6, ftcjax.Scenario.case2(), ScenarioRanges.sensing())
    items = [ftcjax.index(b, i) for i in range(6)]
    new = ftcjax.stack(items)
    old = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)
    for a, c in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(old), strict=True):
        assert a.dtype == c.dtype and a.shape == c.shape and np.array_equal(np.asarray(a), np.asarray(c))
    assert ftcjax.batch_size(ftcjax.stack([items[0]] * 2000)) == 2000


# --- a reference that turns NaN mid-flight ----------------------------------------------------

def _nan_after(p, t):
    """A hover point that turns NaN after p["t0"] s."""
    return jnp.where(t > p["t0"], jnp.nan, 1.0) * jnp.array([1.0, 0.0, -1.0])


def test_a_nan_reference_flags_the_sample_everywhere():
    """A user reference that turns NaN at 0.3 s: the sample is flagged diverged and invalid (the
    reason), its log stays finite (so RMSE is a number), in rollout, rollout_batch (beside a
    healthy sample, which is untouched), a sweep (counted, left out of the statistics) and the
    tuner's loss (a crash, finite loss). The paper's law maps NaN inputs to finite commands, so
    without the input check it would fly on and report NaN as a result."""
    base = ftcjax.Scenario.case2()
    bad = base.replace(ref=ftcjax.Reference.from_fn(_nan_after, {"t0": 0.3}))
    good = base.replace(ref=ftcjax.Reference.from_fn(_nan_after, {"t0": 1e9}))
    cfg = ftcjax.SimConfig(dt=2e-3, duration=0.6, log_every=25)
    log = ftcjax.rollout(cfg, ftcjax.Gains.paper(), bad)
    assert bool(log.diverged) and bool(log.invalid)
    assert np.isfinite(float(ftcjax.metrics.rmse_norm(log)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(log.replace(ctrl={})))
    # rollout_batch, the sweep and the tuner's loss below all run the same compiled batch program
    # (2 samples, one vmap, sharded): one compilation for the three.
    logs = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), ftcjax.stack([bad, good]), micro_batch=0)
    assert np.asarray(logs.diverged).tolist() == [True, False] and np.asarray(logs.invalid).tolist() == [True, False]
    # a sweep whose base scenario has this reference: every sample flagged, counted by reason
    res = sweep.run_sweep(cfg, ftcjax.Gains.paper(), 2, seed=0, base=bad, chunk=2, micro_batch=0)
    st = sweep.statistics(res)
    assert st["n_diverged"] == 2 and st["n_invalid_input"] == 2 and st["rmse"] is None
    # the tuner's loss: a crash (finite penalty), not NaN
    loss, aux = tuning.objective.batch_loss(cfg, ftcjax.Gains.paper(), ftcjax.stack([bad, good]))
    assert np.isfinite(float(loss)) and int(aux["n_diverged"]) == 1


# --- the log's memory, checked before allocating -----------------------------------------------

def test_log_memory_estimate_is_exact_and_a_log_too_large_is_refused(monkeypatch):
    """log_bytes_per_sample equals the bytes of the Log rollout_batch returns (per sample); with
    the available memory patched down, rollout_batch refuses before allocating, naming the
    estimate and what to change, and a sweep refuses the same way."""
    scs = ftcjax.stack([ftcjax.Scenario.case2()] * 3)
    cfg = ftcjax.SimConfig(dt=2e-3, duration=0.2, log_every=5)
    log = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), scs, micro_batch=0, shard=False)
    actual = sum(x.nbytes for x in jax.tree_util.tree_leaves(log))
    assert memory.log_bytes_per_sample(cfg, ftcjax.Gains.paper(), scs) * 3 == actual
    monkeypatch.setattr(memory, "available_bytes", lambda device=None: 10 * actual)
    with pytest.raises(memory.LogMemoryError, match=r"raise log_every \(now 5\), shorten duration"):
        ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), ftcjax.stack([ftcjax.Scenario.case2()] * 64),
                             micro_batch=0, shard=False)
    with pytest.raises(memory.LogMemoryError, match="GB"):
        sweep.run_sweep(cfg, ftcjax.Gains.paper(), 64, seed=0, chunk=64, micro_batch=0)
    ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), scs, micro_batch=0, shard=False)   # 3 samples still fit


def test_waypoint_files_and_sensor_delays_refused_by_name(tmp_path, capsys):
    """Waypoint files: string times, unknown keys, missing points, a top-level list, a ragged row
    and a point count unlike the time count are each refused in one line saying what the file
    must hold (the row named); SensorParams refuses a fractional or
    negative delay by name instead of truncating it."""

    p = argparse.ArgumentParser(prog="t")
    cases = [({"times": ["0", 1], "points": [[0, 0, 0], [1, 0, 0]]}, "times must be a list of numbers"),
             ({"times": [0, 1], "points": [[0, 0, 0], [1, 0, 0]], "speed": 2}, "unknown speed"),
             ({"times": [0, 1]}, "missing points"),
             ([[0, 0, 0]], "got a JSON list"),
             ({"times": [0, 1, 2], "points": [[0, 0, 0], [1, 0], [2, 0, 0]]}, "points[1] must be a row of 3 numbers"),
             ({"times": [0, 1, 2], "points": [[0, 0, 0], [1, 0, 0]]}, "3 times but 2 points")]
    for i, (content, want) in enumerate(cases):
        f = tmp_path / f"w{i}.json"
        f.write_text(json.dumps(content))
        with pytest.raises(SystemExit):
            scenario_from_arg(p, str(f), jnp.float64)
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert want in err and str(f) in err, err
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps({"times": [0, 2], "points": [[0, 0, 0], [1, 0, -1]]}))
    assert scenario_from_arg(p, str(ok), jnp.float64).ref.kind == "fn"
    for bad in (2.7, -1, True):
        with pytest.raises(ValueError, match="delay must be a whole number of steps >= 0"):
            ftcjax.SensorParams.make(delay=bad)
    assert int(ftcjax.SensorParams.make(delay=2.0).buffer) == 2
