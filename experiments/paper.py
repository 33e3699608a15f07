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
(``--no-dt-check`` skips the rerun; the baselines are not rerun). The paper's variants also fly
a round-off twin of every case (the plant's mass moved by ``TWIN_ULPS`` units in the last place)
at each dt: its change is part of every floor, and results.json["roundoff_check"] says how far
one last-bit difference moves each number (``--no-roundoff-check`` skips the twins). Default:
float64, dt = 0.5 ms.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import ftcjax
from experiments.claims import PAPER, TWIN_ULPS, judged, same_conclusions
from experiments.paper_figures import figures
from ftcjax import metrics
from ftcjax.cli import (
    Progress,
    add_common_args,
    file_system_errors,
    prepare_out,
    resolve_gains,
    save_npz,
    setup_precision,
    write_json,
)
from ftcjax.devices import device_summary
from ftcjax.scenarios import DURATIONS

CASES = {
    "case1": dict(duration=DURATIONS["case1"], controllers=("proposed", "no_do", "bs", "no_aux", "apm", "px4", "se3")),
    "case2": dict(duration=DURATIONS["case2"], controllers=("proposed", "bs", "no_do", "apm", "px4", "se3")),
    "circle": dict(duration=DURATIONS["circle"], controllers=("proposed", "bs", "apm")),
}


def twin_scenario(sc):
    """The round-off twin of ``sc``: its plant's mass times (1 + TWIN_ULPS eps), eps of its precision."""
    m = np.asarray(sc.plant.m)
    return sc.replace(plant=sc.plant.replace(m=sc.plant.m * (1 + TWIN_ULPS * np.finfo(m.dtype).eps)))


def run_case(case, controllers, dt, dtype, gains, log_every, progress=None, twin=False):
    """Roll out ``controllers`` on ``case`` (its round-off twin with ``twin``); ``gains``: {controller: gains}."""
    sc = ftcjax.Scenario.named(case, dtype)
    if twin:
        sc = twin_scenario(sc)
    out = {}
    for c in controllers:
        cfg = ftcjax.SimConfig(dt=dt, duration=CASES[case]["duration"], controller=c, log_every=log_every)
        log = ftcjax.rollout(cfg, gains[c], sc)
        out[c] = log
        if progress:
            progress.update(note=f"{case}/{c} dt={dt}{' twin' if twin else ''}")
    return out


def summarise(logs):
    res = {}
    for c, log in logs.items():
        s = metrics.summary(log)
        s["rmse_after_10s"] = np.asarray(metrics.position_rmse(log, t_from=10.0)).tolist()
        s["rmse_norm_after_10s"] = float(metrics.rmse_norm(log, t_from=10.0))
        res[c] = s
    return res


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, "results/paper")
    p.add_argument("--dt", type=float, default=5e-4, help="step, s (default 5e-4)")
    p.add_argument("--log-every", type=int, default=10, help="log decimation (default 10 steps)")
    p.add_argument("--no-dt-check", action="store_true", help="skip the rerun of the claims at dt/2")
    p.add_argument("--no-roundoff-check", action="store_true",
                   help="skip the round-off twins (the paper's variants with the mass moved by a few ulps)")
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
    return p, args


def judge(results, half, t_log, dt_half, twins=(None, None)):
    """The claims at dt (with the dt/2 run's numbers, and each dt's round-off twin ``twins``, as
    part of the floors where there are some)."""
    runs = {case: results[case] for case in CASES}
    if half is None:
        return judged(runs, t_log=t_log, twins=twins)[0], None
    half = dict(half, circle=results["circle"])
    at_dt, ch = judged(runs, half, t_log, twins)
    return at_dt, {
        "dt": dt_half,
        "claims": ch,
        "same_conclusions": same_conclusions(at_dt, ch),
        "case1": half["case1"],
        "case2": half["case2"],
    }


def roundoff_check(runs, twin, dt):
    """How far the round-off twin moved each case's numbers: the twin's summaries and, per
    controller, the largest relative change of an RMSE (m) and the largest absolute change of a
    steady error (m)."""
    out = {"dt": dt, "perturbation": f"plant mass x (1 + {TWIN_ULPS} eps)", "ulps": TWIN_ULPS}
    for case, res in twin.items():
        out[case] = res
        out[f"{case}_change"] = {
            c: {"rmse_norm_rel": abs(s["rmse_norm"] - runs[case][c]["rmse_norm"]) / runs[case][c]["rmse_norm"],
                "steady_abs_error_m": float(np.max(np.abs(np.subtract(s["steady_abs_error"],
                                                                      runs[case][c]["steady_abs_error"]))))}
            for c, s in res.items()}
    return out


def build_of_this_run() -> dict:
    """The software and CPU that computed the numbers: round-off, which the closed loop amplifies
    (``roundoff_check``), differs between builds and between CPUs' vector widths."""
    import platform  # noqa: PLC0415

    import jax  # noqa: PLC0415
    import jaxlib  # noqa: PLC0415

    cpu, info = platform.processor() or platform.machine(), {}
    try:
        with open("/proc/cpuinfo") as f:
            for ln in f:
                k, _, v = ln.partition(":")
                info.setdefault(k.strip(), v.strip())
    except OSError:
        pass
    if "model name" in info:
        cpu = f"{info['model name']} (family {info.get('cpu family', '?')}, model {info.get('model', '?')})"
    flags = info.get("flags", "").split()
    vector = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), None)
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "cpu": cpu, "widest_vector_isa": vector}


