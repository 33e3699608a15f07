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

import argparse
import os
import sys
import time

from experiments.common import Progress, add_common_args, load_gains, setup_precision, write_json


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, "results/monte_carlo")
    p.add_argument("--controllers", default="proposed,bs,no_do",
                   help="comma-separated controller names (ftcjax.CONTROLLERS; default proposed,bs,no_do)")
    p.add_argument("--samples", type=int, default=10000, help="number of sampled scenarios (default 10000)")
    p.add_argument("--scenario", choices=("case2", "case1"), default="case2", help="base scenario (default case2)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    p.add_argument("--dt", type=float, default=1e-3, help="step, s (default 1e-3)")
    p.add_argument("--log-every", type=int, default=100, help="log decimation (default 100: 0.1 s at dt 1 ms)")
    p.add_argument("--chunk", type=int, default=2048, help="samples per rollout call (default 2048)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tol", type=float, default=0.5, help="success: final position error below this, m (default 0.5)")
    p.add_argument("--keep-worst", type=int, default=8, help="full trajectories kept for the k worst samples (default 8)")
    p.add_argument("--no-turbulence", action="store_true", help="sample without Dryden turbulence")
    p.add_argument("--n-turb", type=int, default=None,
                   help="cosines per axis of the Dryden synthesis (default: ScenarioRanges.paper(), 16)")
    args = p.parse_args(argv)
    for name in ("samples", "chunk", "log_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if not (0 < args.dt <= 0.01):
        p.error("--dt must be in (0, 0.01] s")
    if args.duration <= 0:
        p.error("--duration must be > 0")
    if args.tol <= 0:
        p.error("--tol must be > 0")
    steps = round(args.duration / args.dt)
    if abs(steps * args.dt - args.duration) > 1e-9 * args.duration or steps % args.log_every:
        p.error(f"--duration must be a multiple of --dt x --log-every ({args.dt * args.log_every} s)")
    return p, args


def main(argv=None):
    p, args = parse(argv)
    dtype = setup_precision(args)
    import dataclasses
    import jax
    import numpy as np
    import ftcjax
    from ftcjax import sweep
    from ftcjax.sampling import PARAM_NAMES, ScenarioRanges

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in names if c not in ftcjax.CONTROLLERS]
    if bad:
        p.error(f"unknown controller(s) {bad}; valid: {', '.join(sorted(ftcjax.CONTROLLERS))}")
    base = (ftcjax.Scenario.case2 if args.scenario == "case2" else ftcjax.Scenario.case1)(dtype)
    ranges = ScenarioRanges.paper()
    if args.n_turb is not None:
        ranges = dataclasses.replace(ranges, n_turb=args.n_turb)
    if args.no_turbulence:
        ranges = dataclasses.replace(ranges, n_turb=0)
    os.makedirs(args.out, exist_ok=True)
    results, summary = {}, {"settings": dict(vars(args), precision="float32" if args.float32 else "float64",
                                             devices=jax.device_count(), platform=jax.default_backend(),
                                             ranges=dataclasses.asdict(ranges)), "controllers": {}}
    for name in names:
        spec = ftcjax.get_controller(name)
        gains = load_gains(ftcjax, name, args.gains, dtype)
        cfg = ftcjax.SimConfig(dt=args.dt, duration=args.duration, controller=name, log_every=args.log_every)
        prog = Progress(args.samples, f"{name:>10}")
        t0 = time.time()
        res = sweep.run_sweep(cfg, gains, args.samples, args.seed, base, ranges, chunk=args.chunk,
                              success_tol=args.tol, progress=lambda d, n, note: prog.update(d - prog.n, note))
        stats = sweep.statistics(res)
        stats.update(wall_s=time.time() - t0, samples_per_s=res.info["samples_per_s"],
                     sample_steps_per_s=res.info["sample_steps_per_s"])
        summary["controllers"][name] = stats
        results[name] = res
        print(f"{name}: success {stats['success_rate']:.4f}, diverged {stats['n_diverged']}, "
              f"RMSE mean {stats['rmse']['mean'] if stats['rmse'] else float('nan'):.4f} m "
              f"p95 {stats['rmse']['p95'] if stats['rmse'] else float('nan'):.4f} m; "
              f"{res.info['wall_s']:.1f} s, {res.info['samples_per_s']:.1f} samples/s", flush=True)
        worst, quant = list(res.worst(args.keep_worst)), res.quantile_samples()
        idx = worst + list(quant.values())
        if idx:
            logs = sweep.resimulate(cfg, gains, idx, args.seed, base, ranges)
            np.savez_compressed(os.path.join(args.out, f"worst_{name}.npz"), index=np.asarray(idx),
                                t=np.asarray(logs.t[0]), pos=np.asarray(logs.state.pos_w),
                                ref=np.asarray(logs.ref_pos), u_sat=np.asarray(logs.u_sat),
                                diverged=np.asarray(logs.diverged),
                                labels=np.asarray([f"worst{i}" for i in range(len(worst))]
                                                  + [f"p{q}" for q in quant]))
    write_json(os.path.join(args.out, "summary.json"), summary)
    np.savez_compressed(os.path.join(args.out, "samples.npz"), param_names=np.asarray(PARAM_NAMES),
                        params=results[names[0]].params,
                        **{f"{c}_{k}": v for c, r in results.items() for k, v in r.metrics.items()},
                        **{f"{c}_success": r.success for c, r in results.items()})
    figures(results, args)
    print(f"wrote {args.out}/summary.json, samples.npz, worst_*.npz, mc_*.png")


def figures(results, args):
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ftcjax.sampling import PARAM_NAMES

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
    ax.legend(), fig.tight_layout(), fig.savefig(os.path.join(args.out, "mc_envelope.png"), dpi=130)
    plt.close(fig)
    # histograms
    fig, axs = plt.subplots(1, 4, figsize=(14, 3.4))
    for ax, metric in zip(axs, ("rmse", "max_error", "final_error", "sat_fraction")):
        for i, (name, r) in enumerate(results.items()):
            v = r.metrics[metric][~r.metrics["diverged"]]
            if v.size:
                ax.hist(v, bins=60, histtype="step", color=f"C{i}", label=name, log=True)
        ax.set_xlabel(metric + (" (m)" if "error" in metric or metric == "rmse" else ""))
    axs[0].legend(), fig.tight_layout(), fig.savefig(os.path.join(args.out, "mc_histograms.png"), dpi=130)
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
    fig.tight_layout(), fig.savefig(os.path.join(args.out, "mc_robustness_map.png"), dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
