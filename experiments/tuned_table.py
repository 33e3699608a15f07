"""The tuned gains' scorecard: every docs/tuned/<label>.json against its controller's defaults on
fresh Case 2 draws, and the paper's law certified per bound set.

    python -m experiments.tuned_table --compare docs/compare/comparison.json --out docs/tuned

Reads the Case 2 rows of an ``experiments.compare`` run (entries labelled as the gains files,
plus ``CONTROLLER(default)`` from ``--with-defaults``) and evaluates, for each tuned gain set of a
controller with a stability constraint, the smallest relative margin of Eq. 17/52/62 (unsaturated
state) under each bound set of ``ftcjax.stability.BOUND_SETS``. Writes DIR/summary.json and
DIR/summary.md; ``render`` gives the README's three tables from summary.json (the third: every
tuned gain set's mean RMSE, CVaR95 and diverged count on each scenario of the compare run) (a test checks that the
README holds them as rendered).
"""

from __future__ import annotations

import argparse
import json
import os

import jax

import ftcjax
from ftcjax.cli import atomic_path, prepare_out, write_json
from ftcjax.stability import BOUND_SETS, margin_on

CERTIFIED = ("proposed", "proposed_band20", "proposed_full_envelope")     # the paper's law, one per bound set
BOUND_OF = {"proposed": "near_hover", "proposed_band20": "band20", "proposed_full_envelope": "full_envelope"}


def margins_of(controller, path):
    """{bound set: smallest margin} of the gains in ``path`` (None for a controller without a constraint)."""
    spec = ftcjax.get_controller(controller)
    if spec.constraint is None:
        return None
    g = spec.gains_cls.from_json(path) if path else spec.default_gains()
    return {b: margin_on(g, b) for b in BOUND_SETS}


def summarise(comparison):
    """summary.json's content from a comparison.json (dict)."""
    sc = comparison["scenarios"]["case2"]
    st = comparison["settings"]
    rows = []
    for e in st["entries"]:
        if e["gains_file"] is None:
            continue
        got, base = sc["entries"][e["label"]], sc["entries"][f"{e['controller']}(default)"]
        rows.append(dict(label=e["label"], controller=e["controller"], gains_file=e["gains_file"],
                         mean=got["rmse_mean"], cvar95=got["rmse_cvar95"], n_diverged=got["n_diverged"],
                         default_mean=base["rmse_mean"], default_cvar95=base["rmse_cvar95"],
                         default_diverged=base["n_diverged"],
                         change_pct=100 * (got["rmse_mean"] - base["rmse_mean"]) / base["rmse_mean"],
                         margins=margins_of(e["controller"], e["gains_file"])))
    paper = sc["entries"]["proposed(default)"]
    cert = [dict(label="paper's gains", bounds=None, mean=paper["rmse_mean"], cvar95=paper["rmse_cvar95"],
                 n_diverged=paper["n_diverged"], margins=margins_of("proposed", None), change_pct=0.0)]
    for r in rows:
        if r["label"] in CERTIFIED:
            cert.append(dict(label=r["label"], bounds=BOUND_OF[r["label"]], mean=r["mean"], cvar95=r["cvar95"],
                             n_diverged=r["n_diverged"], margins=r["margins"],
                             change_pct=100 * (r["mean"] - paper["rmse_mean"]) / paper["rmse_mean"]))
    labels = [r["label"] for r in rows]
    carry = {
        name: dict(
            n=v["n"],
            entries={
                lb: dict(
                    mean=v["entries"][lb]["rmse_mean"],
                    cvar95=v["entries"][lb]["rmse_cvar95"],
                    n_diverged=v["entries"][lb]["n_diverged"],
                )
                for lb in labels
                if lb in v["entries"]
            },
        )
        for name, v in comparison["scenarios"].items()
    }
    return dict(scenario="case2", n=sc["n"], seed=st["seed"], dt=st["dt"], precision=st["precision"],
                devices=st.get("devices"), tuned=rows, certification=cert, scenarios=carry)


def _m(v):
    return "-" if v is None else f"{v:+.3f}"


