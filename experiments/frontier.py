"""The price of certification: how the best tuned tracking of the paper's law changes as the
thrust band its stability conditions are certified on widens.

    python -m experiments.frontier --out docs      # ~4 min on 2 cores: docs/frontier.json, docs/frontier.png

One tuned set per bound set (near hover, +-10 %, +-20 %, +-40 %, the full envelope), each from the
same tuner command and budget (docs/tuning.md, "The price of certification"), is

* **verified**: every condition of Eq. 17/52/62 (unsaturated state) holds with a positive
  margin under its own bound set; a set that does not verify is refused, not plotted;
* **scored** on the same fresh Case 2 draws (sampler seed ``--seed``, default 2: neither training
  (0) nor validation (1) saw them; ``--samples``; the exact controller at dt ``--dt``, 20 s,
  float64 unless ``--float32``) with the paper's gains beside them: mean RMSE, CVaR95, crashes,
  and the paired difference of the mean against the paper's gains with a bootstrap 95 % interval.

Writes DIR/frontier.json and DIR/frontier.png; ``render`` gives the README's table from
frontier.json (a test checks that the README holds it as rendered).
"""

from __future__ import annotations

import os
import sys

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import ftcjax
from experiments.compare import paired, summarise
from ftcjax import sweep
from ftcjax.cli import (
    add_precision_arg,
    command_parser,
    file_system_errors,
    prepare_out,
    save_figure,
    setup_precision,
    write_json,
)
from ftcjax.sampling import ScenarioRanges
from ftcjax.stability import margin_on

# The certified sets, narrowest band first: (bound set, its half-width as a fraction of hover
# thrust; None for the full envelope, gains file).
SETS = (("near_hover", 0.0, "docs/tuned/proposed.json"), ("band10", 0.1, "docs/tuned/proposed_band10.json"),
        ("band20", 0.2, "docs/tuned/proposed_band20.json"), ("band40", 0.4, "docs/tuned/proposed_band40.json"),
        ("full_envelope", None, "docs/tuned/proposed_full_envelope.json"))
LABEL = {"near_hover": "near hover", "band10": "±10 %", "band20": "±20 %", "band40": "±40 %",
         "full_envelope": "full envelope"}


def _score(cfg, gains, n, seed, chunk):
    """One gain set's sweep on the fresh draws (``ftcjax.sweep``)."""
    return sweep.run_sweep(cfg, gains, n, seed, ftcjax.Scenario.case2(), ScenarioRanges.paper(), chunk=chunk)


def frontier(sets, n, seed, dt, chunk=2048, n_boot=2000, progress=True):
    """frontier.json's content: each set verified on its band and scored with the paper's gains
    on the same draws."""

    cfg = ftcjax.SimConfig(dt=dt, duration=20.0, log_every=100, controller="proposed")
    paper = ftcjax.Gains.paper()
    loaded = []
    for bounds, width, path in sets:
        g = ftcjax.Gains.from_json(path)
        m = margin_on(g, bounds)
        if not m > 0:
            raise ValueError(f"{path}: its smallest margin under {bounds} is {m:+.4f}, not > 0: it is not certified "
                             "on that band, so it is no point of the frontier")
        loaded.append((bounds, width, path, g, m))
    if progress:
        sys.stderr.write(f"scoring the paper's gains and {len(loaded)} certified sets on {n} fresh Case 2 draws\n")
    ref = _score(cfg, paper, n, seed, chunk)
    rows = [dict(bounds=None, label="paper's gains", gains_file=None,
                 **{k: v for k, v in summarise(ref).items() if k in ("rmse_mean", "rmse_cvar95", "n_diverged")},
                 margins={b: margin_on(paper, b) for b, _, _ in sets})]
    for bounds, width, path, g, m in loaded:
        res = _score(cfg, g, n, seed, chunk)
        d = paired(res, ref, n_boot, seed)["rmse_mean"]
        row = dict(bounds=bounds, band=width, label=LABEL[bounds], gains_file=path, margin_on_band=m,
                   **{k: v for k, v in summarise(res).items() if k in ("rmse_mean", "rmse_cvar95", "n_diverged")},
                   diff_vs_paper=d["diff"], diff_ci95=d["ci95"],
                   change_pct=100 * d["diff"] / rows[0]["rmse_mean"])
        rows.append(row)
        if progress:
            sys.stderr.write(f"  {LABEL[bounds]:>13}: mean {row['rmse_mean']:.4f} m, "
                             f"CVaR95 {row['rmse_cvar95']:.4f} m, "
                             f"{row['n_diverged']} crashed, {row['change_pct']:+.1f} % against the paper's gains\n")
    return dict(scenario="case2", n=n, seed=seed, dt=dt, duration=20.0,
                precision="float64" if np.asarray(paper.K_P).dtype == np.float64 else "float32",
                state="unsaturated", rows=rows)


