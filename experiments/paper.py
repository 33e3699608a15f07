"""Reproduce the paper's simulations (Section V) and the experiment's circle (Section VI).

    python -m experiments.paper --out results/paper

Runs Case 1 (step, wind at 8 s, CoM offset: proposed, no_do, bs, no_aux), Case 2 (take-off +
figure-8, Eq. 69: proposed, bs, no_do) and the circle (Eq. 70, experiment coefficients on the
550 g plant of PlantParams.experiment: proposed, bs), and beside them the baselines
(``ftcjax.controllers``, default gains): apm, px4 and se3 in Cases 1 and 2, apm (the paper's
experimental comparison) in the circle. Writes DIR/results.json (same schema for every
controller; ``baselines`` ranks them by RMSE), DIR/trajectories.npz and figures in the spirit of
the paper's Figs. 2-6, 9-10 plus one position figure per case against the baselines. The paper's
claims are judged in results.json["claims"] as verdicts (holds, fails, not separable:
``experiments.claims``) at dt and again at dt/2, each against a floor from the same run
(``--no-dt-check`` skips the rerun; the baselines are not rerun). Default: float64, dt = 0.5 ms.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from experiments.claims import PAPER, claims
from experiments.common import (Progress, add_common_args, file_system_errors, prepare_out, resolve_gains, setup_precision,
                                write_json)

CASES = {
    "case1": dict(duration=20.0, controllers=("proposed", "no_do", "bs", "no_aux", "apm", "px4", "se3")),
    "case2": dict(duration=28.0, controllers=("proposed", "bs", "no_do", "apm", "px4", "se3")),
    "circle": dict(duration=26.0, controllers=("proposed", "bs", "apm")),
}


def run_case(ftcjax, case, controllers, dt, dtype, gains, log_every, progress=None):
    """Roll out ``controllers`` on ``case``; ``gains``: {controller: gains}."""
    sc = ftcjax.Scenario.named(case, dtype)
    out = {}
    for c in controllers:
        cfg = ftcjax.SimConfig(dt=dt, duration=CASES[case]["duration"], controller=c, log_every=log_every)
        log = ftcjax.rollout(cfg, gains[c], sc)
        out[c] = log
        if progress:
            progress.update(note=f"{case}/{c} dt={dt}")
    return out


def summarise(ftcjax, logs):
    from ftcjax import metrics
    res = {}
    for c, log in logs.items():
        s = metrics.summary(log)
        s["rmse_after_10s"] = np.asarray(metrics.position_rmse(log, t_from=10.0)).tolist()
        s["rmse_norm_after_10s"] = float(metrics.rmse_norm(log, t_from=10.0))
        res[c] = s
    return res


def figures(ftcjax, logs, out_dir, plant_limits):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ftcjax import quaternion as Q
    names = {"proposed": "Proposed", "no_do": "Without DO", "bs": "BS", "no_aux": "Without AU",
             "apm": "APM-style", "px4": "PX4-style", "se3": "SE(3)"}
    styles = {"proposed": "-", "no_do": "--", "bs": "-.", "no_aux": ":", "apm": "--", "px4": "-.", "se3": ":"}
    files = []

    def save(fig, name):
        path = os.path.join(out_dir, name)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(name)

    def positions(case, variants, name, title):
        fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        L = logs[case]
        for i, lab in enumerate("xyz"):
            t = np.asarray(L[variants[0]].t)
            ax[i].plot(t, np.asarray(L[variants[0]].ref_pos[:, i]), "k", lw=2.5, alpha=0.3, label="Reference")
            for v in variants:
                ax[i].plot(np.asarray(L[v].t), np.asarray(L[v].state.pos_w[:, i]), styles[v], label=names[v])
            ax[i].set_ylabel(f"{lab} (m)")
            ax[i].grid(alpha=0.3)
        ax[0].legend(ncol=4, fontsize=8)
        ax[0].set_title(title)
        ax[-1].set_xlabel("t (s)")
        save(fig, name)

    positions("case1", ["proposed", "no_do", "bs"], "fig2_case1_positions.png", "Case 1: positions (Fig. 2)")

    # Fig. 3: inputs with their limits, proposed vs without AU
    L = logs["case1"]
    fig, ax = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    labels = ["$u_t$", r"$u_\phi$", r"$u_\theta$", r"$u_\psi$"]
    lo, hi = plant_limits["case1"]
    for i in range(4):
        for v in ("proposed", "no_aux"):
            ax[i].plot(np.asarray(L[v].t), np.asarray(L[v].u_sat[:, i]), styles[v], label=names[v] + " (applied)")
        ax[i].plot(np.asarray(L["proposed"].t), np.asarray(L["proposed"].u_cmd[:, i]), color="C2", lw=0.6, alpha=0.6,
                   label="Proposed (command)")
        ax[i].axhline(lo[i], color="r", lw=0.8)
        ax[i].axhline(hi[i], color="r", lw=0.8)
        ax[i].set_ylabel(labels[i])
        ax[i].set_ylim(lo[i] - 0.3 * (hi[i] - lo[i]), hi[i] + 0.3 * (hi[i] - lo[i]))
        ax[i].grid(alpha=0.3)
    ax[0].legend(fontsize=7, ncol=3)
    ax[0].set_title("Case 1: control inputs and limits (Fig. 3)")
    ax[-1].set_xlabel("t (s)")
    save(fig, "fig3_case1_inputs.png")

    fig, ax = plt.subplots(1, 1, figsize=(8, 3.2))
    for v in ("proposed", "no_aux"):
        ax.plot(np.asarray(L[v].t), np.asarray(L[v].u_cmd[:, 0]), styles[v], label=names[v] + " $u_{t,c}$")
    ax.axhline(hi[0], color="r", lw=0.8, label="$u_{t,max}$")
    ax.set_xlim(0, 2)
    ax.set_ylim(0, 15)
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=8)
    ax.set_title("Case 1: thrust command, Without AU vs Proposed (desaturation)")
    ax.grid(alpha=0.3)
    save(fig, "fig3b_case1_ut_au.png")

    # Fig. 4: 3-D path of Case 2
    L = logs["case2"]
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(111, projection="3d")
    r = np.asarray(L["proposed"].ref_pos)
    ax.plot(r[:, 0], r[:, 1], -r[:, 2], "k", lw=2.5, alpha=0.3, label="Reference")
    for v in ("proposed", "bs", "no_do"):
        p = np.asarray(L[v].state.pos_w)
        ax.plot(p[:, 0], p[:, 1], -p[:, 2], styles[v], label=names[v])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("altitude -z (m)")
    ax.legend(fontsize=8)
    ax.set_title("Case 2: 3-D path (Fig. 4)")
    save(fig, "fig4_case2_path3d.png")
    positions("case2", ["proposed", "bs", "no_do"], "fig4b_case2_positions.png", "Case 2: positions")

    # Fig. 5: attitude of Case 2; Fig. 6: omega_z and its command
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for v in ("proposed", "bs", "no_do"):
        e = np.rad2deg(np.asarray(Q.to_euler(L[v].state.quat)))
        for i, lab in enumerate(["roll", "pitch", "yaw"]):
            ax[i].plot(np.asarray(L[v].t), e[:, i], styles[v], lw=0.8, label=names[v])
            ax[i].set_ylabel(f"{lab} (deg)")
            ax[i].grid(alpha=0.3)
    ax[0].legend(fontsize=8, ncol=3)
    ax[0].set_title("Case 2: attitude (Fig. 5)")
    ax[-1].set_xlabel("t (s)")
    save(fig, "fig5_case2_attitude.png")
    fig, ax = plt.subplots(1, 1, figsize=(8, 3.2))
    ax.plot(np.asarray(L["proposed"].t), np.asarray(L["proposed"].state.omega_b[:, 2]), label=r"$\omega_z$")
    ax.plot(np.asarray(L["proposed"].t), np.asarray(L["proposed"].ctrl["omega_tf"][:, 2]), "--", label=r"$\omega_{tf,z}$ (command)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("rad/s")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(r"Case 2: $\omega_z$ tracking (Fig. 6)")
    save(fig, "fig6_case2_omegaz.png")

    # Figs. 9-10: the circle
    L = logs["circle"]
    positions("circle", ["proposed", "bs"], "fig9_circle_positions.png", "Circle (experiment, Eq. 70): positions (Fig. 9)")
    fig, ax = plt.subplots(1, 1, figsize=(5.5, 5.5))
    r = np.asarray(L["proposed"].ref_pos)
    ax.plot(r[:, 0], r[:, 1], "k", lw=2.5, alpha=0.3, label="Reference")
    for v in ("proposed", "bs"):
        p = np.asarray(L[v].state.pos_w)
        ax.plot(p[:, 0], p[:, 1], styles[v], label=names[v])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("Circle: horizontal path")
    save(fig, "fig9b_circle_xy.png")
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for v in ("proposed", "bs"):
        e = np.rad2deg(np.asarray(Q.to_euler(L[v].state.quat)))
        ed = np.rad2deg(np.asarray(Q.to_euler(L[v].ctrl["q_t"])))
        for i, lab in enumerate(["roll", "pitch", "yaw"]):
            ax[i].plot(np.asarray(L[v].t), e[:, i], styles[v], lw=0.8, label=names[v])
            if v == "proposed":
                ax[i].plot(np.asarray(L[v].t), ed[:, i], color="gray", lw=0.6, label="target $q_t$ (proposed)")
            ax[i].set_ylabel(f"{lab} (deg)")
            ax[i].grid(alpha=0.3)
    ax[0].legend(fontsize=8, ncol=3)
    ax[0].set_title("Circle: attitude and its target (Fig. 10)")
    ax[-1].set_xlabel("t (s)")
    save(fig, "fig10_circle_attitude.png")

    # The proposed law against the baselines, one position figure per case.
    for case in CASES:
        others = [c for c in CASES[case]["controllers"] if c not in PAPER]
        positions(case, ["proposed"] + others, f"baselines_{case}_positions.png",
                  f"{case}: proposed vs baselines (default gains)")
    return files


@file_system_errors("experiments.paper")
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, "results/paper")
    p.add_argument("--dt", type=float, default=5e-4, help="step, s (default 5e-4)")
    p.add_argument("--log-every", type=int, default=10, help="log decimation (default 10 steps)")
    p.add_argument("--no-dt-check", action="store_true", help="skip the rerun of the claims at dt/2")
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    if not (0 < args.dt <= 0.01):
        p.error(f"--dt must be in (0, 0.01] s, got {args.dt}")
    if args.log_every < 1:
        p.error(f"--log-every must be >= 1, got {args.log_every}")
    for case, c in CASES.items():
        for dt in (args.dt, args.dt / 2):
            n = c["duration"] / dt
            if abs(n - round(n)) > 1e-6 * n or round(n) % args.log_every:
                p.error(f"--dt {args.dt} and --log-every {args.log_every}: the {case} duration ({c['duration']} s) "
                        "must be a whole number of logged blocks at dt and dt/2")
    prepare_out(p, args.out, files=("results.json", "trajectories.npz"))
    dtype = setup_precision(args)
    import ftcjax
    from ftcjax.devices import device_summary
    every = sorted({c for case in CASES.values() for c in case["controllers"]})
    gains = resolve_gains(p, args.gains, every, dtype)                  # every input read before computing
    t0 = time.time()
    n_runs = sum(len(c["controllers"]) for c in CASES.values())
    n_runs += 0 if args.no_dt_check else sum(c in PAPER for k in ("case1", "case2") for c in CASES[k]["controllers"])
    prog = Progress(n_runs, "paper runs")
    logs = {case: run_case(ftcjax, case, spec["controllers"], args.dt, dtype, gains, args.log_every, prog)
            for case, spec in CASES.items()}
    results = {case: summarise(ftcjax, L) for case, L in logs.items()}
    t_log = args.dt * args.log_every
    results["baselines"] = {case: {"ranking_by_rmse_norm": sorted(results[case], key=lambda c: results[case][c]["rmse_norm"]),
                                   "rmse_norm_m": {c: results[case][c]["rmse_norm"] for c in results[case]}}
                            for case in CASES}
    if not args.no_dt_check:
        half = {case: summarise(ftcjax, run_case(ftcjax, case, [c for c in CASES[case]["controllers"] if c in PAPER],
                                                 args.dt / 2, dtype, gains, 2 * args.log_every, prog))
                for case in ("case1", "case2")}
        half["circle"] = results["circle"]
        runs = {case: results[case] for case in CASES}
        ch = claims(half, other=runs, t_log=t_log)
        results["claims"] = claims(runs, other=half, t_log=t_log)
        results["dt_check"] = {"dt": args.dt / 2, "claims": ch,
                               "same_conclusions": all(ch[k]["verdict"] == results["claims"][k]["verdict"] for k in ch),
                               "case1": half["case1"], "case2": half["case2"]}
    else:
        results["claims"] = claims({case: results[case] for case in CASES}, t_log=t_log)
    results["settings"] = {"dt": args.dt, "dtype": "float32" if args.float32 else "float64",
                           "integrator": "rk4", "log_every": args.log_every,
                           "gains": gains["proposed"].to_dict(), "gains_file": args.gains,
                           "baseline_gains": {c: gains[c].to_dict()
                                              for case in CASES.values() for c in case["controllers"] if c not in PAPER},
                           "durations_s": {k: v["duration"] for k, v in CASES.items()},
                           "wall_time_s": None, **device_summary()}
    np.savez_compressed(os.path.join(args.out, "trajectories.npz"), **{
        f"{case}_{c}_{f}": np.asarray(v) for case, L in logs.items() for c, log in L.items()
        for f, v in (("t", log.t), ("pos", log.state.pos_w), ("ref", log.ref_pos), ("quat", log.state.quat),
                     ("u_cmd", log.u_cmd), ("u_sat", log.u_sat))})
    if not args.no_figures:
        lim = {case: (np.asarray(ftcjax.Scenario.named(case, dtype).plant.u_min),
                      np.asarray(ftcjax.Scenario.named(case, dtype).plant.u_max)) for case in CASES}
        results["figures"] = figures(ftcjax, logs, args.out, lim)
    results["settings"]["wall_time_s"] = round(time.time() - t0, 1)
    write_json(os.path.join(args.out, "results.json"), results)
    print(f"\nresults in {args.out}/results.json ({results['settings']['wall_time_s']} s, "
          f"{results['settings']['dtype']}, dt={args.dt})")
    for k, v in results["claims"].items():
        print(f"  {v['verdict'].upper():13s}  {k}")
    if "dt_check" in results:
        print(f"  same conclusions at dt/2: {results['dt_check']['same_conclusions']}")
    for case in CASES:
        for c, s in results[case].items():
            print(f"  {case:7s} {c:9s} rmse_norm {s['rmse_norm']:.4f} m  steady |e| "
                  f"{np.round(s['steady_abs_error'], 5).tolist()}  desat {s['desaturation_time']:.2f} s")


if __name__ == "__main__":
    main()
