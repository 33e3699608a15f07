"""Smallest stability margin (Eq. 52/62, ftcjax.stability) over a 2-D grid of two gains, with the
simulated nominal closed loop's convergence overlaid; and the random-gain "theory meets
simulation" check.

    python -m experiments.stability_map --out results/stability
    python -m experiments.stability_map --pairs K_q:K_omegaf,K_gamma:K_Vf --n 21 --bounds near_hover

Nominal closed loop: the paper's plant (docs/readings.md, the true plant: motor lag, the coefficient
mismatch the observers absorb) with no wind and no CoM offset, input limits widened so that
nothing saturates, a 1 m step on every axis from hover, the exact (non-smooth) controller.
"Converged": no divergence flag, and the position error norm stays below --tol over the last
second of the horizon.

Writes DIR/stability_map.json (grids, margins, convergence, the paper-gains check, the random
check) and DIR/stability_map_<x>_<y>.png.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import ftcjax
from ftcjax import stability as st
from ftcjax.cli import (
    Progress,
    add_common_args,
    command_parser,
    file_system_errors,
    prepare_out,
    resolve_gains,
    save_figure,
    setup_precision,
    write_json,
)
from ftcjax.devices import device_summary
from ftcjax.stability import TUNABLE, StabilityBounds, margin_fn
from ftcjax.stability import terms as T
from ftcjax.stability.bounds import BOUND_SETS  # noqa: E402  (no jax computation at import)
from ftcjax.stability.margins import STATES  # noqa: E402
from ftcjax.stability.solver import relative, softmin, solve_weights


def matched_plant(plant, coeffs, Tr=1e-3):
    """The plant the proofs assume (Eq. 14 with exact coefficients): k_f/m = k_t0,
    k_f l1/Jxx = k_phi0, k_f l2/Jyy = k_theta0, k_q/Jzz = k_psi0, and a negligible motor lag."""
    kf = coeffs.kt0 * plant.m
    J = jnp.stack([kf * plant.l1 / coeffs.kphi0, kf * plant.l2 / coeffs.ktheta0, plant.J[2]])
    return plant.replace(kf=kf, J=J, kq=coeffs.kpsi0 * plant.J[2], Tr=jnp.asarray(Tr, plant.Tr.dtype))


def nominal_scenarios(n, dtype, step=(1.0, 1.0, -1.0), model="matched"):
    """n copies of the nominal (undisturbed, unsaturated) 1 m step scenario. model "matched": the
    plant the proofs assume (``matched_plant``); "paper": the section 9 plant (motor lag 0.05 s,
    about 10 % coefficient mismatch)."""

    sc = ftcjax.Scenario.case1(dtype)
    big = jnp.asarray([1e6, 1e6, 1e6, 1e6], dtype)
    plant = matched_plant(sc.plant, sc.coeffs) if model == "matched" else sc.plant
    sc = sc.replace(plant=plant.replace(u_min=-big, u_max=big),
                    dist=ftcjax.DisturbanceParams.none(dtype),
                    ref=ftcjax.Reference.step(target=step, dtype=dtype))
    return ftcjax.stack([sc] * n)


def nominal_convergence(gains_batch, dtype, duration=10.0, dt=5e-4, tol=0.01, model="matched"):
    """Simulate each gain set of ``gains_batch`` (leading axis) on the nominal step; returns
    (converged bool (n,), final-second max error (n,), diverged (n,))."""

    n = ftcjax.batch_size(gains_batch)
    cfg = ftcjax.SimConfig(dt=dt, duration=duration, log_every=20)
    log = ftcjax.rollout_batch(cfg, gains_batch, nominal_scenarios(n, dtype, model=model), gains_batched=True)
    err = np.linalg.norm(np.asarray(log.pos_error), axis=-1)
    t = np.asarray(log.t)[0]
    late = err[:, t >= duration - 1.0].max(axis=1)
    div = np.asarray(log.diverged)
    late = np.where(np.isfinite(late), late, np.inf)
    return (~div) & (late < tol), late, div


def bounds_for(name, gains):
    return StabilityBounds.named(name, gains)


def grid_margins(base, xname, yname, xs, ys, bounds_name, state="unsaturated"):
    """Smallest margin on the grid; (len(ys), len(xs)) array."""


    def one(x, y):
        g = base.replace(**{xname: x, yname: y})
        return margin_fn(g, bounds_for(bounds_name, g), state)["smallest"]

    X, Y = np.meshgrid(xs, ys)
    f = jax.jit(jax.vmap(one))
    return np.asarray(f(jnp.asarray(X.ravel()), jnp.asarray(Y.ravel()))).reshape(X.shape)


def random_check(base, n, bounds_name, dtype, seed=0, spread=0.35, tol=0.01, model="matched", state="unsaturated"):
    """Draw gain sets log-normally around ``base``, keep those whose margins are all positive,
    simulate them; returns a dict with the counts and every feasible-but-not-converged set."""

    rng = np.random.default_rng(seed)
    names = [k for k in TUNABLE if k not in ("K_1d", "K_2d", "K_3d", "K_4d")]

    @jax.jit
    @jax.vmap
    def smallest(g):
        return margin_fn(g, bounds_for(bounds_name, g), state)["smallest"]

    kept = []
    for _ in range(20):
        cand = [base.replace(**{k: jnp.asarray(float(getattr(base, k)) * np.exp(spread * rng.standard_normal()), dtype)
                                for k in names}) for _ in range(4 * n)]
        s = np.asarray(smallest(ftcjax.stack(cand)))
        kept += [c for c, v in zip(cand, s, strict=True) if v > 0]
        if len(kept) >= n:
            break
    kept = kept[:n]
    if not kept:
        return dict(n_feasible=0, n_converged=0, counterexamples=[])
    conv, late, div = nominal_convergence(ftcjax.stack(kept), dtype, tol=tol, model=model)
    bad = [dict(gains={k: float(getattr(g, k)) for k in names}, late_error=float(e), diverged=bool(d))
           for g, c, e, d in zip(kept, conv, late, div, strict=True) if not c]
    return dict(n_feasible=len(kept), n_converged=int(conv.sum()), late_error_max=float(np.max(late)),
                counterexamples=bad, spread=spread, bounds=bounds_name, tol=tol, model=model)


LOOP_GAINS = {"inner": ("K_q", "K_omega", "K_omegaf", "K_chiM", "K_chiMf"),
              "outer": ("K_P", "K_V", "K_Vf", "K_gamma", "K_chit", "K_chitf")}


def constants(gains):
    """The constants of the derivation at ``gains`` (docs/stability.md), from their formulas."""
    a = float(gains.alpha1)
    e = {k: float(v) for k, v in T.exponent_table(a).items()}
    return dict(alpha1=a, alpha2=e["alpha2"], alpha_c2=e["c2"], alpha3=e["alpha3"], c_n=float(T.c_n(a)),
                K_gamma1_over_K_gamma=float(T.K_gamma1_factor(e["alpha3"])),
                omega_d_rate_coef=float(T.omega_d_rate_coef(float(gains.K_q), a)),
                V_d_rate_coef=float(T.V_d_rate_coef(float(gains.K_P), a)),
                U_vd_rate_coef_K_V=float(T.U_vd_rate_coef(float(gains.K_V), e["alpha2"])),
                U_vd_rate_coef_K_Vf=float(T.U_vd_rate_coef(float(gains.K_Vf), e["alpha2"])),
                gamma_xi2=float(T.sat_gamma(a, float(gains.K_chiMf))),
                gamma_xi_t2=float(T.sat_gamma(a, float(gains.K_chitf))))


def _fmt_intervals(iv, value):
    if not iv:
        return "never"
    parts = []
    for lo, hi in iv:
        if lo is None and hi is None:
            parts.append("always (scanned x1e-3..x1e3)")
        elif lo is None:
            parts.append(f"<= {hi:.4g}")
        elif hi is None:
            parts.append(f">= {lo:.4g}")
        else:
            parts.append(f"{lo:.4g} .. {hi:.4g}")
    return " or ".join(parts)


def paper_findings(gains, bounds_name):
    """The report of ``gains`` under one bound set: each loop's max-min margin in both states, the
    failing conditions, and, with the other gains held, the range of each gain over which each
    loop (unsaturated state) is feasible."""
    b = bounds_for(bounds_name, gains)
    r = st.check(gains, b)
    thr = {loop: {k: v for k, v in st.feasible_intervals(gains, names, loop, b).items()}
           for loop, names in LOOP_GAINS.items()}
    _, near = st.nearest_feasible(gains, b, target=0.02)
    return dict(bounds=r.bounds, ok=r.ok, failing=list(r.failing), saturating_ok=r.saturating_ok,
                saturating_failing=list(r.saturating_failing), loops=r.loops, margins=r.margins,
                thresholds={loop: {k: dict(intervals=v["intervals"], value=v["value"],
                                           text=_fmt_intervals(v["intervals"], v["value"]))
                                   for k, v in d.items()} for loop, d in thr.items()},
                nearest=near, text=str(r))


def findings_table(paper):
    """Markdown tables of ``paper_findings`` over the bound sets (printed, and copied to the docs)."""
    sets = list(paper)
    lines = ["| max-min relative margin | " + " | ".join(sets) + " |", "|---" * (len(sets) + 1) + "|"]
    for loop in ("inner", "outer"):
        for s in ("unsaturated", "saturating"):
            lines.append(
                f"| {loop}, {s} | " + " | ".join(f"{paper[b]['loops'][f'{loop}[{s}]']:+.3f}" for b in sets) + " |"
            )
    lines.append("| verdict (unsaturated) | " + " | ".join("holds" if paper[b]["ok"] else "fails" for b in sets) + " |")
    if all("ablation" in paper[b] for b in sets):
        lines += ["", "| conditions | loop | " + " | ".join(sets) + " |", "|---" * (len(sets) + 2) + "|"]
        for label in paper[sets[0]]["ablation"]:
            for key in paper[sets[0]]["ablation"][label]:
                lines.append(f"| {label} | {key} | "
                             + " | ".join(f"{paper[b]['ablation'][label][key]:+.3f}" for b in sets) + " |")
    lines += ["", "| loop | gain (paper) | " + " | ".join(f"feasible range, {b}" for b in sets) + " |",
              "|---" * (len(sets) + 2) + "|"]
    for loop in ("inner", "outer"):
        for k in LOOP_GAINS[loop]:
            v = paper[sets[0]]["thresholds"][loop][k]["value"]
            lines.append(f"| {loop} | {k} ({v:.4g}) | "
                         + " | ".join(paper[b]["thresholds"][loop][k]["text"] for b in sets) + " |")
    return "\n".join(lines)


def ablation(gains, bounds_name):
    """Each loop's max-min margin (both states) under four variants of the conditions, to show what
    each change of the derivation does: ``earlier`` (every Lyapunov part at weight 1, the
    operator-norm derivative bounds ½ K_q^2, K_P^2, C_U K_V^2, C_U K_Vf^2), ``tight bounds`` (the
    radial-eigenvalue bounds, weights 1), ``part weights`` (free weights, earlier bounds) and
    ``both`` (the conditions of ftcjax.stability)."""


    b = bounds_for(bounds_name, gains)
    loose = {"omega_d rate": lambda g, b_, e: 0.5 * g.K_q ** 2, "V_d rate": lambda g, b_, e: g.K_P ** 2,
             "R3d rate (K_V)": lambda g, b_, e: b_.C_U * g.K_V ** 2,
             "R3d rate (K_Vf)": lambda g, b_, e: b_.C_U * g.K_Vf ** 2}

    def variant(loop, tight, weights):
        terms = tuple(t if tight or t.name not in loose else dataclasses.replace(t, coef=loose[t.name])
                      for t in loop.terms)
        if not weights:
            terms = tuple(dataclasses.replace(t, source="all") for t in terms)
            conds = tuple(dataclasses.replace(c, part="all") for c in loop.conditions)
            return dataclasses.replace(loop, parts=("all",), conditions=conds, terms=terms)
        return dataclasses.replace(loop, terms=terms)

    out = {}
    for label, tight, weights in (("earlier", False, False), ("tight bounds", True, False),
                                  ("part weights", False, True), ("both", True, True)):
        out[label] = {}
        for name, loop in T.LOOPS.items():
            lv = variant(loop, tight, weights)
            for state in ("unsaturated", "saturating"):
                sat = state == "saturating"
                f = jax.jit(
                    lambda g, bb, lv=lv, sat=sat: softmin(relative(lv, g, bb, solve_weights(lv, g, bb, sat), sat))
                )
                out[label][f"{name}[{state}]"] = float(f(gains, b))
    return out


def parse(argv=None):
    p = command_parser(__doc__, epilog=False)
    add_common_args(p, "results/stability")
    p.add_argument("--pairs", default="K_q:K_omegaf,K_gamma:K_Vf",
                   help="comma-separated x:y gain pairs (default K_q:K_omegaf,K_gamma:K_Vf)")
    p.add_argument("--n", type=int, default=15, help="grid points per axis (default 15)")
    p.add_argument("--span", type=float, default=8.0,
                   help="each axis spans base/span .. base*span, log-spaced (default 8)")
    p.add_argument("--bounds", choices=BOUND_SETS, default="near_hover",
                   help="bound set for the maps and the random check (default near_hover; every set is "
                        "reported for the paper's gains)")
    p.add_argument("--state", choices=STATES, default="unsaturated",
                   help="anti-windup state of the maps and the random check (default unsaturated)")
    p.add_argument("--random", type=int, default=64, help="random feasible gain sets to simulate (default 64)")
    p.add_argument("--tol", type=float, default=0.01, help="convergence tolerance on |P_e| over the last second, m")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", choices=("matched", "paper"), default="matched",
                   help="plant of the overlaid simulations: 'matched' (the proofs' model: exact "
                        "coefficients, no motor lag; default) or 'paper' (section 9 plant)")
    args = p.parse_args(argv)
    if args.n < 2:
        p.error("--n must be >= 2")
    if args.span <= 1:
        p.error("--span must be > 1")
    if args.random < 0 or args.seed < 0 or not args.tol > 0:
        p.error("--random and --seed must be >= 0 and --tol > 0")
    pairs = [tuple(s.split(":")) for s in args.pairs.split(",") if s]
    if not pairs or any(len(pr) != 2 or not all(n in TUNABLE for n in pr) for pr in pairs):
        p.error(f"--pairs must be x:y gain pairs, comma-separated, of {', '.join(TUNABLE)}; got {args.pairs!r}")
    prepare_out(p, args.out, files=("stability_map.json",))
    return p, args, pairs


def map_pair(args, base, paper, xn, yn, dtype):
    """One gain pair: the smallest margin on a log grid, the simulated convergence overlaid (a
    figure), and the JSON record."""
    matplotlib.use("Agg")

    t0 = time.time()
    xs = float(getattr(base, xn)) * np.geomspace(1 / args.span, args.span, args.n)
    ys = float(getattr(base, yn)) * np.geomspace(1 / args.span, args.span, args.n)
    M = grid_margins(base, xn, yn, xs, ys, args.bounds, args.state)
    X, Y = np.meshgrid(xs, ys)
    gb = ftcjax.stack([base.replace(**{xn: jnp.asarray(x, dtype), yn: jnp.asarray(y, dtype)})
                       for x, y in zip(X.ravel(), Y.ravel(), strict=True)])
    prog = Progress(1, f"simulating {X.size} gain sets ({xn} x {yn})")
    conv, late, div = nominal_convergence(gb, dtype, tol=args.tol, model=args.model)
    prog.update()
    conv, late = conv.reshape(X.shape), late.reshape(X.shape)
    feas = M > 0
    disagree = int((feas & ~conv).sum())
    print(f"{xn} x {yn}: {int(feas.sum())}/{feas.size} feasible, {int(conv.sum())} converged, "
          f"{disagree} feasible but not converged, {time.time() - t0:.1f}s")
    rec = dict(x=xn, y=yn, xs=xs.tolist(), ys=ys.tolist(), smallest=M.tolist(), converged=conv.tolist(),
               late_error=np.where(np.isfinite(late), late, -1).tolist(), feasible_not_converged=disagree)
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    lim = max(1e-3, float(np.nanmax(np.abs(np.clip(M, -1, 1)))))
    pc = ax.pcolormesh(X, Y, np.clip(M, -1, 1), cmap="RdBu", vmin=-lim, vmax=lim, shading="nearest")
    fig.colorbar(pc, ax=ax, label="smallest relative margin (clipped to [-1, 1])")
    ax.contour(X, Y, M, levels=[0.0], colors="k", linewidths=1.5)
    ax.scatter(X[conv], Y[conv], marker="o", s=14, facecolors="none", edgecolors="k", label="converged")
    ax.scatter(X[~conv], Y[~conv], marker="x", s=14, c="k", label="not converged")
    ax.plot([float(getattr(paper, xn))], [float(getattr(paper, yn))], "*", ms=14, c="gold", mec="k", label="paper")
    ax.plot([float(getattr(base, xn))], [float(getattr(base, yn))], "s", ms=8, c="lime", mec="k", label="base")
    ax.set_xscale("log"), ax.set_yscale("log"), ax.set_xlabel(xn), ax.set_ylabel(yn)
    ax.set_title(f"Eq. 52/62 smallest margin ({args.bounds} bounds, {args.state}) vs convergence\n"
                 f"({args.model} plant, other gains at base; black line: margin 0)", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    save_figure(fig, os.path.join(args.out, f"stability_map_{xn}_{yn}.png"), dpi=130)
    plt.close(fig)
    return rec


def paper_section(paper):
    """The paper's gains under every bound set: findings and the ablation, printed."""
    out = {}
    for bn in BOUND_SETS:
        t0 = time.time()
        f = paper_findings(paper, bn)
        f["ablation"] = ablation(paper, bn)
        out[bn] = f
        print(f"--- paper gains, {bn} bounds ({time.time() - t0:.0f} s) ---\n{f.pop('text')}")
    print(findings_table(out))
    return out


