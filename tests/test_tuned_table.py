"""The README's tuned-gains tables are rendered from the committed docs/tuned/summary.json (so they
cannot go stale), and the scorecard is computed from a compare run as documented."""

import json
import os

import pytest

from experiments.tuned_table import pair_sentences, render, summarise

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUMMARY = os.path.join(ROOT, "docs", "tuned", "summary.json")


def test_readme_holds_the_tables_of_summary_json():
    summary = json.load(open(SUMMARY))
    readme = open(os.path.join(ROOT, "README.md")).read()
    assert render(summary) in readme
    comparison = json.load(open(os.path.join(ROOT, "docs", "compare", "comparison.json")))
    guide = open(os.path.join(ROOT, "docs", "guide", "baselines.md")).read()
    assert pair_sentences(comparison) in guide         # the "Tuned against tuned" pair lines
    for r in summary["tuned"]:      # every committed tuned gains file is in the scorecard
        assert os.path.isfile(os.path.join(ROOT, r["gains_file"]))


def test_summarise_pairs_each_entry_with_its_defaults():
    """A two-entry comparison: the change is against the same controller's defaults, the
    certification table starts from the paper's gains, and margins are computed for the paper's
    law only (the baseline has no constraint)."""
    e = lambda m, c, d: dict(rmse_mean=m, rmse_cvar95=c, n_diverged=d)  # noqa: E731
    comp = dict(settings=dict(seed=2, dt=1e-3, precision="float64", entries=[
        dict(label="se3", controller="se3", gains_file="docs/tuned/se3.json"),
        dict(label="se3(default)", controller="se3", gains_file=None),
        dict(label="proposed(default)", controller="proposed", gains_file=None)]),
        scenarios=dict(case2=dict(n=8, entries={"se3": e(0.15, 0.3, 0), "se3(default)": e(0.2, 0.4, 1),
                                                 "proposed(default)": e(0.24, 0.41, 0)}),
                       circle=dict(n=4, entries={"se3": e(0.06, 0.1, 1)})))
    s = summarise(comp)
    assert len(s["tuned"]) == 1 and s["tuned"][0]["change_pct"] == pytest.approx(-25.0)
    assert s["tuned"][0]["margins"] is None
    assert s["certification"][0]["label"] == "paper's gains" and s["certification"][0]["margins"]["near_hover"] > 0
    assert "| `docs/tuned/se3.json` | 0.1500 | 0.3000 | 0 | 0.2000, 0.4000, 1 | -25.0 % |" in render(s)
    assert "| circle (4) | 0.060 (0.100), 1 diverged |" in render(s)


def test_the_near_crash_runs_table_is_the_json():
    """docs/tuning.md's table of the near-crash runs holds, row by row, the crash counts and the
    chosen iterates of the committed docs/near_crash_runs.json."""
    d = json.load(open(os.path.join(ROOT, "docs", "near_crash_runs.json")))
    doc = open(os.path.join(ROOT, "docs", "tuning.md")).read()
    for r in d["runs"]:
        cr = {v["step"]: v["val_diverged"] for v in r["validations"]}
        steps = "/".join(str(cr.get(k, "-")) for k in (20, 30, 40, 50))
        ch = r["chosen"]
        chosen = f"step {ch['step']}, {ch['val_rmse']:.4f} m, {ch['val_diverged']} crashed" if ch else \
            "(stopped at step 29)"
        assert f"| {r['controller']} | {r['terms']} | {steps} | {chosen} |" in doc, r["terms"]


def test_the_mixture_table_is_the_comparison():
    """docs/tuning.md's table of the mixture-tuned apm set holds the committed comparison's
    numbers (docs/compare/apm_mixture.json), and the gains file it scores is committed."""
    c = json.load(open(os.path.join(ROOT, "docs", "compare", "apm_mixture.json")))
    doc = open(os.path.join(ROOT, "docs", "tuning.md")).read()
    for s, blk in c["scenarios"].items():
        for lb in ("apm_mix", "apm"):
            e = blk["entries"][lb]
            assert f"| {e['rmse_mean']:.4f} | {e['rmse_cvar95']:.4f} | {e['n_diverged']} |" in doc, (s, lb)
    assert c["scenarios"]["circle"]["entries"]["apm_mix"]["n_diverged"] == 0
    assert os.path.isfile(os.path.join(ROOT, "docs", "tuned", "apm_mix.json"))


@pytest.mark.parametrize("name, pairs", [
    ("mixtures.json", (("proposed_mix", "proposed"), ("proposed_band20_mix", "proposed_band20"), ("se3_mix", "se3"))),
    ("mixtures_px4_full_envelope.json", (("px4_mix", "px4"), ("proposed_full_envelope_mix", "proposed_full_envelope"))),
])
def test_the_mixture_pairs_table_is_the_comparison(name, pairs):
    """docs/tuning.md's paired tables of the mixture sets against their Case-2-only sets hold the
    committed comparisons' paired differences and intervals (docs/compare/NAME, printed to 4
    decimals), and every set they score is a committed gains file."""
    c = json.load(open(os.path.join(ROOT, "docs", "compare", name)))
    doc = open(os.path.join(ROOT, "docs", "tuning.md")).read()
    f = lambda x: f"{x:+.4f}"  # noqa: E731
    for sc, blk in c["scenarios"].items():
        for a, b in pairs:
            m, cv = blk["pairs"][f"{a} - {b}"]["rmse_mean"], blk["pairs"][f"{a} - {b}"]["rmse_cvar95"]
            row = (f"| {sc} ({blk['n']}) | `{a}` − `{b}` | {f(m['diff'])} [{f(m['ci95'][0])}, {f(m['ci95'][1])}] | "
                   f"{f(cv['diff'])} [{f(cv['ci95'][0])}, {f(cv['ci95'][1])}] |")
            assert row in doc, row
    for e in c["settings"]["entries"]:
        assert os.path.isfile(os.path.join(ROOT, e["gains_file"])), e