def settings_of(args, gains):
    return {"dt": args.dt, "dtype": "float32" if args.float32 else "float64", "integrator": "rk4",
            "log_every": args.log_every, "gains": gains["proposed"].to_dict(), "gains_file": args.gains,
            "baseline_gains": {c: gains[c].to_dict() for case in CASES.values() for c in case["controllers"]
                               if c not in PAPER},
            "durations_s": {k: v["duration"] for k, v in CASES.items()}, "wall_time_s": None, **device_summary(),
            "build": build_of_this_run()}


def save_trajectories(path, logs):
    save_npz(path, True, **{
        f"{case}_{c}_{f}": np.asarray(v) for case, L in logs.items() for c, log in L.items()
        for f, v in (("t", log.t), ("pos", log.state.pos_w), ("ref", log.ref_pos), ("quat", log.state.quat),
                     ("u_cmd", log.u_cmd), ("u_sat", log.u_sat))})


def report(results, out, dt):
    print(f"\nresults in {out}/results.json ({results['settings']['wall_time_s']} s, "
          f"{results['settings']['dtype']}, dt={dt})")
    for k, v in results["claims"].items():
        print(f"  {v['verdict'].upper():13s}  {k}")
    if "dt_check" in results:
        print(f"  same conclusions at dt/2: {results['dt_check']['same_conclusions']}")
    if "roundoff_check" in results:
        rc = results["roundoff_check"]
        worst = max((v["rmse_norm_rel"], f"{case}/{c}") for case in CASES
                    for c, v in rc.get(f"{case}_change", {}).items())
        print(f"  round-off twin ({rc['perturbation']}): RMSE moved by up to {worst[0]:.1e} relative ({worst[1]})")
    for case in CASES:
        for c, s in results[case].items():
            print(f"  {case:7s} {c:9s} rmse_norm {s['rmse_norm']:.4f} m  steady |e| "
                  f"{np.round(s['steady_abs_error'], 5).tolist()}  desat {s['desaturation_time']:.2f} s")


@file_system_errors("experiments.paper")
def main(argv=None):
    p, args = parse(argv)
    dtype = setup_precision(args)
    every = sorted({c for case in CASES.values() for c in case["controllers"]})
    gains = resolve_gains(p, args.gains, every, dtype)                  # every input read before computing
    t0 = time.time()
    n_runs = sum(len(c["controllers"]) for c in CASES.values())
    n_half = sum(c in PAPER for k in ("case1", "case2") for c in CASES[k]["controllers"])
    n_runs += 0 if args.no_dt_check else n_half
    if not args.no_roundoff_check:
        n_runs += sum(c in PAPER for k in CASES for c in CASES[k]["controllers"]) + (0 if args.no_dt_check else n_half)
    prog = Progress(n_runs, "paper runs")
    logs = {case: run_case(case, spec["controllers"], args.dt, dtype, gains, args.log_every, prog)
            for case, spec in CASES.items()}
    results = {case: summarise(L) for case, L in logs.items()}
    results["baselines"] = {
        case: {
            "ranking_by_rmse_norm": sorted(results[case], key=lambda c: results[case][c]["rmse_norm"]),
            "rmse_norm_m": {c: results[case][c]["rmse_norm"] for c in results[case]},
        }
        for case in CASES
    }
    variants = {case: [c for c in CASES[case]["controllers"] if c in PAPER] for case in CASES}
    half = None if args.no_dt_check else {
        case: summarise(run_case(case, variants[case], args.dt / 2, dtype, gains, 2 * args.log_every, prog))
        for case in ("case1", "case2")}
    twins = (None, None)
    if not args.no_roundoff_check:
        twins = ({case: summarise(run_case(case, variants[case], args.dt, dtype, gains, args.log_every, prog, True))
                  for case in CASES},
                 None if half is None else {
                     case: summarise(run_case(case, variants[case], args.dt / 2, dtype, gains, 2 * args.log_every,
                                              prog, True)) for case in ("case1", "case2")})
    results["claims"], dt_check = judge(results, half, args.dt * args.log_every, args.dt / 2, twins)
    if twins[0] is not None:
        results["roundoff_check"] = roundoff_check(results, twins[0], args.dt)
    if dt_check is not None:
        if twins[1] is not None:
            dt_check["roundoff_check"] = roundoff_check(half, twins[1], args.dt / 2)
        results["dt_check"] = dt_check
    results["settings"] = settings_of(args, gains)
    save_trajectories(os.path.join(args.out, "trajectories.npz"), logs)
    if not args.no_figures:
        lim = {case: (np.asarray(ftcjax.Scenario.named(case, dtype).plant.u_min),
                      np.asarray(ftcjax.Scenario.named(case, dtype).plant.u_max)) for case in CASES}
        results["figures"] = figures(logs, args.out, lim, CASES)
    results["settings"]["wall_time_s"] = round(time.time() - t0, 1)
    write_json(os.path.join(args.out, "results.json"), results)
    report(results, args.out, args.dt)


if __name__ == "__main__":
    main()
