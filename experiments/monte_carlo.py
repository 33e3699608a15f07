"""Monte Carlo robustness sweep of one or more controllers over sampled scenarios.

    python -m experiments.monte_carlo --controllers proposed,bs,no_do --samples 10000 --out DIR
    python -m experiments.monte_carlo --controllers proposed --samples 100000 --float32 --out DIR

Scenarios: ``ftcjax.sampling.ScenarioRanges.paper()`` around Case 2 (default) or Case 1: wind
speed / direction / onset, gusts, Dryden turbulence, CoM offset, mass / inertia / kf / kq / Tr
multipliers, initial errors. Every controller sees the same samples (same seed).

Writes DIR/summary.json (per controller and metric: mean, std, p50, p90, p95, p99, CVaR95, max;
success rate = no divergence and final error < --tol), DIR/samples.npz (per-sample metrics and the
scenario parameters), DIR/worst.npz (full trajectories of the k worst and of the p50/p90/p99
samples), and PNGs: the error envelope over time, metric histograms, and a robustness map
(wind speed x mass multiplier -> success rate and p95 RMSE).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import ftcjax
from ftcjax import sweep
from ftcjax.cli import (
    Progress,
    Terminated,
    add_common_args,
    add_micro_batch_arg,
    add_sim_args,
    command_parser,
    file_system_errors,
    handle_sigterm,
    hold_folder,
    prepare_out,
    refuse_other_run,
    resolve_gains,
    resumed_args,
    save_figure,
    save_npz,
    scenario_from_arg,
    scenario_help,
    setup_precision,
    sim_config,
    write_json,
)
from ftcjax.devices import device_summary, init_multihost
from ftcjax.sampling import PARAM_NAMES, ScenarioRanges
from ftcjax.sweep import SweepSpec

KIND = "experiments.monte_carlo"          # what settings.json says this folder holds (ftcjax.cli.KINDS)


def parse(argv=None):
    p = command_parser(__doc__, epilog=False)
    add_common_args(p, "results/monte_carlo")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the sweep saved in DIR (its settings.json; finished chunks are reused, "
                        "the result equals an uninterrupted run); no other flag may be given")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the sweep already in --out (without it, a fresh sweep into a folder that holds "
                        "one is refused before anything is written)")
    p.add_argument("--controllers", default="proposed,bs,no_do",
                   help="comma-separated controller names (ftcjax.CONTROLLERS; default proposed,bs,no_do)")
    p.add_argument("--samples", type=int, default=10000, help="number of sampled scenarios (default 10000)")
    p.add_argument("--scenario", default="case2", help=scenario_help() + " (default case2)")
    add_sim_args(p, duration=20.0, dt=1e-3, log_every=100)
    p.add_argument("--chunk", type=int, default=2048, help="samples per rollout call (default 2048)")
    add_micro_batch_arg(p)
    p.add_argument("--seed", type=int, default=0, help="sample stream seed, >= 0 (default 0)")
    p.add_argument("--tol", type=float, default=0.5, help="success: final position error below this, m (default 0.5)")
    p.add_argument(
        "--keep-worst", type=int, default=8, help="full trajectories kept for the k worst samples (default 8)"
    )
    p.add_argument("--no-turbulence", action="store_true", help="sample without Dryden turbulence")
    p.add_argument("--n-turb", type=int, default=None,
                   help="cosines per axis of the Dryden synthesis, 0..512 (default: ScenarioRanges.paper(), 16)")
    p.add_argument("--sensor-noise", type=float, default=0.0,
                   help="sensor noise and bias at this multiple of ScenarioRanges.sensing()'s typical "
                        "motion-capture + IMU level (default 0: the controller sees the true state)")
    p.add_argument("--delay", type=int, default=0, help="sensor delay up to this many whole steps (default 0)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="run as one of several processes (jax.distributed): process 0's address; give "
                        "--num-processes and --process-id too. Every process runs the same command; process 0 "
                        "writes the results")
    p.add_argument("--num-processes", type=int, default=1, help="processes in a multi-process run (default 1)")
    p.add_argument("--process-id", type=int, default=0, help="this process's id, 0 .. --num-processes - 1")
    p.add_argument("--faults", type=float, default=0.0,
                   help="probability that a sample loses effectiveness on one motor (uniform 0.5-1 from an "
                        "onset in 5-15 s; default 0)")
    args = p.parse_args(argv)
    if args.resume:
        folder = args.resume
        args = resumed_args(p, args, argv, KIND)   # its --plugin modules imported again
        args.out, args.resume = folder, True
    else:
        args.resume = False
    for name in ("samples", "chunk", "log_every", "keep_worst"):
        if getattr(args, name) < (0 if name == "keep_worst" else 1):
            p.error(f"--{name.replace('_', '-')} must be >= {0 if name == 'keep_worst' else 1}")
    if args.seed < 0:
        p.error("--seed must be >= 0")
    if args.n_turb is not None and not 0 <= args.n_turb <= 512:
        p.error("--n-turb must be in 0..512")
    if args.coordinator and not (args.num_processes >= 1 and 0 <= args.process_id < args.num_processes):
        p.error("--process-id must be in 0 .. --num-processes - 1")
    if not args.sensor_noise >= 0 or not 0 <= args.delay <= 1000 or not 0 <= args.faults <= 1:
        p.error("--sensor-noise must be >= 0, --delay in 0..1000 steps, --faults in [0, 1]")
    if not (0 < args.dt <= 0.01):
        p.error("--dt must be in (0, 0.01] s")
    if not args.tol > 0:
        p.error("--tol must be > 0")
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if not names:
        p.error("--controllers: give at least one controller name")
    return p, args, names


def _stats_line(name, stats, wall=None, sps=None):
    r = stats["rmse"]
    return (f"{name}: success {stats['success_rate']:.4f}, diverged {stats['n_diverged']}, RMSE mean "
            f"{r['mean'] if r else float('nan'):.4f} m p95 {r['p95'] if r else float('nan'):.4f} m"
            + (f"; {wall:.1f} s, {sps:.1f} samples/s" if wall is not None else ""))


@file_system_errors("experiments.monte_carlo")
def main(argv=None):
    p, args, names = parse(argv)
    writer = args.process_id == 0
    if writer:
        prepare_out(p, args.out, files=("summary.json", "samples.npz", "settings.json"))
        hold_folder(p, args.out)                                   # one writer per folder
        if not args.resume:
            refuse_other_run(p, args.out, args.overwrite, files=("settings.json", "summary.json", "samples.npz"),
                             folders=("chunks",))
    restore_sigterm = handle_sigterm()
    try:
        return _run(p, args, names, writer)
    finally:
        restore_sigterm()


def ranges_of(args):
    """The ScenarioRanges the flags describe."""

    ranges = ScenarioRanges.sensing(args.sensor_noise, delay=(0, args.delay)) \
        if (args.sensor_noise > 0 or args.delay > 0) else ScenarioRanges.paper()
    if args.faults > 0:
        ranges = dataclasses.replace(ranges, fault_prob=args.faults)
    if args.n_turb is not None:
        ranges = dataclasses.replace(ranges, n_turb=args.n_turb)
    if args.no_turbulence:
        ranges = dataclasses.replace(ranges, n_turb=0)
    return ranges


def sweep_one(args, name, cfg, gains, spec, writer):
    """One controller's sweep (``spec``: the ``SweepSpec``), its statistics (printed), its worst
    samples' trajectories saved."""
    prog = Progress(args.samples, f"{name:>10}")
    t0 = time.time()
    res = sweep.run_sweep(cfg, gains, spec, progress=lambda d, n, note: prog.update(d - prog.n, note),
                          out_dir=os.path.join(args.out, "chunks", name), resume=args.resume)
    stats = sweep.statistics(res)
    stats.update(wall_s=time.time() - t0, samples_per_s=res.info["samples_per_s"],
                 sample_steps_per_s=res.info["sample_steps_per_s"], complete=True,
                 resumed_chunks=res.info["resumed_chunks"], micro_batch=res.info["micro_batch"])
    print(_stats_line(name, stats, res.info["wall_s"], res.info["samples_per_s"]), flush=True)
    _save_worst(args, name, res, cfg, gains, writer)
    return res, stats


