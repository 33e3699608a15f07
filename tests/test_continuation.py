"""The continuation over bound sets (experiments/continuation.py): its arguments are checked
before any tuning starts, naming the argument and what it may be; its stages chain their gains,
each certified on its band, and a finished stage is not run again."""

import json
import os

import pytest

import ftcjax
from experiments import continuation
from ftcjax.stability import margin_on

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BAND40 = os.path.join(ROOT, "docs", "tuned", "proposed_band40.json")


def test_stages_are_bound_sets_without_repeats():
    assert continuation.parse_stages("band60, band80,full_envelope") == ["band60", "band80", "full_envelope"]
    for bad, want in (("band60,band160", "'band160' is not a bound set"), ("", "at least one"),
                      ("band60,band60", "without repeats")):
        with pytest.raises(ValueError, match=want):
            continuation.parse_stages(bad)


@pytest.mark.parametrize("argv, want", [
    (["--start", BAND40, "--stages", "band60,bandX"], "--stages: 'bandX'"),
    (["--start", "missing.json", "--stages", "band60"], "--start: missing.json: no such file"),
    (["--start", BAND40, "--stages", "band60", "--", "--bounds", "band20"],
     "--bounds is set by this script"),
])
def test_bad_arguments_are_refused_in_one_line_before_tuning(argv, want, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        continuation.main(argv[:4] + ["--out", str(tmp_path / "c")] + argv[4:])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and want in err, err
    assert not (tmp_path / "c").exists()


def test_stages_chain_their_gains_and_a_finished_stage_is_not_run_again(tmp_path, monkeypatch):
    """The orchestration, with tuning.tune replaced by a stand-in that records its arguments and
    writes what a finished run writes (its --gains as the chosen gains): the second stage starts
    from the first's chosen gains, each row's margin is the one of its own band recomputed from
    the file, the same command again runs no stage, and an interrupted stage is resumed."""
    calls = []

    def tune(argv):
        calls.append(argv)
        if argv[0] == "--resume":
            folder, gains = argv[1], BAND40
        else:
            folder, gains = argv[argv.index("--out") + 1], argv[argv.index("--gains") + 1]
        os.makedirs(folder, exist_ok=True)
        open(os.path.join(folder, "best_gains.json"), "w").write(open(gains).read())
        hist = [dict(phase="start", restored=True, restore_distance=0.1, smallest=0.011),
                dict(phase="chosen", step=0, val_loss=1.0, val_rmse=0.2, val_cvar95=0.3, val_diverged=0)]
        open(os.path.join(folder, "history.json"), "w").write(json.dumps(hist))
        return 0

    monkeypatch.setattr(continuation, "tune_main", tune)
    out = tmp_path / "c"
    argv = ["--start", BAND40, "--stages", "band30,band40", "--out", str(out), "--", "--samples", "2"]
    assert continuation.main(argv) == 0
    assert [c[c.index("--bounds") + 1] for c in calls] == ["band30", "band40"]
    assert all(c[:2] == ["--samples", "2"] for c in calls)
    assert calls[1][calls[1].index("--gains") + 1] == str(out / "0_band30" / "best_gains.json")
    res = json.loads((out / "continuation.json").read_text())
    for r, b in zip(res["rows"], ("band30", "band40"), strict=True):
        assert r["bounds"] == b and r["margin_on_band"] == margin_on(ftcjax.Gains.from_json(BAND40), b)
    calls.clear()
    assert continuation.main(argv) == 0 and calls == []
    os.remove(out / "1_band40" / "history.json")
    open(out / "1_band40" / "checkpoint.npz", "w").write("")
    assert continuation.main(argv) == 0 and calls == [["--resume", str(out / "1_band40")]]
