"""The price-of-certification frontier: the README's table is rendered from the committed
docs/frontier.json (so it cannot go stale), every point is certified on its band, and a set that
is not certified on its band is refused before anything is simulated."""

import json
import os

import pytest

import ftcjax
from experiments import frontier

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRONTIER = os.path.join(ROOT, "docs", "frontier.json")


def test_readme_holds_the_frontier_of_frontier_json_and_every_point_is_certified():
    """The margins are recomputed here from the committed gains files (an independent check of
    the JSON): each set's smallest margin under its own bound set is the one recorded (1e-9: the
    same float64 computation) and positive; the rows run from the narrowest band to the widest."""
    fr = json.load(open(FRONTIER))
    assert frontier.render(fr) in open(os.path.join(ROOT, "README.md")).read()
    assert frontier.render(fr) in open(os.path.join(ROOT, "docs", "tuning.md")).read()
    rows = [r for r in fr["rows"] if r["bounds"] is not None]
    assert [r["bounds"] for r in rows] == [b for b, _, _ in frontier.SETS]
    for r in rows:
        g = ftcjax.Gains.from_json(os.path.join(ROOT, r["gains_file"]))
        m = ftcjax.stability.margin_on(g, r["bounds"])
        assert m > 0 and m == pytest.approx(r["margin_on_band"], rel=1e-9, abs=1e-12)
        lo, hi = r["diff_ci95"]
        assert lo <= r["diff_vs_paper"] <= hi
    assert os.path.isfile(os.path.join(ROOT, "docs", "frontier.png"))


def test_a_set_not_certified_on_its_band_is_refused(tmp_path, capsys):
    """The paper's gains violate the +-20 % band's conditions (margin -0.11): given as the band20
    point they are refused in one line (exit status 2) naming the file and the margin, and nothing
    is written."""
    path = tmp_path / "paper.json"
    ftcjax.Gains.paper().to_json(str(path))
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        frontier.main(["--sets", f"band20={path}", "--samples", "2", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and str(path) in err and "not > 0" in err and "band20" in err, err
    assert not (out / "frontier.json").exists()
