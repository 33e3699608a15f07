"""Smallest stability margin (Eq. 52/62, ftcjax.stability) over a 2-D grid of two gains, with the
simulated nominal closed loop's convergence overlaid; and the random-gain "theory meets
simulation" check.

    python -m experiments.stability_map --out results/stability
    python -m experiments.stability_map --pairs K_q:K_omegaf,K_gamma:K_Vf --n 21 --bounds near_hover

Nominal closed loop: the paper's plant (equations.md section 9: motor lag, the coefficient
mismatch the observers absorb) with no wind and no CoM offset, input limits widened so that
nothing saturates, a 1 m step on every axis from hover, the exact (non-smooth) controller.
"Converged": no divergence flag, and the position error norm stays below --tol over the last
second of the horizon.

Writes DIR/stability_map.json (grids, margins, convergence, the paper-gains check, the random
check) and DIR/stability_map_<x>_<y>.png.
"""

from __future__ import annotations

import argparse
import os
import time

from experiments.common import Progress, add_common_args, setup_precision, write_json

BOUND_SETS = ("full_envelope", "near_hover")


def matched_plant(plant, coeffs, Tr=1e-3):
    """The plant the proofs assume (Eq. 14 with exact coefficients): k_f/m = k_t0,
    k_f l1/Jxx = k_phi0, k_f l2/Jyy = k_theta0, k_q/Jzz = k_psi0, and a negligible motor lag."""
    import jax.numpy as jnp
    kf = coeffs.kt0 * plant.m
    J = jnp.stack([kf * plant.l1 / coeffs.kphi0, kf * plant.l2 / coeffs.ktheta0, plant.J[2]])
    return plant.replace(kf=kf, J=J, kq=coeffs.kpsi0 * plant.J[2], Tr=jnp.asarray(Tr, plant.Tr.dtype))


def nominal_scenarios(n, dtype, step=(1.0, 1.0, -1.0), model="matched"):
    """n copies of the nominal (undisturbed, unsaturated) 1 m step scenario. model "matched": the
    plant the proofs assume (``matched_plant``); "paper": the section 9 plant (motor lag 0.05 s,
    about 10 % coefficient mismatch)."""
    import jax.numpy as jnp
    import ftcjax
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
    import numpy as np
    import ftcjax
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
    from ftcjax.stability import StabilityBounds
    return StabilityBounds.full_envelope(gains) if name == "full_envelope" else StabilityBounds.near_hover()


