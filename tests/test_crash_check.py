"""The crash check of every committed tuned set: docs/tuning.md's table is rendered from the
committed docs/crash_check.json, the check covers every gains file in docs/tuned (a set added
later without being checked fails here), and bad --sets are refused before anything runs."""

import json
import os

import numpy as np
import pytest

import ftcjax
from experiments import crash_check

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = {2: os.path.join(ROOT, "docs", "crash_check.json"), 3: os.path.join(ROOT, "docs", "crash_check_seed3.json"),
           4: os.path.join(ROOT, "docs", "crash_check_seed4.json")}


@pytest.mark.parametrize("seed", sorted(RESULTS))
def test_the_table_is_the_committed_json_and_covers_every_committed_set(seed):
    """Each table in docs/tuning.md is ``render`` of its committed JSON (seeds 2, 3 and 4, none
    of them training's 0 or validation's 1); its sets are exactly the gains files in docs/tuned; each
    row's total is the sum of its families, and each family's count is the length of its list of
    crashed samples (a second record of the same result)."""
    res = json.load(open(RESULTS[seed]))
    assert res["complete"] and res["seed"] == seed and res["precision"] == "float64" and res["dt"] == 1e-3
    assert crash_check.render(res) in open(os.path.join(ROOT, "docs", "tuning.md")).read()
    old = os.getcwd()
    try:
        os.chdir(ROOT)
        committed = {label: path for label, _, path in crash_check.default_sets()}
    finally:
        os.chdir(old)
    assert {s["label"]: s["gains_file"] for s in res["sets"]} == committed
    names = [f["name"] for f in res["families"]]
    assert names == [f for f, _, _, _ in crash_check.FAMILIES]
    assert res["families"][0]["n"] == 2048 and all(f["n"] == 256 for f in res["families"][1:])
    for s in res["sets"]:
        assert set(s["families"]) == set(names)
        assert s["crashed"] == sum(v["crashed"] for v in s["families"].values())
        for v in s["families"].values():
            assert v["crashed"] == len(v["crashed_samples"]) and all(0 <= i < v["n"] for i in v["crashed_samples"])
    assert res["crash_free"] == [s["label"] for s in res["sets"] if s["crashed"] == 0]


def test_the_mixture_table_is_the_seed_2_means():
    """docs/tuning.md's table of the mixture sets and their Case-2-only pairs: each row's five means are the
    committed seed-2 crash check's, rounded as printed (4 decimals, Case 1 3); a row per set."""
    res = {s["label"]: s["families"] for s in json.load(open(RESULTS[2]))["sets"]}
    doc = open(os.path.join(ROOT, "docs", "tuning.md")).read()
    cols = ("case2", "circle", "slalom", "waypoints+sensing", "case1")
    for label in ("proposed_mix", "proposed", "proposed_band20_mix", "proposed_band20", "proposed_full_envelope_mix",
                  "proposed_full_envelope", "px4_mix", "px4"):
        f = res[label]
        cells = [f"{f[c]['rmse_mean']:.{3 if c == 'case1' else 4}f}" for c in cols]
        assert any(line.startswith(f"| `{label}` (") and line.endswith(" | " + " | ".join(cells) + " |")
                   for line in doc.splitlines()), (label, cells)


@pytest.mark.parametrize("sets, want", [
    ("bs", "must be LABEL=CONTROLLER:FILE"),
    ("x=nosuch:docs/tuned/bs.json", "controller 'nosuch' is not one of"),
    ("x=bs:docs/tuned/missing.json", "no such file"),
    ("x=se3:docs/tuned/bs.json", "holds"),
])
def test_bad_sets_are_refused_in_one_line_before_anything_runs(tmp_path, capsys, sets, want):
    """A malformed item, an unknown controller, a missing file and a file of another controller's
    gains: exit status 2, one line naming the problem, no result written."""
    old = os.getcwd()
    try:
        os.chdir(ROOT)
        with pytest.raises(SystemExit) as e:
            crash_check.main(["--sets", sets, "--samples", "2", "--samples-case2", "2", "--out", str(tmp_path / "o")])
    finally:
        os.chdir(old)
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and want in line, line
    assert not (tmp_path / "o" / "crash_check.json").exists()


def test_crashes_are_counted_per_sample():
    """Independent of the gains: with a divergence threshold every sampled start exceeds (1 um from
    the reference) every flight is a crash, listed by index; with the default threshold the paper's
    gains crash none of the same flights."""
    sets = [("paper", "proposed", "-", ftcjax.Gains.paper())]
    fams = (("case2", "case2", "paper", 0.5),)
    strict = crash_check.run(sets, fams, 3, 3, 2, 2.5e-3, np.float64, progress=False,
                             cfg_kw=dict(diverge_pos_error=1e-6))
    sound = crash_check.run(sets, fams, 3, 3, 2, 2.5e-3, np.float64, progress=False)
    hard, easy = strict["sets"][0]["families"]["case2"], sound["sets"][0]["families"]["case2"]
    assert hard["crashed_samples"] == [0, 1, 2] and hard["rmse_mean"] is None and strict["crash_free"] == []
    assert easy["crashed"] == 0 and easy["rmse_mean"] > 0 and sound["crash_free"] == ["paper"]


def test_an_update_replaces_its_sets_rows_and_refuses_another_run():
    """--update's merge: a set of the same label is replaced where it stood, a new one appended,
    crash_free recomputed from the rows; a file of another seed (its rows would be other flights)
    or an unfinished one is refused with the field named."""
    head = dict(seed=2, dt=1e-3, precision="float64", families=[dict(name="case2", n=4)])
    old = dict(head, sets=[dict(label="a", crashed=1), dict(label="b", crashed=0)], complete=True,
               crash_free=["b"])
    new = dict(head, sets=[dict(label="a", crashed=0), dict(label="c", crashed=2)], complete=True)
    got = crash_check.merge(old, new)
    assert [r["label"] for r in got["sets"]] == ["a", "b", "c"] and got["sets"][0]["crashed"] == 0
    assert got["crash_free"] == ["a", "b"] and got["complete"]
    with pytest.raises(ValueError, match="another seed"):
        crash_check.merge(old, dict(new, seed=3))
    with pytest.raises(ValueError, match="not complete"):
        crash_check.merge(dict(old, complete=False), new)
