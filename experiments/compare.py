"""Controllers side by side on the same held-out sampled scenarios, with paired bootstrap intervals.

    python -m experiments.compare --gains proposed=docs/tuned/proposed.json,se3=docs/tuned/se3.json \
        --with-defaults --samples 4096 --out results/compare
    python -m experiments.compare --entries paper=proposed,tuned=proposed:docs/tuned/proposed.json

Entries: ``--entries LABEL=CONTROLLER[:GAINS.json],...`` and/or ``--gains CONTROLLER=FILE,...``
(label = the controller), plus ``--with-defaults`` (each controller named there also with its
default gains, label ``CONTROLLER(default)``). Every entry flies the same samples: for each
scenario of ``--scenarios`` (case2, case1, circle, slalom, or a waypoint FILE.json), samples
0..N-1 of the sampler (``ScenarioRanges.paper()``, seed ``--seed``, default 2: training uses 0 and
validation 1) around that base, the exact controller at ``--dt``. ``--samples`` for the first
scenario, ``--samples-other`` for the rest.

Per entry and scenario: RMSE mean / p50 / p95 / p99, CVaR95 (mean of the worst 5 %), success rate
(no divergence, final error < ``--tol``), the fraction of time any input saturates, effort
(time-mean ||u - u_hover||^2). For every pair of entries the **paired** differences (the same
sample for both) of mean RMSE, p95, CVaR95 and success rate, with percentile-bootstrap 95 %
intervals (``--boot`` resamples of the samples); a ranking is claimed only where the interval
excludes 0. RMSE differences use the samples neither entry diverged on (the count is reported).

Writes DIR/comparison.json, DIR/comparison.md (the tables) and DIR/comparison.png (RMSE
distributions per scenario and entry). Durable as the sweep: each entry's scores are kept as they
finish (DIR/scores/, the sweep's checked chunks), one writer per folder (DIR/.lock), a fresh run
into a folder holding another comparison is refused unless ``--overwrite``; Ctrl-C and SIGTERM
write comparison.json of the finished scenarios (``"complete": false``) and exit 130 / 143, and
``--resume DIR`` continues with the saved settings, reusing every finished score.
"""

from __future__ import annotations

import itertools
import os
import re
import sys
import time

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import ftcjax
from ftcjax import metrics as M
from ftcjax import sweep
from ftcjax.cli import (
    Progress,
    Terminated,
    add_micro_batch_arg,
    add_plugin_arg,
    add_precision_arg,
    atomic_path,
    command_parser,
    file_system_errors,
    handle_sigterm,
    hold_folder,
    prepare_out,
    refuse_other_run,
    resumed_args,
    save_figure,
    scenario_from_arg,
    scenario_help,
    setup_precision,
    write_json,
)
from ftcjax.devices import device_summary
from ftcjax.sampling import ScenarioRanges
from ftcjax.scenarios import DURATIONS
from tuning import TRAIN_SIM

# The scenarios' own durations (ftcjax.scenarios.DURATIONS), except Case 2, scored over the tuning
# horizon (tuning.TRAIN_SIM, 20 s) on which the gains were tuned.
DURATION = {**DURATIONS, "case2": TRAIN_SIM.duration}
STATS = ("mean", "p50", "p95", "p99", "cvar95")
OUTPUTS = ("comparison.json", "comparison.md", "comparison.png")
KIND = "experiments.compare"


