"""The gain tuner: exact gradients of the surrogate loss against finite differences at 5 s, the
projection onto the stability constraint (reaches the boundary, satisfies the optimality
condition), short Adam and ES runs that keep every iterate feasible and resume bitwise, non-finite
gradients refused loudly, and the command line's refusals."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
import tuning
from ftcjax.controllers.open_loop import open_loop_init
from ftcjax.params import GainsJSON
from ftcjax.sampling import sample_scenarios
from ftcjax.types import pytree
from tuning import core
from tuning.checkpoint import write_settings
from tuning.parametrize import GROUPS, PAPER_TUNED, Parametrization
from tuning.settings import TuneSettings
from tuning.tune import Run, main, summary_line

TINY = TuneSettings(samples=2, val_samples=2, iters=4, duration=0.5, dt=2.5e-3, val_dt=2.5e-3, log_every=10,
                    val_every=1, ckpt_every=1, lr=0.05)


def test_parametrization_roundtrip_and_constraints():
    par = Parametrization(ftcjax.Gains.paper(), PAPER_TUNED)
    th = par.to_theta(ftcjax.Gains.paper())
    g = par.to_gains(th)
    for n in PAPER_TUNED:
        assert np.isclose(float(getattr(g, n)), float(getattr(ftcjax.Gains.paper(), n)), rtol=1e-12)
    g = par.to_gains(jnp.full_like(th, -50.0))          # any theta: admissible gains
    assert 2 / 3 < float(g.alpha1) < 1 and all(float(getattr(g, n)) > 0 for n in PAPER_TUNED if n != "alpha1")
    assert set(sum(GROUPS.values(), ())) == set(PAPER_TUNED)
    with pytest.raises(ValueError, match="not fields"):
        Parametrization(ftcjax.Gains.paper(), ("K_X",))


def test_gradient_matches_finite_differences_at_5s():
    """Reverse mode through 2,000 steps (5 s of Case 2 sampled scenarios, dt 2.5 ms, remat, no
    cotangent clip) on the smooth surrogate (sign_eps 0.05, aux_eps 0.01) against central
    differences in 3 random directions at gains 30 % off the paper's (float64). h = 1e-5 in theta:
    truncation ~h^2 |L'''| ~ 1e-10 and round-off ~1e-16 |L| / h ~ 1e-11, far below the 1e-4
    relative tolerance (tuning.gradcheck shows the same at 20 s)."""
    s = TuneSettings(samples=2, duration=5.0, dt=2.5e-3, log_every=50).tuner()
    g0 = ftcjax.Gains.paper()
    par = core.parametrization(s, g0)
    rng = np.random.default_rng(1)
    th = par.to_theta(g0) + jnp.asarray(0.3 * rng.uniform(-1, 1, len(par.names)))
    scs, _ = sample_scenarios(0, 2, ftcjax.Scenario.case2())
    f = core.loss_fn(s, g0)
    v, g = jax.jit(jax.value_and_grad(lambda t: f(t, scs)[0]))(th)
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    fj = jax.jit(lambda t: f(t, scs)[0])
    h = 1e-5
    for _ in range(3):
        d = rng.standard_normal(len(par.names))
        d /= np.linalg.norm(d)
        fd = (float(fj(th + h * d)) - float(fj(th - h * d))) / (2 * h)
        assert abs(g @ d - fd) <= 1e-4 * abs(fd), (g @ d, fd)


def test_projection_reaches_the_boundary_and_is_optimal():
    """From a candidate that breaks the inner loop (K_q x 3), the projection lands on the boundary
    (smallest constraint = floor + the 1e-3 buffer, to 1e-6) and satisfies the optimality condition
    of the projection: theta* - theta_c is a non-negative combination of the gradients of the
    active constraints (least-squares residual below 1e-6 of the step)."""
    s = TuneSettings(bounds="near_hover")
    g0 = ftcjax.Gains.paper()
    par = core.parametrization(s.tuner(), g0)
    cons = tuning.stability_constraint(s.tuner(), g0)
    th_c = par.to_theta(g0).at[par.names.index("K_q")].add(np.log(3.0))
    assert float(jnp.min(cons(th_c))) < 0
    x, c, k = jax.jit(lambda t: tuning.project(cons, t, s.margin_floor, s.projection_iters))(th_c)
    c = np.asarray(c)
    assert int(k) >= 1 and abs(c.min() - (s.margin_floor + 1e-3)) < 1e-6, c
    J = np.asarray(jax.jacrev(cons)(x))
    active = np.abs(c - c.min()) < 1e-4
    step = np.asarray(x - th_c)
    mu, *_ = np.linalg.lstsq(J[active].T, step, rcond=None)
    assert np.all(mu >= 0) and np.linalg.norm(J[active].T @ mu - step) < 1e-6 * np.linalg.norm(step)


@pytest.fixture(scope="module")
def adam_runs(tmp_path_factory):
    """A 4-step Adam run, and the same run stopped after 2 steps and resumed."""
    full = Run(TINY, str(tmp_path_factory.mktemp("full")), progress=False)
    g, hist, st = full.run()
    part = Run(TINY.replace(iters=2), str(tmp_path_factory.mktemp("part")), progress=False)
    part.run()
    resumed = Run(TINY, part.out, progress=False)
    g2, hist2, st2 = resumed.run(resume=True)
    return full, hist, st, hist2, st2


@pytest.mark.xdist_group("adam_runs")  # one worker builds the module fixture
def test_short_adam_run_keeps_every_iterate_feasible(adam_runs):
    full, hist, st, _, _ = adam_runs
    tune = [h for h in hist if h["phase"] == "tune"]
    assert [h["phase"] for h in hist][:2] == ["initial", "start"] and len(tune) == 4
    assert all(h["smallest"] >= TINY.margin_floor for h in tune)
    assert int(st.refused) == 0 and int(st.nonfinite) == 0
    # monotone descent: every accepted step's loss is at most the previous one's (1 + descent_tol)
    assert all(h["new_loss"] <= h["train_loss"] * (1 + TINY.descent_tol) for h in tune if not h["rejected"])
    assert tune[-1]["train_loss"] < tune[0]["train_loss"]
    g = ftcjax.Gains.from_json(os.path.join(full.out, "tuned_gains.json"))
    assert float(ftcjax.stability.smallest_margin(g, ftcjax.stability.StabilityBounds.near_hover())) > 0
    for f in ("best_gains.json", "last_gains.json", "history.json", "checkpoint.npz"):
        assert os.path.isfile(os.path.join(full.out, f))


@pytest.mark.xdist_group("adam_runs")  # one worker builds the module fixture
def test_the_tuned_gains_file_is_the_chosen_iterate(adam_runs):
    """tuned_gains.json is the result the summary reports: the chosen iterate, whose held-out
    validation, flown again from the file, is the history's ``chosen`` record exactly (the same
    program on the same flights); last_gains.json is the last iterate (the state's gains)."""
    full, hist, st, _, _ = adam_runs
    read = lambda f: open(os.path.join(full.out, f), "rb").read()  # noqa: E731
    assert read("tuned_gains.json") == read("best_gains.json")
    chosen = hist[-1]
    assert chosen["phase"] == "chosen"
    again = full.validate(ftcjax.Gains.from_json(os.path.join(full.out, "tuned_gains.json"), jnp.float64))
    assert again["val_loss"] == chosen["val_loss"] and again["val_diverged"] == chosen["val_diverged"]
    last = ftcjax.Gains.from_json(os.path.join(full.out, "last_gains.json"), jnp.float64)
    assert last.to_dict() == core.gains_of(st).to_dict()


@pytest.mark.xdist_group("adam_runs")  # one worker builds the module fixture
def test_adam_resume_is_bitwise(adam_runs):
    _, hist, st, hist2, st2 = adam_runs
    strip = lambda hs: [{k: v for k, v in h.items() if k != "elapsed"} for h in hs]  # noqa: E731
    assert strip(hist2) == strip(hist)
    assert np.array_equal(np.asarray(st.theta), np.asarray(st2.theta))


def test_es_resume_is_bitwise(tmp_path):
    """ES checkpoints its PRNG key: stopped after one step (a population of 2 and the loss at
    theta: 3 rollouts) and resumed, it ends bitwise where an uninterrupted run ends."""
    s = TINY.replace(method="es", population=2, iters=6, val_every=10)      # a step: 2 candidates + theta
    _, _, a = Run(s, str(tmp_path / "a"), progress=False).run()
    Run(s.replace(iters=3), str(tmp_path / "b"), progress=False).run()
    _, _, b = Run(s, str(tmp_path / "b"), progress=False).run(resume=True)
    assert int(a.evals) == 6 and int(a.steps) == 2
    assert np.array_equal(np.asarray(a.theta), np.asarray(b.theta))
    assert np.array_equal(np.asarray(a.key), np.asarray(b.key))


@pytree
class _OneGain(GainsJSON):
    """One positive gain k, the collective command of the NaN-gradient controller."""

    k: jax.Array

    @classmethod
    def default(cls, dtype=None):
        return cls(k=jnp.asarray(1.0, dtype))

    def validate(self, nb=0):
        return self


def _nan_grad_step(cfg, gains, info, state, x, ref, t):
    """Finite values, NaN gain gradient (d sqrt(|k - k|)/dk = inf * 0): a stand-in for an
    overflowing reverse pass."""
    k = gains.k + 0.0 * jnp.sqrt(jnp.abs(gains.k - jax.lax.stop_gradient(gains.k)))
    return jnp.stack([k, 0.01 + 0 * k, 0.01 + 0 * k, 0.01 + 0 * k]) + 0.0 * x.vel_w[0], state, {}


def test_nonfinite_gradients_are_skipped_counted_and_stop_the_run(tmp_path):
    """Every gradient NaN: each step is skipped and counted (not refused, not rejected), theta and
    the optimizer's whole state stay bitwise the start's, the third in a row stops the run with an
    error, and no tuned gains are written."""
    name = "nan_grad_test"
    ftcjax.register_controller(ftcjax.ControllerSpec(name, open_loop_init, _nan_grad_step, _OneGain, tunable=("k",)))
    try:
        run = Run(TINY.replace(controller=name, iters=5), str(tmp_path), progress=False)
        with pytest.raises(RuntimeError, match="non-finite gradients in a row"):
            run.run()
        hist = json.load(open(tmp_path / "history.json"))
        tune = [h for h in hist if h["phase"] == "tune"]
        assert len(tune) == 3 and not any(h["finite"] for h in tune) and tune[-1]["nonfinite_total"] == 3
        assert not any(h["refused"] or h["rejected"] for h in tune)
        assert not os.path.exists(tmp_path / "tuned_gains.json")
        # theta and the whole optimizer state after 3 skipped steps: bitwise the start's
        end = np.load(tmp_path / "checkpoint.npz")
        start = core.init(run.tuner, run.g0, run.train, seed=TINY.seed)
        leaves = jax.tree_util.tree_leaves(start)
        names = [str(p) for p, _ in jax.tree_util.tree_flatten_with_path(start)[0]]
        for i, (nm, leaf) in enumerate(zip(names, leaves, strict=True)):
            if "steps" in nm or "nonfinite" in nm or "key" in nm or "evals" in nm:
                continue
            if nm == str((jax.tree_util.GetAttrKey("loss"),)):
                # The loss at the unchanged theta, recomputed by the gradient's program (init's comes
                # from the forward program, train_loss): the same sum over the same flights, added in
                # another order across the two devices, so equal to a few ulps, not bitwise.
                np.testing.assert_allclose(end[f"leaf_{i}"], np.asarray(leaf), rtol=1e-13)
                continue
            assert np.array_equal(end[f"leaf_{i}"], np.asarray(leaf)), nm
    finally:
        ftcjax.unregister_controller(name)


def test_summary_says_higher_when_higher():
    s = TINY
    hist = [dict(phase="initial", iter=-1, val_rmse=0.2434, val_cvar95=0.4),
            dict(phase="tune", iter=1, val_rmse=0.2705, val_cvar95=0.5, smallest=0.02)]

    class St:
        refused, rejected, nonfinite = 0, 0, 0

    line = summary_line(hist, s, St())
    assert "11.1 % higher" in line and "lower" not in line
    # chosen gains that crash held-out flights: said on the last line
    hist += [dict(phase="chosen", iter=1, val_rmse=0.2705, val_cvar95=0.5, val_diverged=3)]
    last = summary_line(hist, s, St()).splitlines()[-1]
    assert last.startswith("WARNING") and "crash 3 of 2 held-out flights" in last


def test_cli_refusals(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--samples", "0", "--out", str(tmp_path / "x")])
    assert "samples" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--resume", "/nonexistent/dir"])
    assert "--resume" in capsys.readouterr().err
    d = tmp_path / "run"
    d.mkdir()
    write_settings(str(d), TINY.to_dict())
    (d / "checkpoint.npz").write_bytes(b"")
    with pytest.raises(SystemExit):
        main(["--resume", str(d), "--lr", "0.5"])
    err = capsys.readouterr().err
    assert "--lr" in err and "may not change" in err
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit):
        main(["--out", str(f)])
    assert "not a folder" in capsys.readouterr().err


def test_tuner_takes_a_baseline_by_name():
    """Any registered controller: for the PX4-style cascade the tuner changes exactly its tunable
    gains (log-parametrised: theta <-> gains round-trips), builds PX4Gains, and has no constraint
    (the stability conditions are the paper's law's). Compilation-free: the baselines' gain
    gradients are checked against finite differences in test_baselines.py."""
    s = TINY.replace(controller="px4").tuner()
    g0 = ftcjax.PX4Gains.default()
    par = core.parametrization(s, g0)
    assert par.names == ftcjax.PX4Gains.TUNABLE == ftcjax.get_controller("px4").tunable
    th = par.to_theta(g0) + 0.1
    g = par.to_gains(th)
    assert isinstance(g, ftcjax.PX4Gains)
    np.testing.assert_allclose(float(g.xy_p), float(g0.xy_p) * np.exp(0.1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(par.to_theta(g)), np.asarray(th), rtol=1e-12)
    assert tuning.stability_constraint(s, g0) is None
    assert tuning.stability_constraint(s.replace(controller="bs"), ftcjax.Gains.paper()) is not None


def test_a_mixture_of_flight_families_from_the_command_line(tmp_path, capsys):
    """--scenario case2,circle --weights 1,3: the run trains on both families and validates on
    each; every validation record holds both families' held-out objective and crash count, and
    its objective is their weighted sum (weights normalised to 1/4, 3/4); the summary reports each
    family. The example PD controller keeps it cheap. Bad weights are refused in one line."""
    out = tmp_path / "mix"
    args = ["--plugin", "examples.pd_controller", "--controller", "pd_example", "--samples", "2", "--val-samples",
            "2", "--iters", "2", "--duration", "0.5", "--dt", "2.5e-3", "--val-dt", "2.5e-3", "--log-every", "10",
            "--val-every", "1", "--ckpt-every", "1", "--no-progress"]
    assert main(args + ["--scenario", "case2,circle", "--weights", "1,3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    hist = json.loads((out / "history.json").read_text())
    vals = [h for h in hist if h.get("val_loss") is not None and h["phase"] != "chosen"]
    assert len(vals) >= 3
    for h in vals:
        f = h["families"]
        assert set(f) == {"case2", "circle"}
        assert h["val_loss"] == pytest.approx(0.25 * f["case2"]["val_loss"] + 0.75 * f["circle"]["val_loss"], rel=1e-12)
        assert h["val_diverged"] == f["case2"]["val_diverged"] + f["circle"]["val_diverged"]
    assert "per family" in printed and "case2" in printed and "circle" in printed
    for w in ("1", "1,-2", "1,x"):
        with pytest.raises(SystemExit):
            main(args + ["--scenario", "case2,circle", "--weights", w, "--out", str(tmp_path / "bad")])
        assert "weights must be 2 numbers > 0" in capsys.readouterr().err
