"""The plant's fixed-step schemes against RK4 at dt/4, on the paper's cases, and their cost.

    python -m experiments.integrators --out results/integrators

For each scheme (``SimConfig.integrator``: rk4, heun, euler) and step (default 0.5, 1, 2 ms),
Case 1 and Case 2 with the proposed law and BS (float64, the exact controller; the controller is
sampled every step as always): the largest position difference to RK4 at the same dt (the
scheme's own error: the controller is sampled at the same instants) and to RK4 at dt/4 over the
run and at its end (the controller then runs at dt/4 too: this includes its sampling), the
RMSE's relative change, the paper's claims of ``experiments.paper`` (the Case 2 ranking and
Case 1's steady errors) on the scheme's own runs, and the forward throughput of
Case 2 at B = 1024 (this machine, all devices). Writes DIR/integrators.json and a markdown table.
"""

from __future__ import annotations

import os
import sys
import time

import jax
import numpy as np

import ftcjax
from ftcjax.cli import atomic_path, command_parser, prepare_out, setup_precision, write_json
from ftcjax.integrators import INTEGRATORS
from ftcjax.scenarios import DURATIONS

SCHEMES = tuple(INTEGRATORS)
DURATION = {k: DURATIONS[k] for k in ("case1", "case2")}


def parse(argv=None):
    p = command_parser(__doc__, epilog=False)
    p.add_argument("--out", default="results/integrators")
    p.add_argument("--dts", default="5e-4,1e-3,2e-3", help="steps, s (default 5e-4,1e-3,2e-3)")
    p.add_argument("--bench-batch", type=int, default=1024)
    args = p.parse_args(argv)
    try:
        args.dt_list = [float(x) for x in args.dts.split(",") if x]
    except ValueError:
        p.error("--dts takes comma-separated numbers")
    if not args.dt_list or any(not 0 < d <= 0.01 for d in args.dt_list):
        p.error("--dts must be steps in (0, 0.01] s")
    prepare_out(p, args.out, files=("integrators.json",))
    args.float32 = False
    return args


def _run(case, ctrl, scheme, dt, log_every):
    cfg = ftcjax.SimConfig(dt=dt, duration=DURATION[case], controller=ctrl, integrator=scheme, log_every=log_every)
    return ftcjax.rollout(cfg, ftcjax.Gains.paper(), ftcjax.Scenario.named(case))


def scheme_row(scheme, dt, refs, same, bench_batch):
    """One scheme at one dt: differences against RK4 at dt/4 and at the same dt (``same``, filled
    by the RK4 row), the claims, the forward throughput."""

    M = ftcjax.metrics
    row, rmse = dict(scheme=scheme, dt=dt), {}
    for (case, ctrl), ref in refs.items():
        log = _run(case, ctrl, scheme, dt, 10)
        if scheme == "rk4":
            same[case, ctrl] = np.asarray(log.state.pos_w)
        d = np.linalg.norm(np.asarray(log.state.pos_w) - np.asarray(ref.state.pos_w), axis=-1)
        row[f"{case}_{ctrl}_max_diff_vs_rk4_same_dt_m"] = float(
            np.linalg.norm(np.asarray(log.state.pos_w) - same[case, ctrl], axis=-1).max())
        rmse[case, ctrl] = r = float(M.rmse_norm(log))
        row[f"{case}_{ctrl}_max_diff_m"] = float(d.max())
        row[f"{case}_{ctrl}_final_diff_m"] = float(d[-1])
        row[f"{case}_{ctrl}_rmse_rel_change"] = abs(r - float(M.rmse_norm(ref))) / float(M.rmse_norm(ref))
        if case == "case1":
            row[f"case1_{ctrl}_steady_z_m"] = float(np.asarray(M.steady_abs_error(log))[2])
    row["claim_case2_proposed_below_bs"] = rmse["case2", "proposed"] < rmse["case2", "bs"]
    row["claim_case1_z_below_1cm"] = max(row["case1_proposed_steady_z_m"], row["case1_bs_steady_z_m"]) < 0.01
    sc = ftcjax.stack([ftcjax.Scenario.case2()] * bench_batch)
    cfg = ftcjax.SimConfig(dt=dt, duration=1.0, integrator=scheme, log_every=int(round(1.0 / dt)))
    ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), sc).t.block_until_ready()
    tb = time.perf_counter()
    ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), sc).t.block_until_ready()
    row["forward_sample_steps_per_s"] = bench_batch * cfg.n_steps / (time.perf_counter() - tb)
    return row


def table_of(rows, bench_batch):
    lines = ["| scheme | dt (ms) | Case 1 max diff vs RK4 same dt (m) | Case 2 max diff vs RK4 same dt (m) | "
             "Case 1 max diff vs RK4 dt/4 (m) | Case 1 final diff (m) | Case 2 max diff vs RK4 dt/4 (m) | "
             "Case 2 final diff (m) | Case 2 RMSE change | claims hold | forward (sample-steps/s, B = %d) |"
             % bench_batch, "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scheme']} | {1e3 * r['dt']:g} | {r['case1_proposed_max_diff_vs_rk4_same_dt_m']:.1e} | "
                     f"{r['case2_proposed_max_diff_vs_rk4_same_dt_m']:.1e} | {r['case1_proposed_max_diff_m']:.1e} | "
                     f"{r['case1_proposed_final_diff_m']:.1e} | {r['case2_proposed_max_diff_m']:.1e} | "
                     f"{r['case2_proposed_final_diff_m']:.1e} | {100 * r['case2_proposed_rmse_rel_change']:.3f} % | "
                     f"{'yes' if r['claim_case2_proposed_below_bs'] and r['claim_case1_z_below_1cm'] else 'no'} | "
                     f"{r['forward_sample_steps_per_s']:.3g} |")
    return "\n".join(lines)


def main(argv=None):
    args = parse(argv)
    setup_precision(args)
    rows, t0 = [], time.time()
    for dt in args.dt_list:
        ref_log_every = 40                       # the reference at dt/4 logs at the same times as dt, 10 steps
        refs = {(c, k): _run(c, k, "rk4", dt / 4, ref_log_every) for c in DURATION for k in ("proposed", "bs")}
        same = {}                                # RK4 at the same dt: the controller sampled identically
        for scheme in SCHEMES:                   # (rk4 first), so the difference is the scheme's own
            row = scheme_row(scheme, dt, refs, same, args.bench_batch)
            rows.append(row)
            print(
                f"dt {dt:g} {scheme:5s}: max |dP| case2 proposed {row['case2_proposed_max_diff_m']:.2e} m, case1 "
                f"{row['case1_proposed_max_diff_m']:.2e} m; claims {row['claim_case2_proposed_below_bs']}, "
                f"{row['claim_case1_z_below_1cm']}; {row['forward_sample_steps_per_s']:.3g} sample-steps/s",
                flush=True,
            )
    table = table_of(rows, args.bench_batch)
    print(table)
    write_json(os.path.join(args.out, "integrators.json"), dict(rows=rows, table=table, precision="float64",
                                                               devices=jax.device_count(), wall_s=time.time() - t0))
    with atomic_path(os.path.join(args.out, "integrators.md")) as tmp, open(tmp, "w") as fh:
        fh.write(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
