"""experiments.backoff: the line from a start to a tuned set in the tuner's theta, the walk that keeps
the largest crash-free alpha, the command's files and errors, and the committed back-off reports."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from experiments import backoff
from experiments.crash_check import FAMILIES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _px4_pair():
    spec = ftcjax.get_controller("px4")
    start = spec.default_gains(jnp.float64)
    tuned = start.replace(xy_p=start.xy_p * 4.0, rr_p=start.rr_p * 0.25, vz_i=start.vz_i * 2.0)
    return spec, start, tuned


def test_the_line_runs_from_the_start_to_the_tuned_set_geometrically():
    """alpha 0 and 1 give the two ends (to 4 ulp: exp(log(x)) rounds), alpha 1/2 the geometric mean
    of every positive gain (the log of a positive gain is the tuner's parameter), and the fields the
    tuner does not change are the tuned set's, exactly."""
    spec, start, tuned = _px4_pair()
    for a, want in ((0.0, start), (1.0, tuned)):
        got = backoff.blend(spec, start, tuned, a)
        for n in spec.tunable:
            np.testing.assert_allclose(float(getattr(got, n)), float(getattr(want, n)), rtol=1e-15 * 4)
    half = backoff.blend(spec, start, tuned, 0.5)
    np.testing.assert_allclose(float(half.xy_p), np.sqrt(float(start.xy_p) * float(tuned.xy_p)), rtol=1e-14)
    np.testing.assert_allclose(float(half.rr_p), float(start.rr_p) * 0.5, rtol=1e-14)
    assert float(half.tilt_max) == float(tuned.tilt_max) and "tilt_max" not in spec.tunable


def test_the_walk_keeps_the_largest_alpha_at_which_nothing_crashes(monkeypatch):
    """With flights that crash whenever xy_p is above the geometric point at alpha 0.55, the walk
    flies 1.0 down to 0.5 and stops there, returning that alpha's blend; when even the start
    crashes it returns None after the whole grid."""
    spec, start, tuned = _px4_pair()
    flown = []

    def fake_fly(ctrl, gains, families, n_first, n_other, seed, dt, dtype, chunk=2048):
        a = float(np.log(gains.xy_p / start.xy_p) / np.log(4.0))
        flown.append(round(a, 6))
        bad = int(a > limit)
        return {f[0]: dict(n=n_other, crashed=bad, crashed_samples=[0] * bad, rmse_mean=0.1, worst_sample=0)
                for f in families}

    monkeypatch.setattr(backoff, "fly", fake_fly)
    limit = 0.55
    alpha, g, rows = backoff.back_off("px4", start, tuned, FAMILIES[:2], 4, 4, progress=False)
    assert alpha == 0.5 and flown == [1.0, 0.9, 0.8, 0.7, 0.6, 0.5]
    assert [r["crashed"] for r in rows] == [2, 2, 2, 2, 2, 0]
    np.testing.assert_allclose(float(g.xy_p), float(start.xy_p) * 2.0, rtol=1e-14)
    limit = -1.0
    flown.clear()
    alpha, g, rows = backoff.back_off("px4", start, tuned, FAMILIES[:1], 4, 4, progress=False)
    assert alpha is None and g is None and len(rows) == len(backoff.ALPHAS) and flown[-1] == 0.0


def test_the_command_writes_the_gains_and_its_report(tmp_path, capsys):
    """Two tiny Case 1 flights at alpha 1: nothing crashes, so the written set is the tuned one and
    the report holds the row flown, the alpha and the command; bad arguments are one line each,
    before anything is flown."""
    src = tmp_path / "tuned.json"
    _, start, tuned = _px4_pair()
    tuned.to_json(str(src))
    out = tmp_path / "o"
    rc = backoff.main(["--set", f"t=px4:{src}", "--families", "case1", "--samples", "2", "--duration", "0.2",
                       "--dt", "2e-3", "--alphas", "1,0.5", "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "t_backoff.json").read_text())
    assert rep["alpha"] == 1.0 and len(rep["rows"]) == 1 and rep["rows"][0]["families"]["case1"]["n"] == 2
    assert rep["command"].startswith("python -m experiments.backoff --set")
    got = ftcjax.get_controller("px4").gains_cls.from_json(str(out / "t.json"))
    assert got.to_dict() == tuned.to_dict()
    for argv, word in ((["--set", f"t=px4:{src}", "--alphas", "0.5,1"], "--alphas"),
                       (["--set", f"t=px4:{src}", "--families", "case3"], "--families"),
                       (["--set", f"t=nope:{src}"], "--set"),
                       (["--set", f"t=proposed:{src}"], "--bounds")):
        with pytest.raises(SystemExit) as e:
            backoff.main(argv + ["--out", str(tmp_path / "x")])
        assert e.value.code == 2 and word in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("label", ["px4", "apm", "px4_mix"])
def test_the_committed_backed_off_sets_are_their_reports_choice(label):
    """docs/tuned/LABEL.json is the blend its report chose, from the tuned set the report holds;
    every family flown at that alpha crashed nothing, and every alpha above it crashed a flight (or,
    for a constrained controller, was not certified)."""
    rep = json.load(open(os.path.join(ROOT, "docs", "tuned", f"{label}_backoff.json")))
    spec = ftcjax.get_controller(rep["controller"])
    tuned, start = (spec.gains_cls.from_dict(rep[k], jnp.float64) for k in ("tuned", "start"))
    want = backoff.blend(spec, start, tuned, rep["alpha"])
    got = spec.gains_cls.from_json(os.path.join(ROOT, "docs", "tuned", f"{label}.json"), jnp.float64)
    for n in spec.tunable:
        np.testing.assert_allclose(float(getattr(got, n)), float(getattr(want, n)), rtol=1e-14)
    rows = rep["rows"]
    assert rows[-1]["alpha"] == rep["alpha"] and rows[-1]["crashed"] == 0
    assert all(r.get("crashed", 0) > 0 or r.get("certified") is False for r in rows[:-1])
    assert {f["name"] for f in rep["families"]} == {f[0] for f in FAMILIES} and rep["seed"] == 1