def render(summary):
    """The README's tables (markdown) from summary.json's content."""
    n = summary["n"]
    out = [
        f"| gains | mean RMSE (m) | CVaR95 (m) | diverged of {n} |"
        f" defaults: mean, CVaR95, diverged | change of the mean |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["tuned"]:
        out.append(
            f"| `{r['gains_file']}` | {r['mean']:.4f} | {r['cvar95']:.4f} | {r['n_diverged']} | "
            f"{r['default_mean']:.4f}, {r['default_cvar95']:.4f}, {r['default_diverged']} | {r['change_pct']:+.1f} % |"
        )
    out += ["", "| paper's law | tuned under | mean RMSE (m) | CVaR95 (m) | diverged | margin near hover | "
                "margin ±20 % band | margin full envelope | mean against the paper's gains |",
            "|---|---|---|---|---|---|---|---|---|"]
    for r in summary["certification"]:
        m = r["margins"] or {}
        out.append(f"| {r['label']} | {r['bounds'] or '(untuned)'} | {r['mean']:.4f} | {r['cvar95']:.4f} | "
                   f"{r['n_diverged']} | {_m(m.get('near_hover'))} | {_m(m.get('band20'))} | "
                   f"{_m(m.get('full_envelope'))} | {r['change_pct']:+.1f} % |")
    carry = summary.get("scenarios") or {}
    if carry:
        labels = [r["label"] for r in summary["tuned"]]
        out += ["", "| scenario (samples) | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
        for name, v in carry.items():
            cells = []
            for lb in labels:
                e = v["entries"].get(lb)
                cells.append("-" if e is None else f"{e['mean']:.3f} ({e['cvar95']:.3f})"
                             + (f", {e['n_diverged']} diverged" if e["n_diverged"] else ""))
            out.append(f"| {name} ({v['n']}) | " + " | ".join(cells) + " |")
    return "\n".join(out)


def pair_sentences(comparison):
    """The pair lines of docs/guide/baselines.md (paired mean-RMSE differences with their 95 % intervals) from a
    comparison.json (dict), one line per scenario."""
    def pair(sc, a, b, key="rmse_mean"):
        P = comparison["scenarios"][sc]["pairs"]
        k, sign = f"{a} - {b}", 1
        if k not in P:
            k, sign = f"{b} - {a}", -1
        x = P[k][key]
        lo, hi = sorted([sign * x["ci95"][0], sign * x["ci95"][1]])
        return f"{sign * x['diff']:+.4f} m [{lo:+.4f}, {hi:+.4f}]"
    lines = []
    for sc in [s for s in ("case2", "case1", "circle", "slalom") if s in comparison["scenarios"]]:
        parts = [f"proposed − {b}: {pair(sc, 'proposed', b)}" for b in ("bs", "se3", "px4", "apm")]
        parts.append(
            f"proposed_full_envelope − proposed(default): {pair(sc, 'proposed_full_envelope', 'proposed(default)')}"
        )
        parts.append(f"CVaR95 proposed − bs: {pair(sc, 'proposed', 'bs', 'rmse_cvar95')}")
        lines.append(f"- **{sc}** (mean RMSE differences, 95 % CI): " + "; ".join(parts) + ".")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--compare", default="docs/compare/comparison.json", help="an experiments.compare comparison.json")
    p.add_argument("--out", default="docs/tuned", help="output folder (default docs/tuned)")
    args = p.parse_args(argv)
    try:
        with open(args.compare) as fh:
            comparison = json.load(fh)
    except (OSError, ValueError) as e:
        p.error(f"--compare {args.compare}: {e}")
    if comparison.get("complete") is False:
        p.error(f"--compare {args.compare}: an interrupted comparison (complete: false); finish it with "
                f"python -m experiments.compare --resume {os.path.dirname(args.compare) or '.'}")
    if "case2" not in comparison.get("scenarios", {}):
        p.error(f"--compare {args.compare}: no case2 scenario in it")
    prepare_out(p, args.out, files=("summary.json", "summary.md"))
    jax.config.update("jax_enable_x64", True)
    summary = summarise(comparison)
    write_json(os.path.join(args.out, "summary.json"), summary)
    with atomic_path(os.path.join(args.out, "summary.md")) as tmp, open(tmp, "w") as fh:
        fh.write(render(summary) + "\n")
    print(render(summary))
    print(f"wrote {args.out}/summary.json, summary.md")


if __name__ == "__main__":
    main()
