"""Check the tuner's reverse-mode gradient against forward mode and central finite differences.

    python -m tuning.gradcheck --horizon 20 --directions 6 --seed 0 --out results/gradcheck

The loss is the tuner's training loss by the path ``tuning.step`` runs (``tuning.sample_costs``
aggregated by the tuner's objective; the reverse-mode gradient is w . the per-sample gradients,
the one ``step`` uses before its robust clip): the Case 2 scenarios of the
tuner's sampler, the smooth training surrogates ``--sign-eps`` and ``--aux-eps``, no cotangent
clip unless ``--aux-grad-clip``), float64. Gains are drawn at +-``--spread`` in log around the
paper's (seed ``--seed``); directions are random unit vectors in the tuner's parameters theta
(log-gains, and the logit of alpha1). For each direction d: the reverse-mode directional
derivative grad(L) . d, the forward-mode one (``jax.jvp``, an independent differentiation of the
same program), and (L(theta + h d) - L(theta - h d)) / 2h for each ``--h``, with their spread
across h; the two one-sided differences at the smallest h count in that spread too (on a rough
loss the central ones can agree with each other by chance, away from the slope that the
one-sided ones bracket; on a smooth loss the one-sided ones differ from the central one by
h |L''| / 2, negligible at the smallest h).

Verdict per direction: the gradient is **wrong** if reverse and forward mode differ by more than
``--forward-tol`` (relative, default 1e-6: both are exact up to round-off); it agrees with the
differences if its distance to their median (relative) is at most their own spread across h
((max - min) / |median|) or ``--tol``, whichever is larger. A direction whose differences
themselves spread by more than ``--tol`` across h has a **rough loss** at that scale (the
surrogate's closed loop amplifies the step), which says nothing against the gradient.

Writes DIR/gradcheck.json (per direction: reverse, forward, the differences at each h, the
one-sided ones, their spread, the relative errors and the verdict; the settings) and DIR/gradcheck.png. With
``--growth``, also the gradient norm at a list of horizons (is the surrogate's sensitivity growing
exponentially?).
Exits with status 1 if some direction fails (wrong gradient, or farther from the differences than
their spread).
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import ftcjax
import tuning
from ftcjax.cli import add_cache_arg, add_plugin_arg, apply_cache_arg, command_parser
from ftcjax.devices import use_all_cores
from ftcjax.files import save_figure, write_json
from ftcjax.sampling import sample_scenarios
from ftcjax.simulate import validate_config
from tuning.parametrize import Parametrization


def _parser():
    p = command_parser(__doc__, epilog=False)
    add_plugin_arg(p)
    a = p.add_argument
    a("--out", default="results/gradcheck", help="output folder (default results/gradcheck)")
    a("--horizon", type=float, default=20.0, help="simulated seconds (default 20, the tuner's)")
    a("--dt", type=float, default=2e-3, help="step, s (default 2e-3, the tuner's)")
    a("--log-every", type=int, default=50)
    a("--samples", type=int, default=8, help="training scenarios in the loss (default 8)")
    a("--directions", type=int, default=6, help="random directions (default 6)")
    a("--seed", type=int, default=0, help="seed of the gains, the directions and the scenarios")
    a("--spread", type=float, default=0.3, help="gains drawn at +-spread in log around the paper's (default 0.3)")
    a("--gains", default=None, help="check at these gains (a gains JSON file) instead of random ones")
    a("--h", default="1e-4,1e-5,1e-6", help="finite-difference steps in theta (default 1e-4,1e-5,1e-6)")
    a("--sign-eps", type=float, default=0.05, help="observer sign surrogate (default 0.05)")
    a("--aux-eps", type=float, default=0.01, help="anti-windup cube-root surrogate (default 0.01)")
    a("--aux-grad-clip", type=float, default=0.0, help="cotangent clip (default 0: off)")
    a(
        "--tol",
        type=float,
        default=1e-4,
        help="relative distance to the differences accepted when their spread is smaller (default 1e-4)",
    )
    a("--forward-tol", type=float, default=1e-6, help="relative reverse-forward agreement to pass (default 1e-6)")
    a("--growth", default="", help="also the gradient norm at these horizons, e.g. 2,5,10,20")
    a("--controller", default="proposed")
    add_cache_arg(p)
    return p


def parse(argv=None):
    p = _parser()
    args = p.parse_args(argv)
    try:
        args.hs = [float(x) for x in args.h.split(",") if x]
        args.growth_list = [float(x) for x in args.growth.split(",") if x]
    except ValueError:
        p.error("--h and --growth take comma-separated numbers")
    if not args.hs or any(h <= 0 for h in args.hs):
        p.error("--h must be numbers > 0")
    for name in ("horizon", "dt", "spread", "tol", "forward_tol"):
        if not getattr(args, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    for name in ("samples", "directions", "log_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.seed < 0:
        p.error("--seed must be >= 0")
    return p, args


def config_for(p, args, T):
    """The training configuration at horizon T: the controller with its own training surrogates."""
    try:
        spec = ftcjax.get_controller(args.controller)
        if spec.configure is not None:
            spec = spec.configure(sign_eps=args.sign_eps, aux_eps=args.aux_eps, aux_grad_clip=args.aux_grad_clip)
        return validate_config(ftcjax.SimConfig(dt=args.dt, duration=T, log_every=args.log_every,
                                                controller=spec, remat=True))
    except ValueError as e:
        p.error(str(e))


def start_and_directions(p, args, par, spec):
    """theta (the --gains file's, or the defaults moved by --spread) and unit directions."""
    rng = np.random.default_rng(args.seed)
    theta0 = np.asarray(par.to_theta(par.base))
    if args.gains:
        try:
            theta = par.to_theta(spec.gains_cls.from_json(args.gains))
        except (OSError, ValueError) as e:
            p.error(f"--gains {args.gains}: {e}")
        rng.uniform(-1, 1, theta0.shape)        # the same directions as a random-gains check
    else:
        theta = jnp.asarray(theta0 + args.spread * rng.uniform(-1, 1, theta0.shape))
    dirs = rng.standard_normal((args.directions, theta0.size))
    return theta, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def main(argv=None):
    p, args = parse(argv)
    apply_cache_arg(args)
    use_all_cores()
    jax.config.update("jax_enable_x64", True)


    cfg = config_for(p, args, args.horizon)
    os.makedirs(args.out, exist_ok=True)
    spec = ftcjax.get_controller(args.controller)
    par = Parametrization(spec.default_gains(), spec.tunable)
    theta, dirs = start_and_directions(p, args, par, spec)
    scs, _ = sample_scenarios(args.seed, args.samples, ftcjax.Scenario.case2())

    def tuner_at(c):      # the tuner whose step this checks: its per-sample path, its objective
        return tuning.Tuner(controller=c.controller, sim=c, surrogate=(), constraint=None)

    def loss(th, c):
        t = tuner_at(c)
        return t.objective.aggregate(tuning.sample_costs(t, par.base, th, scs).J)

    def step_gradient(th, c):
        """The gradient tuning.step uses, before its robust clip: w . (per-sample reverse-mode gradients)."""
        t = tuner_at(c)
        sc, G = tuning.sample_costs(t, par.base, th, scs, "reverse")
        return t.objective.aggregate(sc.J), t.objective.weights(sc.J) @ G

    f = jax.jit(lambda th: loss(th, cfg))
    t0 = time.time()
    value, grad = jax.jit(lambda th: step_gradient(th, cfg))(theta)
    grad, t_grad = np.asarray(grad), time.time() - t0
    print(f"loss {float(value):.6g}, |grad| {np.linalg.norm(grad):.4g} ({t_grad:.0f} s, horizon {args.horizon} s, "
          f"{args.samples} samples)", flush=True)
    fwd = jax.jit(lambda th, d: jax.jvp(lambda t: loss(t, cfg), (th,), (d,))[1])
    L0 = float(f(theta))             # the differences' own program (not the gradient's), for one-sided ones
    rows = [direction_row(i, float(grad @ d), float(fwd(theta, jnp.asarray(d))),
                          *differences(lambda x: float(f(jnp.asarray(x))), np.asarray(theta), d, args.hs, L0),
                          args.tol, args.forward_tol) for i, d in enumerate(dirs)]
    for r in rows:
        print(f"direction {r['direction']}: reverse {r['reverse']:+.8e} forward {r['forward']:+.8e} "
              f"(rel {r['forward_rel_error']:.1e}); " + "  ".join(f"fd(h={h}) {v:+.8e}" for h, v in r["fd"].items())
              + f" (spread {r['fd_spread']:.1e}) -> {r['verdict']}", flush=True)
    norms = []
    for T in args.growth_list:
        c = config_for(p, args, T)
        gT = np.asarray(jax.jit(lambda th, c=c: step_gradient(th, c)[1])(theta))
        norms.append(dict(horizon=T, grad_norm=float(np.linalg.norm(gT)), finite=bool(np.all(np.isfinite(gT)))))
        print(f"horizon {T:g} s: |grad| {norms[-1]['grad_norm']:.4g}", flush=True)
    out = result(args, par, value, grad, t_grad, theta, rows, norms)
    write_json(os.path.join(args.out, "gradcheck.json"), out)
    _figure(out, os.path.join(args.out, "gradcheck.png"))
    print(f"reverse vs forward mode: worst relative difference {out['worst_forward_rel_error']:.1e} "
          f"(tol {args.forward_tol:g}); reverse vs differences: worst best-h error {out['worst_best_rel_error']:.1e}, "
          f"{out['rough_directions']} of {len(rows)} directions with a rough loss (differences spread > "
          f"{args.tol:g}) -> {'PASS' if out['passed'] else 'FAIL'}; wrote {args.out}/gradcheck.json, gradcheck.png")
    return 0 if out["passed"] else 1


def result(args, par, value, grad, t_grad, theta, rows, norms):
    """gradcheck.json's content."""
    settings = {k: v for k, v in vars(args).items() if k not in ("hs", "growth_list")}
    return dict(settings=dict(settings, precision="float64", devices=jax.device_count(), names=list(par.names)),
                loss=float(value), grad_norm=float(np.linalg.norm(grad)), grad_finite=bool(np.all(np.isfinite(grad))),
                grad_seconds=t_grad, theta=np.asarray(theta).tolist(), directions=rows,
                worst_best_rel_error=max(r["best_rel_error"] for r in rows),
                worst_forward_rel_error=max(r["forward_rel_error"] for r in rows),
                rough_directions=sum(r["rough"] for r in rows),
                passed=all(r["passed"] for r in rows) and bool(np.all(np.isfinite(grad))), growth=norms)


def differences(loss, theta, d, hs, L0):
    """The central differences (L(theta + h d) - L(theta - h d)) / 2h for each h in ``hs``, and the
    two one-sided ones at the smallest h, (L(theta + h d) - L0) / h and (L0 - L(theta - h d)) / h
    (their truncation, h |L''| / 2, is negligible there; on a rough loss they bracket the slope
    where the central ones can agree with each other by chance): ({h: central}, (forward, backward))."""
    vals = {h: (loss(theta + d * h), loss(theta - d * h)) for h in hs}
    h0 = min(hs)
    lp, lm = vals[h0]
    return {h: (p - m) / (2 * h) for h, (p, m) in vals.items()}, ((lp - L0) / h0, (L0 - lm) / h0)


def direction_row(i, rev, fwd, fds, one_sided, tol, forward_tol):
    """One direction's record and verdict (module docstring): reverse ``rev``, forward ``fwd``,
    central differences ``fds`` {h: value}, the one-sided differences ``one_sided`` at the
    smallest h (``differences``; an empty tuple: none). The spread is that of all of them."""
    vals = list(fds.values())
    med = statistics.median(vals)
    scale = max(abs(med), 1e-300)
    rel = {h: abs(rev - v) / max(abs(v), 1e-300) for h, v in fds.items()}
    spread = (max(vals + list(one_sided)) - min(vals + list(one_sided))) / scale
    fwd_rel = abs(rev - fwd) / max(abs(fwd), 1e-300)
    dist = abs(rev - med) / scale          # reverse against the differences' median
    within = dist <= max(tol, spread)
    fwd_ok = fwd_rel <= forward_tol
    rough = spread > tol
    verdict = ("wrong gradient (reverse != forward mode)" if not fwd_ok else
               "farther from the differences than their spread" if not within else
               "rough loss (the differences move across h); gradient exact" if rough else "exact")
    return dict(
        direction=i,
        reverse=rev,
        forward=fwd,
        forward_rel_error=fwd_rel,
        fd={f"{h:g}": v for h, v in fds.items()},
        one_sided=list(one_sided),
        rel_error={f"{h:g}": v for h, v in rel.items()},
        best_rel_error=min(rel.values()),
        fd_spread=spread,
        fd_distance=dist,
        rough=rough,
        within_fd_spread=within,
        forward_ok=fwd_ok,
        passed=fwd_ok and within,
        verdict=verdict,
    )


def _figure(out, path):
    import matplotlib  # noqa: PLC0415  (only to draw: importing tuning stays light, picks no display)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  (after the Agg backend is chosen)
    fig, ax = plt.subplots(1, 2 if out["growth"] else 1, figsize=(11 if out["growth"] else 6, 4), squeeze=False)
    a = ax[0, 0]
    for r in out["directions"]:
        hs = [float(h) for h in r["rel_error"]]
        a.loglog(hs, [max(v, 1e-17) for v in r["rel_error"].values()], "o-", label=f"direction {r['direction']}")
    a.axhline(out["settings"]["tol"], color="k", ls="--", lw=0.8, label="tolerance")
    a.set_xlabel("finite-difference step h (theta units)")
    a.set_ylabel("|reverse - central FD| / |FD|")
    s = out["settings"]
    a.set_title(
        f"reverse mode vs FD: {s['horizon']:g} s, dt {s['dt']:g}, {s['samples']} samples,\n"
        f"sign_eps {s['sign_eps']:g}, aux_eps {s['aux_eps']:g}, clip {s['aux_grad_clip']:g}, float64",
        fontsize=9,
    )
    a.legend(fontsize=7)
    if out["growth"]:
        b = ax[0, 1]
        b.semilogy([g["horizon"] for g in out["growth"]], [g["grad_norm"] for g in out["growth"]], "o-")
        b.set_xlabel("horizon (s)"), b.set_ylabel("|grad L|"), b.set_title("gradient norm against horizon", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
