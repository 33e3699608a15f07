"""The gain tuner: gradients against finite differences, a short run that lowers the loss inside
the stability conditions, and checkpoint resume. One tiny Tuner is compiled once and shared."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from tuning.parametrize import GROUPS, PAPER_TUNED, Parametrization
from tuning.tune import DEFAULTS, Tuner

SETTINGS = dict(DEFAULTS, samples=2, val_samples=2, iters=5, duration=0.5, dt=2.5e-3, val_dt=2.5e-3,
                log_every=10, val_every=1, ckpt_every=1, lr=0.05)


@pytest.fixture(scope="module")
def tuner(tmp_path_factory):
    return Tuner(dict(SETTINGS), str(tmp_path_factory.mktemp("tune")))


def test_parametrization_roundtrip_and_constraints():
    par = Parametrization(ftcjax.Gains.paper())
    th = par.to_theta(ftcjax.Gains.paper())
    g = par.to_gains(th)
    for n in PAPER_TUNED:
        assert np.isclose(float(getattr(g, n)), float(getattr(ftcjax.Gains.paper(), n)), rtol=1e-12)
    g = par.to_gains(jnp.full_like(th, -50.0))          # any theta: admissible gains
    assert 2 / 3 < float(g.alpha1) < 1 and all(float(getattr(g, n)) > 0 for n in PAPER_TUNED if n != "alpha1")
    assert set(sum(GROUPS.values(), ())) == set(PAPER_TUNED)
    with pytest.raises(ValueError, match="not fields"):
        Parametrization(ftcjax.Gains.paper(), ("K_X",))


def test_gradient_matches_finite_differences(tuner):
    """d(objective)/d(theta) by reverse mode through lax.scan (with jax.checkpoint) against central
    differences, float64, smooth observer sign on, horizon 0.5 s: every gain group is covered. The
    step h = 1e-6 in log-gain keeps truncation (~h^2 ~ 1e-12) and round-off (~1e-16/h) far below
    the 1e-4 relative tolerance, and no kink (saturation clip, loss relu) is crossed."""
    th = tuner.par.to_theta(tuner.g0) + 0.01
    (_, aux), g = tuner.vg(th, tuner.train)
    g = np.asarray(g)
    assert np.all(np.isfinite(g))
    h = 1e-6
    for i, name in enumerate(tuner.par.names):
        e = jnp.zeros_like(th).at[i].set(h)
        fd = (float(tuner.fwd(th + e, tuner.train)[0]) - float(tuner.fwd(th - e, tuner.train)[0])) / (2 * h)
        assert np.isclose(g[i], fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(g))), (name, g[i], fd)
    groups = {k for k, v in GROUPS.items() for n in v if abs(g[tuner.par.names.index(n)]) > 0}
    assert groups == set(GROUPS), groups


def test_gradient_finite_at_setpoint_and_in_saturation(tuner):
    """Case 2 starts with P = P_d exactly (P_e = 0 in the fractional power of Eq. 25) - finite;
    a sample pushed 6 m away saturates its thrust and tilt commands - still finite."""
    sc = tuner.train
    s0 = ftcjax.index(sc, 0)
    far = s0.replace(x0=s0.x0.replace(pos_w=jnp.asarray([6.0, -6.0, 3.0])))
    at = s0.replace(x0=s0.x0.replace(pos_w=jnp.zeros(3), vel_w=jnp.zeros(3), quat=jnp.asarray([1.0, 0, 0, 0])))
    batch = ftcjax.stack([at, far])
    log = ftcjax.rollout_batch(tuner.cfg, tuner.g0, batch)
    assert float(jnp.linalg.norm(log.pos_error[0, 0])) == 0.0
    assert bool(jnp.any(log.u_cmd[1] != log.u_sat[1]))
    th = tuner.par.to_theta(tuner.g0)
    (_, _), g = tuner.vg(th, batch)
    assert np.all(np.isfinite(np.asarray(g)))


def test_short_run_lowers_loss_keeps_margins_and_resumes(tuner, tmp_path):
    """5 iterations on 2 samples: the paper's gains fail the conditions, so a restore phase comes
    first; afterwards every iterate keeps the smallest margin above the floor, the training loss
    falls, and a run interrupted after 3 iterations and resumed reproduces the same history."""
    t_full = Tuner(dict(SETTINGS), str(tmp_path / "full"))
    t_full.__dict__.update({k: tuner.__dict__[k] for k in ("vg", "fwd", "smallest", "sgrad")})  # share compiles
    os.makedirs(t_full.out, exist_ok=True)
    _, hist = t_full.run(progress=False)
    phases = [h["phase"] for h in hist]
    assert phases[0] == "initial" and "restore" in phases and phases.count("tune") == 5
    tune = [h for h in hist if h["phase"] == "tune"]
    assert all(h["smallest_margin"] > SETTINGS["margin_floor"] for h in hist if h["phase"] in ("tune", "start"))
    assert tune[-1]["train_loss"] < tune[0]["train_loss"]
    g = ftcjax.Gains.from_json(os.path.join(t_full.out, "tuned_gains.json"))
    assert float(ftcjax.stability.smallest_margin(g, ftcjax.stability.StabilityBounds.near_hover())) > 0

    part = Tuner(dict(SETTINGS, iters=3), str(tmp_path / "part"))
    part.__dict__.update({k: tuner.__dict__[k] for k in ("vg", "fwd", "smallest", "sgrad")})
    os.makedirs(part.out, exist_ok=True)
    part.run(progress=False)
    part.c["iters"] = 5
    _, hist2 = part.run(resume=True, progress=False)
    strip = lambda hs: [{k: v for k, v in h.items() if k != "elapsed"} for h in hs]  # noqa: E731
    assert strip(hist2) == strip(hist)


def test_cli_rejects_bad_arguments(capsys):
    from tuning.tune import main
    with pytest.raises(SystemExit):
        main(["--samples", "0"])
    assert "--samples" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--resume", "/nonexistent/dir"])


def test_tuner_takes_a_baseline_by_name(tmp_path):
    """The tuner takes any registered controller: for the PX4-style cascade it tunes exactly its
    TUNABLE gains (log-parametrised: theta <-> gains round-trips), builds PX4Gains, and has no
    stability margins to keep (the conditions are the paper's law's). Compilation-free: the
    baselines' gain gradients are checked against finite differences in test_baselines.py."""
    c = dict(SETTINGS, controller="px4", iters=2, duration=0.25)
    tuner = Tuner(c, str(tmp_path))
    assert tuner.par.names == ftcjax.PX4Gains.TUNABLE
    th = tuner.par.to_theta(tuner.g0) + 0.1
    g = tuner.par.to_gains(th)
    assert isinstance(g, ftcjax.PX4Gains)
    np.testing.assert_allclose(float(g.xy_p), float(ftcjax.PX4Gains.default().xy_p) * np.exp(0.1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(tuner.par.to_theta(g)), np.asarray(th), rtol=1e-12)
    assert tuner.cfg.controller == "px4" and not tuner.paper_like