@file_system_errors("experiments.stability_map")
def main(argv=None):
    p, args, pairs = parse(argv)
    dtype = setup_precision(args)
    base = resolve_gains(p, args.gains, ["proposed"], dtype)["proposed"] if args.gains else None   # inputs first
    paper = ftcjax.Gains.paper(dtype)
    out = {"precision": "float32" if args.float32 else "float64", "dt": 5e-4, "state": args.state,
           "constants": constants(paper), "paper": {}, **device_summary()}
    print("constants at the paper's gains: " + ", ".join(f"{k} = {v:.6g}" for k, v in out["constants"].items()))
    out["paper"] = paper_section(paper)
    if base is None:  # centre the maps and the random draw on a feasible point near the paper's gains
        base, _ = st.nearest_feasible(paper, bounds_for(args.bounds, paper), target=0.05, state=args.state)
    out["base_gains"] = base.to_dict()
    out["maps"] = [map_pair(args, base, paper, xn, yn, dtype) for xn, yn in pairs]
    out["random"] = {}
    for model in (("matched", "paper") if args.random else ()):
        r = random_check(base, args.random, args.bounds, dtype, seed=args.seed, tol=args.tol, model=model,
                         state=args.state)
        print(f"random check ({model} plant): {r['n_converged']}/{r['n_feasible']} feasible gain sets "
              f"converged ({len(r['counterexamples'])} counterexamples)")
        out["random"][model] = r
    write_json(os.path.join(args.out, "stability_map.json"), out)
    print(f"wrote {args.out}/stability_map.json and {len(pairs)} PNG(s)")


if __name__ == "__main__":
    main()
