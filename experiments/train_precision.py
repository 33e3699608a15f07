"""Training precision, measured: do float32 per-sample gradients of the tuning loss agree with
float64 ones over the tuner's horizon?

    python -m experiments.train_precision --out results/train_precision

Draws ``--samples`` fresh Case 2 flights (seed ``--seed``, one neither training nor validation of
``tuning.tune``'s defaults uses) in float64, casts the same draws to float32, and computes each
flight's reverse-mode gradient of its tuning cost in both precisions on the tuner's own path
(``tuning.sample_costs``, the training surrogate, the README's training settings: dt 2 ms, 20 s,
log every 50) at the paper's gains (or ``--gains``). Reports, against float64 as the reference:

* per flight: the cosine of the two gradients and the relative norm error |g32 - g64| / |g64|
  (flights that crashed in either precision have no gradient and are counted apart);
* the batch gradients the tuner steps with: the objective's weighted sum w . G (exact) and the
  robust combination (``tuning.estimators.robust_combine``, clip 5 x median), their cosine and
  relative error;
* the relative difference of the batch loss.

Writes DIR/train_precision.json and DIR/train_precision.png (per-flight 1 - cosine, sorted).
"""

from __future__ import annotations

import os
import sys
import time

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import ftcjax
import tuning
from ftcjax.cli import (
    add_cache_arg,
    add_plugin_arg,
    apply_cache_arg,
    command_parser,
    file_system_errors,
    prepare_out,
    save_figure,
    write_json,
)
from ftcjax.devices import use_all_cores
from ftcjax.sampling import sample_scenarios
from tuning.estimators import robust_combine


def parse(argv=None):
    p = command_parser(__doc__)
    add_plugin_arg(p)
    p.add_argument("--out", default="results/train_precision")
    p.add_argument("--samples", type=int, default=64, help="fresh flights (default 64)")
    p.add_argument("--seed", type=int, default=20261217, help="seed of the draws (default 20261217)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20, the tuner's)")
    p.add_argument("--controller", default="proposed")
    p.add_argument("--gains", default=None, help="gains JSON to differentiate at (default: the controller's defaults)")
    add_cache_arg(p)
    args = p.parse_args(argv)
    if args.samples < 2:
        p.error(f"--samples must be >= 2, got {args.samples}")
    if not (args.duration > 0):
        p.error(f"--duration must be > 0, got {args.duration}")
    return p, args


def _cos(a, b):
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else float("nan")


def _rel(a, ref):
    n = np.linalg.norm(ref)
    return float(np.linalg.norm(a - ref) / n) if n > 0 else float("nan")