def grid_margins(base, xname, yname, xs, ys, bounds_name):
    """Smallest margin (saturating state) on the grid; (len(ys), len(xs)) array."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from ftcjax.stability import _margins_impl

    def one(x, y):
        g = base.replace(**{xname: x, yname: y})
        return _margins_impl(g, bounds_for(bounds_name, g), True)["smallest"]

    X, Y = np.meshgrid(xs, ys)
    f = jax.jit(jax.vmap(one))
    return np.asarray(f(jnp.asarray(X.ravel()), jnp.asarray(Y.ravel()))).reshape(X.shape)


def random_check(base, n, bounds_name, dtype, seed=0, spread=0.35, tol=0.01, model="matched"):
    """Draw gain sets log-normally around ``base``, keep those whose margins are all positive,
    simulate them; returns a dict with the counts and every feasible-but-not-converged set."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import ftcjax
    from ftcjax.stability import TUNABLE, _margins_impl
    rng = np.random.default_rng(seed)
    names = [k for k in TUNABLE if k not in ("K_1d", "K_2d", "K_3d", "K_4d")]

    @jax.jit
    @jax.vmap
    def smallest(g):
        return _margins_impl(g, bounds_for(bounds_name, g), True)["smallest"]

    kept = []
    for _ in range(20):
        cand = [base.replace(**{k: jnp.asarray(float(getattr(base, k)) * np.exp(spread * rng.standard_normal()), dtype)
                                for k in names}) for _ in range(4 * n)]
        s = np.asarray(smallest(ftcjax.stack(cand)))
        kept += [c for c, v in zip(cand, s) if v > 0]
        if len(kept) >= n:
            break
    kept = kept[:n]
    if not kept:
        return dict(n_feasible=0, n_converged=0, counterexamples=[])
    conv, late, div = nominal_convergence(ftcjax.stack(kept), dtype, tol=tol, model=model)
    bad = [dict(gains={k: float(getattr(g, k)) for k in names}, late_error=float(e), diverged=bool(d))
           for g, c, e, d in zip(kept, conv, late, div) if not c]
    return dict(n_feasible=len(kept), n_converged=int(conv.sum()), late_error_max=float(np.max(late)),
                counterexamples=bad, spread=spread, bounds=bounds_name, tol=tol, model=model)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, "results/stability")
    p.add_argument("--pairs", default="K_q:K_omegaf,K_gamma:K_Vf",
                   help="comma-separated x:y gain pairs (default K_q:K_omegaf,K_gamma:K_Vf)")
    p.add_argument("--n", type=int, default=15, help="grid points per axis (default 15)")
    p.add_argument("--span", type=float, default=8.0,
                   help="each axis spans base/span .. base*span, log-spaced (default 8)")
    p.add_argument("--bounds", choices=BOUND_SETS, default="near_hover",
                   help="bound set for the map (default near_hover; both are reported for the paper's gains)")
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
    dtype = setup_precision(args)
    import jax.numpy as jnp
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import ftcjax
    from ftcjax import stability as st

    os.makedirs(args.out, exist_ok=True)
    paper = ftcjax.Gains.paper(dtype)
    out = {"precision": "float32" if args.float32 else "float64", "dt": 5e-4, "paper": {}}
    for bn in BOUND_SETS:
        r = st.check(paper, bounds_for(bn, paper))
        print(f"--- paper gains, {bn} bounds ---\n{r}")
        near, info = st.nearest_feasible(paper, bounds_for(bn, paper), target=0.02)
        print(f"smallest change restoring every condition ({bn}): "
              + ", ".join(f"{k} x{v:.3g}" for k, v in info["ratio"].items() if abs(v - 1) > 0.01))
        out["paper"][bn] = dict(ok=r.ok, failing=list(r.failing), loops=r.loops,
                                margins=r.margins, restore=info)
    base = ftcjax.Gains.from_json(args.gains, dtype) if args.gains else None
    if base is None:  # centre the maps and the random draw on a feasible point near the paper's gains
        base, _ = st.nearest_feasible(paper, bounds_for(args.bounds, paper), target=0.05)
    out["base_gains"] = base.to_dict()
    pairs = [tuple(s.split(":")) for s in args.pairs.split(",")]
    for xn, yn in pairs:
        for nme in (xn, yn):
            if nme not in st.TUNABLE:
                p.error(f"unknown gain {nme!r}; valid: {', '.join(st.TUNABLE)}")
    out["maps"] = []
    for xn, yn in pairs:
        t0 = time.time()
        xs = float(getattr(base, xn)) * np.geomspace(1 / args.span, args.span, args.n)
        ys = float(getattr(base, yn)) * np.geomspace(1 / args.span, args.span, args.n)
        M = grid_margins(base, xn, yn, xs, ys, args.bounds)
        X, Y = np.meshgrid(xs, ys)
        gb = ftcjax.stack([base.replace(**{xn: jnp.asarray(x, dtype), yn: jnp.asarray(y, dtype)})
                           for x, y in zip(X.ravel(), Y.ravel())])
        prog = Progress(1, f"simulating {X.size} gain sets ({xn} x {yn})")
        conv, late, div = nominal_convergence(gb, dtype, tol=args.tol, model=args.model)
        prog.update()
        conv, late = conv.reshape(X.shape), late.reshape(X.shape)
        feas = M > 0
        disagree = int((feas & ~conv).sum())
        print(f"{xn} x {yn}: {int(feas.sum())}/{feas.size} feasible, {int(conv.sum())} converged, "
              f"{disagree} feasible but not converged, {time.time() - t0:.1f}s")
        out["maps"].append(dict(x=xn, y=yn, xs=xs.tolist(), ys=ys.tolist(), smallest=M.tolist(),
                                converged=conv.tolist(), late_error=np.where(np.isfinite(late), late, -1).tolist(),
                                feasible_not_converged=disagree))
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
        ax.set_title(f"Eq. 52/62 smallest margin ({args.bounds} bounds) vs convergence\n"
                     f"({args.model} plant, other gains at base; black line: margin 0)", fontsize=9)
        ax.legend(loc="lower right", fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, f"stability_map_{xn}_{yn}.png"), dpi=130)
        plt.close(fig)
    out["random"] = {}
    for model in (("matched", "paper") if args.random else ()):
        r = random_check(base, args.random, args.bounds, dtype, seed=args.seed, tol=args.tol, model=model)
        print(f"random check ({model} plant): {r['n_converged']}/{r['n_feasible']} feasible gain sets "
              f"converged ({len(r['counterexamples'])} counterexamples)")
        out["random"][model] = r
    write_json(os.path.join(args.out, "stability_map.json"), out)
    print(f"wrote {args.out}/stability_map.json and {len(pairs)} PNG(s)")


if __name__ == "__main__":
    main()
