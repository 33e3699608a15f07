"""Three-valued verdicts of the paper's claims (experiments.claims) and the tables of the
paper run (the README, docs/guide/baselines.md), tied to the committed results."""

import copy
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from experiments.claims import TWIN_ULPS, baselines_table, claims, combine, main, rejudge, table, verdict
from experiments.paper import twin_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "docs", "paper_results.json")


def test_verdict_and_combine():
    assert verdict(0.3, 0.1) == "holds" and verdict(-0.3, 0.1) == "fails"
    assert verdict(0.1, 0.1) == "not separable" and verdict(-0.05, 0.1) == "not separable"
    assert verdict(float("nan"), 0.1) == "fails"
    assert verdict(1e-12, 0.0) == "holds"                    # no floor: any margin decides
    assert combine(["holds", "holds"]) == "holds"
    assert combine(["holds", "not separable"]) == "not separable"
    assert combine(["not separable", "fails"]) == "fails"


def _runs():
    with open(RESULTS) as f:
        r = json.load(f)
    return {case: r[case] for case in ("case1", "case2", "circle")}


def test_a_difference_inside_the_chatter_is_not_separable():
    """Case 1's x/y claim on the committed run, with BS's steady x error moved: by less than the
    chatter (the two steady-error stds together) it is not separable; far below the proposed
    value it fails; far above on both axes it holds. The floor is the run's own number."""
    r = _runs()
    p, b = r["case1"]["proposed"], r["case1"]["bs"]
    floor = p["steady_abs_error_std"][0] + b["steady_abs_error_std"][0]
    for shift, want in ((0.5 * floor, "not separable"), (-10 * floor - 1e-3, "fails")):
        q = copy.deepcopy(r)
        q["case1"]["bs"]["steady_abs_error"][0] = p["steady_abs_error"][0] + shift
        q["case1"]["bs"]["steady_abs_error"][1] = p["steady_abs_error"][1] + 1.0
        assert claims(q)["case1_proposed_steady_xy_below_bs"]["verdict"] == want, shift
    q = copy.deepcopy(r)
    for i in range(2):
        q["case1"]["bs"]["steady_abs_error"][i] = p["steady_abs_error"][i] + 1.0
    assert claims(q)["case1_proposed_steady_xy_below_bs"]["verdict"] == "holds"


def test_a_verdict_survives_each_side_moving_by_its_floor():
    """A comparison's floor is the sum of its two sides' floors, so "holds" means the ordering
    stays however each side moves within its own floor, and a margin that such moves can reverse
    is "not separable". Case 1's x claim on the committed run (floors: the two stds, similar in
    size, so the larger alone is below their sum): BS's x error set a margin 1.01x the sum above
    the proposed one holds, and moving BS down and proposed up by their floors keeps the order;
    a margin of 1.5x the larger floor (inside the sum) is not separable, and those moves reverse it."""
    r = _runs()
    p, b = r["case1"]["proposed"], r["case1"]["bs"]
    fp, fb = p["steady_abs_error_std"][0], b["steady_abs_error_std"][0]
    assert 1.5 * max(fp, fb) < fp + fb
    name = "case1_proposed_steady_xy_below_bs"
    for margin, want in (((fp + fb) * 1.01, "holds"), (1.5 * max(fp, fb), "not separable")):
        q = copy.deepcopy(r)
        q["case1"]["bs"]["steady_abs_error"][0] = p["steady_abs_error"][0] + margin
        q["case1"]["bs"]["steady_abs_error"][1] = p["steady_abs_error"][1] + 1.0
        assert claims(q)[name]["parts"][0]["verdict"] == want, margin
        worst = (p["steady_abs_error"][0] + margin - fb) - (p["steady_abs_error"][0] + fp)
        assert (worst > 0) == (want == "holds"), (margin, worst)


@pytest.mark.parametrize("which", ["other", "twin"])
def test_the_other_dt_and_the_roundoff_twin_widen_the_floor(which):
    """An RMSE ordering whose gap is smaller than the RMSE's change to the other run (the same
    cases at dt/2, or their round-off twin at dt) is not separable; without the other run (floor
    0) the same numbers decide. A steady error's floor grows to its change in the other run when
    that exceeds its chatter."""
    r = _runs()
    o = copy.deepcopy(r)
    gap = r["case2"]["bs"]["rmse_norm"] - r["case2"]["proposed"]["rmse_norm"]
    o["case2"]["bs"]["rmse_norm"] += 2 * gap
    name = "case2_rmse_norm_proposed_lt_bs_lt_no_do"
    assert claims(r)[name]["verdict"] == "holds"
    assert claims(r, **{which: o})[name]["verdict"] == "not separable"
    basis = "round-off twin" if which == "twin" else "the other dt"
    assert basis in claims(r, **{which: o})[name]["floor_basis"]
    z = "case1_proposed_steady_z_below_1cm"
    o = copy.deepcopy(r)
    e = r["case1"]["proposed"]["steady_abs_error"][2]
    o["case1"]["proposed"]["steady_abs_error"][2] = e + 0.5
    assert claims(r, **{which: o})[z]["floor"] == abs((e + 0.5) - e)    # the change, as the floor computes it
    assert claims(r, **{which: o})[z]["verdict"] == "not separable"