def parse_entries(p, entries, gains, defaults):
    """[(label, controller, gains file or None)] from the three flags, every label unique."""
    out = []
    for item in filter(None, (entries or "").split(",")):
        if "=" not in item:
            p.error(f"--entries: {item!r} is not LABEL=CONTROLLER[:FILE]")
        label, rhs = item.split("=", 1)
        ctrl, _, path = rhs.partition(":")
        out.append((label, ctrl, path or None))
    for item in filter(None, (gains or "").split(",")):
        if "=" not in item:
            p.error(f"--gains: {item!r} is not CONTROLLER=FILE")
        ctrl, path = item.split("=", 1)
        out.append((ctrl, ctrl, path))
    for ctrl in filter(None, (defaults or "").split(",")):
        out.append((f"{ctrl}(default)", ctrl, None))
    labels = [e[0] for e in out]
    if not out:
        p.error("give at least one entry (--entries, --gains or --with-defaults)")
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        p.error(f"entry labels must be unique, repeated: {dup}")
    return out


def bootstrap_paired(a, b, stat, n_boot=2000, seed=0, level=0.95):
    """Paired percentile bootstrap of stat(a) - stat(b) (a, b: per-sample values of the same
    samples): (estimate, low, high). The same resampled indices are used for a and b."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired samples must be equal-length 1-D arrays, got {a.shape} and {b.shape}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(n_boot, a.size))
    d = np.array([stat(a[i]) - stat(b[i]) for i in idx])
    q = (1 - level) / 2
    return float(stat(a) - stat(b)), float(np.quantile(d, q)), float(np.quantile(d, 1 - q))


def _stat_fns():
    return {"mean": np.mean, "p50": lambda v: np.percentile(v, 50), "p95": lambda v: np.percentile(v, 95),
            "p99": lambda v: np.percentile(v, 99), "cvar95": lambda v: float(M.cvar(np.asarray(v), 0.95))}


def summarise(res):
    """Per-entry statistics of one sweep (numpy per-sample arrays)."""
    f = _stat_fns()
    ok = ~res.metrics["diverged"]
    r = res.metrics["rmse"][ok]
    out = {f"rmse_{k}": (float(fn(r)) if r.size else None) for k, fn in f.items()}
    out.update(success_rate=float(np.mean(res.success)), n=int(ok.size), n_diverged=int((~ok).sum()),
               sat_any_fraction=float(np.mean(res.metrics["sat_any_fraction"][ok])) if ok.any() else None,
               effort=float(np.mean(res.metrics["effort"][ok])) if ok.any() else None)
    return out


def paired(ra, rb, n_boot, seed):
    """Paired differences a - b of one scenario: mean / p95 / CVaR95 RMSE and success rate."""
    f = _stat_fns()
    both = ~(ra.metrics["diverged"] | rb.metrics["diverged"])
    out = dict(n_paired=int(both.sum()), n_excluded=int((~both).sum()))
    if both.any():
        for k in ("mean", "p95", "cvar95"):
            est, lo, hi = bootstrap_paired(ra.metrics["rmse"][both], rb.metrics["rmse"][both], f[k], n_boot, seed)
            out[f"rmse_{k}"] = dict(diff=est, ci95=[lo, hi], excludes_0=bool(lo > 0 or hi < 0))
    est, lo, hi = bootstrap_paired(ra.success.astype(float), rb.success.astype(float), np.mean, n_boot, seed)
    out["success_rate"] = dict(diff=est, ci95=[lo, hi], excludes_0=bool(lo > 0 or hi < 0))
    return out


def verdict(d, la, lb):
    """One sentence for a pair's mean-RMSE difference (a - b)."""
    m = d.get("rmse_mean")
    if m is None:
        return f"{la} vs {lb}: no paired samples"
    lo, hi = m["ci95"]
    if not m["excludes_0"]:
        return f"{la} vs {lb}: no ranking (mean RMSE difference {m['diff']:+.4f} m, 95 % CI [{lo:+.4f}, {hi:+.4f}])"
    better = la if m["diff"] < 0 else lb
    return (f"{better} is better: mean RMSE {la} - {lb} = {m['diff']:+.4f} m (95 % CI [{lo:+.4f}, {hi:+.4f}])")