def partial_stats(args, name, cfg, gains, spec):
    """What an interrupted controller's finished chunks say (None if none finished)."""
    part = sweep.load_partial(os.path.join(args.out, "chunks", name), cfg, gains, spec)
    if part is None:
        return None
    return dict(sweep.statistics(part), complete=False, n_done=part.info["n_done"])


def write_summary(args, summary, interrupted):
    try:
        write_json(os.path.join(args.out, "summary.json"), summary)
    except OSError as e:               # a full disk while interrupted: say so once (the chunks are kept)
        if not interrupted:
            raise
        sys.stderr.write(f"could not write {e.filename or args.out}: {e.strerror or e}\n")


def _run(p, args, names, writer):
    dtype = setup_precision(args)
    if args.coordinator:
        init_multihost(args.coordinator, args.num_processes, args.process_id)



    bad = [c for c in names if c not in ftcjax.CONTROLLERS]
    if bad:
        p.error(f"--controllers: unknown {bad}; valid: {', '.join(sorted(ftcjax.CONTROLLERS))}")
    gains_of = resolve_gains(p, args.gains, names, dtype)          # every input read before computing
    ranges = ranges_of(args)
    spec = SweepSpec(n=args.samples, seed=args.seed, base=scenario_from_arg(p, args.scenario, dtype), ranges=ranges,
                     chunk=args.chunk, success_tol=args.tol, micro_batch=args.micro_batch)
    cfgs = {c: sim_config(p, args, controller=c) for c in names}
    settings = {k: v for k, v in vars(args).items() if k not in ("resume", "coordinator", "process_id", "overwrite")}
    if not args.resume and writer:
        write_json(os.path.join(args.out, "settings.json"), dict(kind=KIND, settings=settings))
    summary = {"complete": False, "settings": dict(settings, precision="float32" if args.float32 else "float64",
                                                   ranges=dataclasses.asdict(ranges), **device_summary()),
               "controllers": {}}
    results, current, terminated = {}, None, False
    try:
        for name in names:
            current = name
            results[name], summary["controllers"][name] = sweep_one(
                args, name, cfgs[name], gains_of[name], spec, writer
            )
        current = None
    except KeyboardInterrupt as e:
        terminated = isinstance(e, Terminated)
        sys.stderr.write(f"\n{'terminated (SIGTERM)' if terminated else 'interrupted'}: writing the partial "
                         "summary of the finished chunks\n")
    finally:
        if current is not None and (st := partial_stats(args, current, cfgs[current], gains_of[current], spec)):
            summary["controllers"][current] = st
        summary["complete"] = current is None and len(results) == len(names)
        if writer:
            write_summary(args, summary, current is not None)
    if not summary["complete"]:
        print(f"wrote the partial {args.out}/summary.json (complete: false); continue with "
              f"python -m experiments.monte_carlo --resume {args.out}")
        return 143 if terminated else 130
    if not writer:
        return 0
    save_npz(os.path.join(args.out, "samples.npz"), True, param_names=np.asarray(PARAM_NAMES),
                        params=results[names[0]].params,
                        **{f"{c}_{k}": v for c, r in results.items() for k, v in r.metrics.items()},
                        **{f"{c}_success": r.success for c, r in results.items()})
    figures(results, args)
    print(f"wrote {args.out}/summary.json, samples.npz, worst_*.npz, mc_*.png")
    return 0