def render(fr):
    """The README's table (markdown) from frontier.json's content."""
    out = [f"| certified on | gains | mean RMSE (m) | CVaR95 (m) | crashed of {fr['n']} | margin on its band | "
           "mean against the paper's gains (95 % CI) |", "|---|---|---|---|---|---|---|"]
    for r in fr["rows"]:
        if r["bounds"] is None:
            out.append(f"| (uncertified) | paper's gains | {r['rmse_mean']:.4f} | {r['rmse_cvar95']:.4f} | "
                       f"{r['n_diverged']} | - | - |")
            continue
        lo, hi = r["diff_ci95"]
        out.append(f"| {r['label']} | `{r['gains_file']}` | {r['rmse_mean']:.4f} | {r['rmse_cvar95']:.4f} | "
                   f"{r['n_diverged']} | {r['margin_on_band']:+.3f} | {r['change_pct']:+.1f} % "
                   f"([{lo:+.4f}, {hi:+.4f}] m) |")
    return "\n".join(out)


def figure(fr, path):
    matplotlib.use("Agg")
    rows = [r for r in fr["rows"] if r["bounds"] is not None]
    paper = fr["rows"][0]
    x = list(range(len(rows)))
    fig, ax = plt.subplots(figsize=(7.2, 4.0))
    ax.plot(x, [r["rmse_mean"] for r in rows], "o-", color="C0", label="tuned and certified: mean RMSE")
    ax.plot(x, [r["rmse_cvar95"] for r in rows], "s--", color="C1", label="tuned and certified: CVaR95")
    ax.axhline(paper["rmse_mean"], color="C0", lw=0.8, ls=":", label="paper's gains (uncertified): mean")
    ax.axhline(paper["rmse_cvar95"], color="C1", lw=0.8, ls=":", label="paper's gains: CVaR95")
    for xi, r in zip(x, rows, strict=True):       # the mean's 95 % interval, from the paired difference's
        lo, hi = (paper["rmse_mean"] + d for d in r["diff_ci95"])
        ax.errorbar(xi, r["rmse_mean"], yerr=[[max(r["rmse_mean"] - lo, 0.0)], [max(hi - r["rmse_mean"], 0.0)]],
                    color="C0", capsize=3, lw=0, elinewidth=1)
    ax.set_xticks(x, [r["label"] for r in rows])
    ax.set_xlabel("thrust band the stability conditions (Eq. 17/52/62) are certified on")
    ax.set_ylabel("position RMSE on fresh Case 2 draws (m)")
    ax.set_title(f"The price of certification ({fr['n']} draws, seed {fr['seed']}, {fr['precision']}, dt {fr['dt']} s)",
                 fontsize=10)
    ax.set_ylim(top=1.12 * max(paper["rmse_cvar95"], max(r["rmse_cvar95"] for r in rows)))
    ax.legend(fontsize=8, loc="upper center", ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)


@file_system_errors("experiments.frontier")
def main(argv=None):
    p = command_parser(__doc__)
    p.add_argument("--out", default="docs", help="output folder (default docs)")
    p.add_argument("--samples", type=int, default=2048, help="fresh Case 2 draws (default 2048)")
    p.add_argument("--seed", type=int, default=2, help="sampler seed (default 2; training 0, validation 1)")
    p.add_argument("--dt", type=float, default=1e-3, help="step, s (default 1e-3)")
    p.add_argument("--boot", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--sets", default=None, metavar="BOUNDS=FILE,...",
                   help="the certified sets (default: docs/tuned/proposed{,_band10,_band20,_band40,"
                        "_full_envelope}.json)")
    add_precision_arg(p, "float64")
    args = p.parse_args(argv)
    if args.samples < 1 or args.boot < 1 or args.seed < 0 or not 0 < args.dt <= 0.01:
        p.error("--samples and --boot must be >= 1, --seed >= 0, --dt in (0, 0.01] s")
    sets = SETS
    if args.sets:
        given = dict(item.split("=", 1) for item in args.sets.split(",") if "=" in item)
        bad = sorted(set(given) - {b for b, _, _ in SETS})
        if bad or not given:
            p.error(f"--sets: bound sets must be among {[b for b, _, _ in SETS]}, got {sorted(given) or args.sets}")
        sets = tuple((b, w, given[b]) for b, w, _ in SETS if b in given)
    for _, _, path in sets:
        if not os.path.isfile(path):
            p.error(f"--sets: {path}: no such file")
    prepare_out(p, args.out, files=("frontier.json", "frontier.png"))
    setup_precision(args)
    try:
        fr = frontier(sets, args.samples, args.seed, args.dt, n_boot=args.boot)
    except ValueError as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    write_json(os.path.join(args.out, "frontier.json"), fr)
    figure(fr, os.path.join(args.out, "frontier.png"))
    print(render(fr))
    print(f"wrote {args.out}/frontier.json, frontier.png")
    return 0


if __name__ == "__main__":
    from ftcjax.cli import exit_now
    exit_now(main())