def tables(comp):
    lines = []
    for sc, block in comp["scenarios"].items():
        lines += [
            f"### {sc} ({block['n']} samples, {block['duration']:g} s, dt {comp['settings']['dt']:g} s)",
            "",
            "| entry | RMSE mean (m) | p50 | p95 | p99 | CVaR95 | success | diverged | any input saturated | effort |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for label, s in block["entries"].items():
            g = lambda k, s=s: "-" if s[k] is None else f"{s[k]:.4f}"  # noqa: E731
            sat = "-" if s["sat_any_fraction"] is None else f"{100 * s['sat_any_fraction']:.1f} %"
            lines.append(f"| {label} | {g('rmse_mean')} | {g('rmse_p50')} | {g('rmse_p95')} | {g('rmse_p99')} | "
                         f"{g('rmse_cvar95')} | {100 * s['success_rate']:.1f} % | {s['n_diverged']} | {sat} | "
                         f"{g('effort')} |")
        lines += [
            "",
            "| pair (a - b) | mean RMSE diff (95 % CI) | p95 diff (95 % CI) |"
            " CVaR95 diff (95 % CI) | success diff (95 % CI) |",
            "|---|---|---|---|---|",
        ]
        for key, d in block["pairs"].items():
            def c(k, d=d):
                if k not in d:
                    return "-"
                x = d[k]
                txt = f"{x['diff']:+.4f} [{x['ci95'][0]:+.4f}, {x['ci95'][1]:+.4f}]"
                return f"**{txt}**" if x["excludes_0"] else txt
            lines.append(f"| {key} | {c('rmse_mean')} | {c('rmse_p95')} | {c('rmse_cvar95')} | {c('success_rate')} |")
        lines += ["", "Bold: the 95 % interval excludes 0 (a ranking is claimed only there).", ""]
    return "\n".join(lines)


def figure(results, comp, path):
    matplotlib.use("Agg")
    scs = list(results)
    fig, axs = plt.subplots(1, len(scs), figsize=(4.8 * len(scs), 4.4), squeeze=False)
    for ax, sc in zip(axs[0], scs, strict=True):
        labels = list(results[sc])
        data = [results[sc][l].metrics["rmse"][~results[sc][l].metrics["diverged"]] for l in labels]
        ax.boxplot([d if d.size else np.zeros(1) for d in data], whis=(5, 95), showfliers=False)
        ax.scatter(range(1, len(labels) + 1), [float(np.mean(d)) if d.size else np.nan for d in data], marker="D",
                   color="C3", zorder=3, label="mean")
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=40, ha="right", fontsize=8)
        ax.set_yscale("log"), ax.set_ylabel("RMSE of ||P - P_d|| (m)")
        ax.set_title(f"{sc}: {comp['scenarios'][sc]['n']} samples (box 25-75 %, whiskers 5-95 %)", fontsize=9)
    axs[0, 0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)


