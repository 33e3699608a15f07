"""experiments.compare: the side-by-side evaluation, its paired statistics checked against a direct
computation on the same samples."""

import argparse
import json

import jax
import numpy as np
import pytest

import ftcjax
from experiments import compare
from ftcjax.cli import micro_batch_arg
from ftcjax.sampling import ScenarioRanges, sample_scenarios


def test_bootstrap_paired_matches_a_direct_computation():
    """The paired bootstrap resamples sample indices once for both entries: recomputed here by
    hand with the same generator, the interval is the same (to round-off: 1e-12 relative, far above
    the 1e-16 of two means of 50 numbers taken in a different order); for the mean, the estimate
    is the plain difference of means."""
    rng = np.random.default_rng(5)
    a, b = rng.normal(1.0, 0.2, 50), rng.normal(0.9, 0.2, 50)
    est, lo, hi = compare.bootstrap_paired(a, b, np.mean, n_boot=500, seed=3)
    idx = np.random.default_rng(3).integers(0, 50, size=(500, 50))
    d = np.array([a[i].mean() - b[i].mean() for i in idx])
    np.testing.assert_allclose(est, a.mean() - b.mean(), rtol=1e-12)
    np.testing.assert_allclose([lo, hi], [np.quantile(d, 0.025), np.quantile(d, 0.975)], rtol=1e-12)
    assert lo < est < hi


def test_compare_command_on_a_tiny_setting(tmp_path):
    """Two entries on 4 held-out Case 2 samples, 0.5 s: the summary and the paired mean-RMSE
    difference equal what ftcjax.metrics gives on the same samples rolled out directly."""
    out = tmp_path / "cmp"
    assert compare.main(["--entries", "paper=proposed,se3=se3", "--scenarios", "case2", "--samples", "4",
                         "--duration", "0.5", "--dt", "2.5e-3", "--log-every", "10", "--boot", "200",
                         "--out", str(out)]) == 0
    comp = json.loads((out / "comparison.json").read_text())
    block = comp["scenarios"]["case2"]
    scs, _ = sample_scenarios(2, 4, ftcjax.Scenario.case2(), ScenarioRanges.paper())
    rmse = {}
    for label, ctrl in (("paper", "proposed"), ("se3", "se3")):
        cfg = ftcjax.SimConfig(dt=2.5e-3, duration=0.5, log_every=10, controller=ctrl)
        log = ftcjax.rollout_batch(cfg, ftcjax.get_controller(ctrl).default_gains(), scs)
        rmse[label] = np.asarray(ftcjax.metrics.rmse_norm(log))
        np.testing.assert_allclose(block["entries"][label]["rmse_mean"], rmse[label].mean(), rtol=1e-6)
    d = block["pairs"]["paper - se3"]["rmse_mean"]
    np.testing.assert_allclose(d["diff"], rmse["paper"].mean() - rmse["se3"].mean(), rtol=1e-6)
    assert d["ci95"][0] <= d["diff"] <= d["ci95"][1]
    assert (out / "comparison.md").read_text().count("| paper |") == 1 and (out / "comparison.png").is_file()
    assert block["micro_batch"] == ftcjax.resolve_micro_batch("auto", 4, jax.device_count())


def test_micro_batch_flag_parsing():
    assert micro_batch_arg("auto") == "auto" and micro_batch_arg("512") == 512 and micro_batch_arg("0") == 0
    for bad in ("-3", "fast", "2.5"):
        with pytest.raises(argparse.ArgumentTypeError, match="'auto' or an int >= 0"):
            micro_batch_arg(bad)