def _save_worst(args, name, res, cfg, gains, writer=True):
    worst, quant = list(res.worst(args.keep_worst)), res.quantile_samples()
    idx = worst + list(quant.values())
    if not idx:
        return
    logs = sweep.resimulate(cfg, gains, idx, sweep=res.spec)     # every process (collectives)
    if not writer:
        return
    save_npz(os.path.join(args.out, f"worst_{name}.npz"), True, index=np.asarray(idx),
                        t=np.asarray(logs.t[0]), pos=np.asarray(logs.state.pos_w),
                        ref=np.asarray(logs.ref_pos), u_sat=np.asarray(logs.u_sat),
                        diverged=np.asarray(logs.diverged),
                        labels=np.asarray([f"worst{i}" for i in range(len(worst))] + [f"p{q}" for q in quant]))


def figures(results, args):
    matplotlib.use("Agg")


    # error envelope
    fig, ax = plt.subplots(figsize=(8, 4))
    for i, (name, r) in enumerate(results.items()):
        ok = ~r.metrics["diverged"]
        if not ok.any():
            continue
        e = r.err[ok]
        lo, med, hi = np.percentile(e, [5, 50, 95], axis=0)
        ax.fill_between(r.t, lo, hi, color=f"C{i}", alpha=0.2)
        ax.plot(r.t, med, color=f"C{i}", label=f"{name} (median, 5-95 %)")
    ax.set_yscale("log"), ax.set_xlabel("t (s)"), ax.set_ylabel("||P - P_d|| (m)")
    ax.set_title(f"{args.samples} sampled {args.scenario} scenarios (dt {args.dt} s)")
    ax.legend(), fig.tight_layout(), save_figure(fig, os.path.join(args.out, "mc_envelope.png"), dpi=130)
    plt.close(fig)
    # histograms
    fig, axs = plt.subplots(1, 4, figsize=(14, 3.4))
    for ax, metric in zip(axs, ("rmse", "max_error", "final_error", "sat_any_fraction"), strict=True):
        for i, (name, r) in enumerate(results.items()):
            v = r.metrics[metric][~r.metrics["diverged"]]
            if v.size:
                ax.hist(v, bins=60, histtype="step", color=f"C{i}", label=name, log=True)
        ax.set_xlabel(metric + (" (m)" if "error" in metric or metric == "rmse" else ""))
    axs[0].legend(), fig.tight_layout(), save_figure(fig, os.path.join(args.out, "mc_histograms.png"), dpi=130)
    plt.close(fig)
    # robustness map: wind speed x mass multiplier
    iw, im = PARAM_NAMES.index("wind_speed"), PARAM_NAMES.index("mass")
    fig, axs = plt.subplots(2, len(results), figsize=(4.2 * len(results), 7), squeeze=False)
    for j, (name, r) in enumerate(results.items()):
        w, m = r.params[:, iw], r.params[:, im]
        be = (np.linspace(w.min(), w.max() + 1e-9, 9), np.linspace(m.min(), m.max() + 1e-9, 9))
        cnt, _, _ = np.histogram2d(w, m, bins=be)
        suc, _, _ = np.histogram2d(w, m, bins=be, weights=r.success.astype(float))
        rate = np.where(cnt > 0, suc / np.maximum(cnt, 1), np.nan)
        p95 = np.full_like(rate, np.nan)
        iw_b, im_b = np.digitize(w, be[0]) - 1, np.digitize(m, be[1]) - 1
        for a in range(rate.shape[0]):
            for b in range(rate.shape[1]):
                sel = (iw_b == a) & (im_b == b) & ~r.metrics["diverged"]
                if sel.sum() >= 5:
                    p95[a, b] = np.percentile(r.metrics["rmse"][sel], 95)
        for row, (val, lab, cmap) in enumerate(((rate, "success rate", "RdYlGn"), (p95, "p95 RMSE (m)", "viridis"))):
            ax = axs[row, j]
            pc = ax.pcolormesh(be[0], be[1], val.T, cmap=cmap, **({"vmin": 0, "vmax": 1} if row == 0 else {}))
            fig.colorbar(pc, ax=ax, label=lab)
            ax.set_xlabel("wind speed (m/s)"), ax.set_ylabel("mass multiplier"), ax.set_title(name)
    fig.tight_layout(), save_figure(fig, os.path.join(args.out, "mc_robustness_map.png"), dpi=130)
    plt.close(fig)
    # motor faults: success rate against the remaining effectiveness of the faulted motor
    im, ie = PARAM_NAMES.index("fault_motor"), PARAM_NAMES.index("fault_eff")
    if any((r.params[:, im] >= 0).any() for r in results.values()):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for i, (name, r) in enumerate(results.items()):
            hit = r.params[:, im] >= 0
            e = r.params[hit, ie]
            edges = np.linspace(e.min(), e.max() + 1e-9, 7)
            b = np.digitize(e, edges) - 1
            rate = [r.success[hit][b == j].mean() if (b == j).sum() else np.nan for j in range(len(edges) - 1)]
            ax.plot(0.5 * (edges[1:] + edges[:-1]), rate, "o-", color=f"C{i}",
                    label=f"{name} (healthy: {100 * r.success[~hit].mean():.0f} %)" if (~hit).any() else name)
        ax.set_xlabel("effectiveness of the faulted motor"), ax.set_ylabel("success rate (final error < tol)")
        ax.set_ylim(-0.02, 1.02), ax.legend(fontsize=8)
        ax.set_title(f"motor faults: {args.samples} samples, fault probability {args.faults}", fontsize=9)
        fig.tight_layout(), save_figure(fig, os.path.join(args.out, "mc_faults.png"), dpi=130)
        plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())


def faults_table(summary: dict) -> str:
    """The sensing-and-faults table of docs/guide/sweeps.md from a summary.json whose sweep sampled faults."""
    rows = ["| controller | success | diverged | RMSE mean (m) | p95 | success, no fault | "
            f"success, motor at ≤ {round(100 * next(iter(summary['controllers'].values()))['faults']['eff_max'])} % |",
            "|---|---|---|---|---|---|---|"]
    for name, s in summary["controllers"].items():
        f = s["faults"]
        rows.append(f"| {name} | {100 * s['success_rate']:.1f} % | {s['n_diverged']} | {s['rmse']['mean']:.3f} | "
                    f"{s['rmse']['p95']:.3f} | {100 * f['healthy']['success_rate']:.1f} % | "
                    f"{100 * f['faulted_below']['success_rate']:.1f} % ({f['faulted_below']['n']} samples) |")
    return "\n".join(rows)