def parse(argv=None):
    p = command_parser(__doc__)
    add_plugin_arg(p)
    p.add_argument("--out", default="results/compare", help="output folder (default results/compare)")
    p.add_argument("--entries", default=None, help="LABEL=CONTROLLER[:GAINS.json],...")
    p.add_argument("--gains", default=None, help="CONTROLLER=GAINS.json,... (label = the controller)")
    p.add_argument("--with-defaults", default=None, metavar="CONTROLLERS",
                   help="also these controllers with their default gains, label CONTROLLER(default)")
    p.add_argument("--scenarios", default="case2,case1,circle,slalom",
                   help="comma-separated; " + scenario_help() + " (default case2,case1,circle,slalom)")
    p.add_argument("--samples", type=int, default=4096, help="samples of the first scenario (default 4096)")
    p.add_argument("--samples-other", type=int, default=None, help="samples of the others (default --samples)")
    p.add_argument("--seed", type=int, default=2, help="sampler seed (default 2; training 0, validation 1)")
    p.add_argument("--dt", type=float, default=1e-3, help="step, s (default 1e-3)")
    p.add_argument("--duration", type=float, default=None, help="seconds for every scenario (default: 20, circle 26)")
    p.add_argument("--log-every", type=int, default=100, help="log decimation (default 100)")
    p.add_argument("--chunk", type=int, default=2048, help="samples per rollout call (default 2048)")
    add_micro_batch_arg(p)
    p.add_argument("--tol", type=float, default=0.5, help="success: final error below this, m (default 0.5)")
    p.add_argument("--boot", type=int, default=2000, help="bootstrap resamples (default 2000)")
    add_precision_arg(p, "float64")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the comparison saved in DIR with its settings (no other flag)")
    p.add_argument("--overwrite", action="store_true",
                   help="a fresh run into a folder holding another comparison replaces it (otherwise refused)")
    args = p.parse_args(argv)
    if args.resume:
        args = _resumed(p, args, argv)
    entries = parse_entries(p, args.entries, args.gains, args.with_defaults)
    for name in ("samples", "chunk", "log_every", "boot"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.samples_other is not None and args.samples_other < 1:
        p.error("--samples-other must be >= 1")
    if args.seed < 0 or not 0 < args.dt <= 0.01 or not args.tol > 0:
        p.error("--seed must be >= 0, --dt in (0, 0.01] s, --tol > 0")
    scen = [s for s in args.scenarios.split(",") if s]
    if not scen:
        p.error("--scenarios: give at least one")
    return p, args, entries, scen


def _resumed(p, args, argv):
    """The saved settings of the comparison in ``args.resume`` (``ftcjax.cli.resumed_args``)."""
    folder = args.resume
    args = resumed_args(p, args, argv, KIND)
    args.out, args.resume, args.overwrite = folder, folder, False
    return args


def _saved_settings(args):
    return {k: v for k, v in vars(args).items() if k not in ("resume", "overwrite")}


def scores_dir(out, i, scenario, label):
    """Where one entry's scores on one scenario are kept (the sweep's chunks)."""
    name = scenario if re.fullmatch(r"[A-Za-z0-9_.-]+", scenario) else "scenario"
    safe = lambda x: re.sub(r"[^A-Za-z0-9_.()-]", "_", x)  # noqa: E731
    return os.path.join(out, "scores", f"{i}_{safe(os.path.basename(name))}", safe(label))


def load_gains(p, entries, dtype):
    """{label: gains}: every gains file read and checked before anything is computed."""
    gains = {}
    for label, ctrl, path in entries:
        if ctrl not in ftcjax.CONTROLLERS:
            p.error(f"entry {label}: unknown controller {ctrl!r}; valid: {', '.join(sorted(ftcjax.CONTROLLERS))}")
        spec = ftcjax.get_controller(ctrl)
        try:
            gains[label] = spec.gains_cls.from_json(path, dtype) if path else spec.default_gains(dtype)
        except FileNotFoundError:
            p.error(f"entry {label}: {path}: no such file")
        except (OSError, ValueError, TypeError) as e:
            p.error(f"entry {label}: {e}")
    return gains


def configs(p, args, scen, entries, durations):
    """{(scenario, label): SimConfig}, each checked (an error names the flag)."""
    out = {}
    for s in scen:
        for label, ctrl, _ in entries:
            try:
                out[s, label] = ftcjax.simulate.validate_config(ftcjax.SimConfig(
                    dt=args.dt, duration=durations[s], log_every=args.log_every, controller=ctrl))
            except ValueError as e:
                p.error(str(e).replace("SimConfig.", "--").replace("log_every", "log-every"))
    return out


def score(args, s, n, entries, cfgs, gains, base, duration, i=0):
    """One scenario: every entry's sweep on the same draws (each kept under DIR/scores/ as it
    finishes, reused on --resume), summaries, pairs and verdicts."""
    res = {}
    prog = Progress(n * len(entries), f"{os.path.basename(s):>8}")
    for label, _ctrl, _ in entries:
        done0 = prog.n
        res[label] = sweep.run_sweep(cfgs[s, label], gains[label], n, args.seed, base, ScenarioRanges.paper(),
                                     chunk=args.chunk, success_tol=args.tol, micro_batch=args.micro_batch,
                                     progress=lambda d, tot, note, d0=done0: prog.update(d0 + d - prog.n, note),
                                     out_dir=scores_dir(args.out, i, s, label), resume=bool(args.resume))
    block = dict(n=n, duration=duration, micro_batch=next(iter(res.values())).info["micro_batch"],
                 entries={l: summarise(r) for l, r in res.items()}, pairs={}, verdicts=[])
    for (la, ra), (lb, rb) in itertools.combinations(res.items(), 2):
        d = paired(ra, rb, args.boot, args.seed)
        block["pairs"][f"{la} - {lb}"] = d
        block["verdicts"].append(verdict(d, la, lb))
    return res, block


@file_system_errors("experiments.compare")
def main(argv=None):
    """The command; returns its exit status (0 done, 130 Ctrl-C, 143 SIGTERM: resumable)."""
    p, args, entries, scen = parse(argv)
    dtype = setup_precision(args)


    gains = load_gains(p, entries, dtype)
    bases = {s: scenario_from_arg(p, s, dtype, "--scenarios") for s in scen}
    durations = {s: args.duration or DURATION.get(s, 20.0) for s in scen}
    cfgs = configs(p, args, scen, entries, durations)
    # every input is read and checked: now the folder
    prepare_out(p, args.out, files=OUTPUTS)
    hold_folder(p, args.out, "comparison")
    if not args.resume:
        refuse_other_run(p, args.out, args.overwrite, files=OUTPUTS + ("settings.json",), folders=("scores",))
        write_json(os.path.join(args.out, "settings.json"), dict(kind=KIND, settings=_saved_settings(args)))
    comp = dict(complete=False,
                settings=dict(_saved_settings(args), precision="float32" if args.float32 else "float64",
                              entries=[dict(label=l, controller=c, gains_file=f) for l, c, f in entries],
                              ranges_note="ScenarioRanges.paper() around each base scenario", **device_summary()),
                scenarios={})
    results = {}
    t0 = time.time()
    restore_sigterm = handle_sigterm()
    try:
        for i, s in enumerate(scen):
            n = args.samples if i == 0 or args.samples_other is None else args.samples_other
            results[s], comp["scenarios"][s] = score(args, s, n, entries, cfgs, gains, bases[s], durations[s], i)
            for v in comp["scenarios"][s]["verdicts"]:
                print(f"  {s}: {v}")
    except KeyboardInterrupt as e:
        terminated = isinstance(e, Terminated)
        comp["wall_s"] = time.time() - t0
        write_json(os.path.join(args.out, "comparison.json"), comp)
        sys.stderr.write(f"\n{'terminated (SIGTERM)' if terminated else 'interrupted'}: wrote "
                         f"{args.out}/comparison.json with the {len(comp['scenarios'])} finished scenario(s) "
                         f"(complete: false); the finished scores are kept; continue with "
                         f"python -m experiments.compare --resume {args.out}\n")
        return 143 if terminated else 130
    finally:
        restore_sigterm()
    comp["complete"] = True
    comp["wall_s"] = time.time() - t0
    write_json(os.path.join(args.out, "comparison.json"), comp)
    with atomic_path(os.path.join(args.out, "comparison.md")) as tmp, open(tmp, "w") as fh:
        fh.write(tables(comp))
    figure(results, comp, os.path.join(args.out, "comparison.png"))
    print(tables(comp))
    print(f"wrote {args.out}/comparison.json, comparison.md, comparison.png ({comp['wall_s']:.0f} s, "
          f"{jax.device_count()} devices)")
    return 0


if __name__ == "__main__":
    from ftcjax.cli import exit_now
    exit_now(main())