def test_the_twin_moves_only_the_mass_by_its_ulps():
    """experiments.paper's round-off twin: the plant's mass times (1 + TWIN_ULPS eps) in the
    scenario's own precision, every other leaf bitwise the same."""
    for dtype in (jnp.float32, jnp.float64):
        sc = ftcjax.Scenario.named("circle", dtype)
        tw = twin_scenario(sc)
        m, mt = np.asarray(sc.plant.m), np.asarray(tw.plant.m)
        assert mt.dtype == m.dtype == np.dtype(dtype)
        eps = np.finfo(m.dtype).eps
        assert mt != m and abs(float(mt) / float(m) - 1 - TWIN_ULPS * eps) <= eps, (float(mt), float(m))
        a = jax.tree_util.tree_leaves(sc.replace(plant=sc.plant.replace(m=sc.plant.m)))
        b = jax.tree_util.tree_leaves(tw.replace(plant=tw.plant.replace(m=sc.plant.m)))
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


FLOAT_ULPS = 8


def _assert_same_claims(a, b, path="claims"):
    """a == b, except that floats may differ by FLOAT_ULPS ulps: a steady-error norm's floor is
    ``np.linalg.norm``, whose BLAS kernel (and so its summation order) depends on the CPU, so the
    same stored numbers give floors that differ in the last bit on another machine. Verdicts,
    strings and every other value must be equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same_claims(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_claims(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert abs(a - b) <= FLOAT_ULPS * np.finfo(np.float64).eps * max(abs(a), abs(b)), (path, a, b)
    else:
        assert a == b, (path, a, b)


def test_claims_comparison_tolerates_only_the_last_bits():
    x = 9.051108884351344e-05
    y = float(np.nextafter(x, 1.0))
    _assert_same_claims({"f": {"floor": x, "verdict": "holds"}}, {"f": {"floor": y, "verdict": "holds"}})
    with pytest.raises(AssertionError):
        _assert_same_claims({"floor": x}, {"floor": x * (1 + 1e-12)})
    with pytest.raises(AssertionError):
        _assert_same_claims({"verdict": "holds"}, {"verdict": "fails"})


def test_every_claim_has_a_verdict_and_the_readme_tables_are_the_committed_run():
    with open(RESULTS) as f:
        res = json.load(f)
    for run in (res["claims"], res["dt_check"]["claims"]):
        for name, c in run.items():
            assert c["verdict"] in ("holds", "fails", "not separable"), name
            assert c["holds"] == (c["verdict"] == "holds")
    # recomputing the verdicts from the stored per-case numbers gives the stored verdicts
    half = {**{k: res["dt_check"][k] for k in ("case1", "case2")}, "circle": res["circle"]}
    t_log = res["settings"]["dt"] * res["settings"]["log_every"]
    twin = {k: res["roundoff_check"][k] for k in ("case1", "case2", "circle")}
    again = claims(_runs(), other=half, t_log=t_log, twin=twin)
    _assert_same_claims(again, res["claims"])   # verdicts, margins and floors, recomputed from the stored numbers
    # rejudge (python -m experiments.claims FILE) gives the same, at dt/2 too
    judged_again = rejudge(res)
    _assert_same_claims(judged_again["claims"], res["claims"])
    _assert_same_claims(judged_again["dt_check"]["claims"], res["dt_check"]["claims"])
    assert judged_again["dt_check"]["same_conclusions"] is res["dt_check"]["same_conclusions"] is True
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    assert table(res) in readme
    with open(os.path.join(ROOT, "docs", "guide", "baselines.md")) as f:
        assert baselines_table(res) in f.read()
    np.testing.assert_equal(res["settings"]["dtype"], "float64")


def test_the_command_judges_a_copy_again_and_refuses_another_file(tmp_path, capsys):
    """python -m experiments.claims FILE rewrites a results.json's claims from its numbers: on a
    copy of the committed run whose verdicts were overwritten, the committed ones come back; a
    file that is not a paper run is refused by name before anything is written."""
    with open(RESULTS) as f:
        res = json.load(f)
    spoilt = copy.deepcopy(res)
    for c in spoilt["claims"].values():
        c["verdict"] = "fails"
    path = tmp_path / "results.json"
    path.write_text(json.dumps(spoilt))
    main([str(path)])
    _assert_same_claims(json.loads(path.read_text())["claims"], res["claims"])
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"case1": {}}))
    with pytest.raises(SystemExit):
        main([str(other)])
    err = capsys.readouterr().err
    assert str(other) in err and "not a results.json" in err, err
    assert json.loads(other.read_text()) == {"case1": {}}