def measure(args):
    tuner = tuning.Tuner(controller=args.controller, sim=tuning.TRAIN_SIM.replace(duration=args.duration))
    spec = ftcjax.get_controller(args.controller)
    g64 = spec.gains_cls.from_json(args.gains, jnp.float64) if args.gains else spec.default_gains(jnp.float64)
    batch64, _ = sample_scenarios(args.seed, args.samples, ftcjax.Scenario.named("case2", jnp.float64))
    out = {}
    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        g, batch = ftcjax.tree_cast((g64, batch64), dtype)
        if jax.device_count() > 1 and args.samples % jax.device_count() == 0:
            batch = ftcjax.shard_samples(batch)
        theta = tuning.parametrization(tuner, g).to_theta(g)
        t0 = time.time()
        sc, G = jax.jit(lambda th, b, g=g: tuning.sample_costs(tuner, g, th, b, "reverse"))(theta, batch)
        G = np.asarray(G, np.float64)
        sys.stderr.write(f"{name}: {time.time() - t0:.0f} s (with compilation)\n")
        w = np.asarray(tuner.objective.weights(jnp.asarray(sc.J)), np.float64)
        out[name] = dict(G=G, J=np.asarray(sc.J, np.float64), crashed=np.asarray(sc.crashed), w=w)
    a, b = out["float64"], out["float32"]
    ok = ~a["crashed"] & ~b["crashed"] & np.all(np.isfinite(a["G"]), 1) & np.all(np.isfinite(b["G"]), 1)
    cos = np.array([_cos(b["G"][i], a["G"][i]) for i in range(args.samples)])
    rel = np.array([_rel(b["G"][i], a["G"][i]) for i in range(args.samples)])
    w = a["w"]                                       # float64's weights for both: the same flights weigh
    exact = {k: w @ np.where(ok[:, None], out[k]["G"], 0.0) for k in out}
    robust = {k: np.asarray(robust_combine(jnp.asarray(w), jnp.asarray(out[k]["G"]), jnp.asarray(ok), 5.0)[1])
              for k in out}
    loss = {k: float(out[k]["w"] @ out[k]["J"]) for k in out}
    per = cos[ok]
    return dict(
        settings=dict(
            samples=args.samples,
            seed=args.seed,
            controller=args.controller,
            gains=args.gains or "defaults",
            dt=tuner.sim.dt,
            duration=args.duration,
            log_every=tuner.sim.log_every,
            surrogate=dict(tuner.surrogate),
            reference="float64",
            devices=jax.device_count(),
        ),
        flights_compared=int(ok.sum()),
        crashed_float64=int(a["crashed"].sum()),
        crashed_float32=int(b["crashed"].sum()),
        per_sample_cosine=dict(
            min=float(per.min()),
            p05=float(np.percentile(per, 5)),
            median=float(np.median(per)),
            below_0_999=int((per < 0.999).sum()),
            below_0_99=int((per < 0.99).sum()),
        ),
        per_sample_rel_norm_error=dict(
            median=float(np.median(rel[ok])), p95=float(np.percentile(rel[ok], 95)), max=float(rel[ok].max())
        ),
        batch_exact=dict(
            cosine=_cos(exact["float32"], exact["float64"]), rel_error=_rel(exact["float32"], exact["float64"])
        ),
        batch_robust=dict(
            cosine=_cos(robust["float32"], robust["float64"]), rel_error=_rel(robust["float32"], robust["float64"])
        ),
        loss=dict(
            float64=loss["float64"],
            float32=loss["float32"],
            rel_diff=abs(loss["float32"] - loss["float64"]) / abs(loss["float64"]),
        ),
        per_sample=dict(cosine=cos.tolist(), rel_norm_error=rel.tolist(), compared=ok.tolist()),
    )


def figure(res, path):
    matplotlib.use("Agg")
    cos = np.asarray(res["per_sample"]["cosine"])[np.asarray(res["per_sample"]["compared"])]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(np.sort(np.maximum(1 - cos, 1e-16))[::-1], "o", ms=3)
    ax.axhline(1e-3, color="r", lw=0.8, label="cosine 0.999")
    ax.set_xlabel("flight (sorted)")
    ax.set_ylabel("1 - cos(g32, g64)")
    ax.set_title(f"float32 vs float64 per-flight gradients, {res['settings']['duration']:g} s, dt "
                 f"{res['settings']['dt'] * 1e3:g} ms", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


@file_system_errors("experiments.train_precision")
def main(argv=None):
    p, args = parse(argv)
    prepare_out(p, args.out, ("train_precision.json", "train_precision.png"))
    apply_cache_arg(args)
    use_all_cores()
    jax.config.update("jax_enable_x64", True)
    res = measure(args)
    write_json(os.path.join(args.out, "train_precision.json"), res)
    figure(res, os.path.join(args.out, "train_precision.png"))
    c, be, br = res["per_sample_cosine"], res["batch_exact"], res["batch_robust"]
    print(f"{res['flights_compared']} flights: per-flight cosine min {c['min']:.6f}, median {c['median']:.8f}, "
          f"{c['below_0_999']} below 0.999; batch gradient cosine {be['cosine']:.8f} (exact), {br['cosine']:.8f} "
          f"(robust); relative error {be['rel_error']:.2e} / {br['rel_error']:.2e}; loss {res['loss']['rel_diff']:.1e}")
    print(f"wrote {args.out}/train_precision.json, train_precision.png")


if __name__ == "__main__":
    main()
