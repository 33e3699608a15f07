"""Which term makes the exact controller's reverse pass overflow: gradients with the derivative of
xi cut (stop-gradient) in one group of terms at a time.

    python -m experiments.overflow_ablation --horizon 8 --samples 8 --out results/overflow

For the diagnosis only: the script builds variants of the paper's controller step from its own
source, with ``jax.lax.stop_gradient`` around xi in the named terms (values unchanged: every
variant has the same loss), registers each under a temporary name, and measures the norm of
the tuning loss's gradient (Case 2 sampled scenarios, smooth observer sign 0.05, the exact cube
root, no clip, float64). A group whose cut makes the gradient finite and moderate is the one
through which it overflows. Writes DIR/overflow_ablation.json.
"""

from __future__ import annotations

import functools
import inspect
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import ftcjax
from ftcjax.cli import command_parser, prepare_out, setup_precision, write_json
from ftcjax.controllers import paper
from ftcjax.sampling import sample_scenarios
from tuning.objective import batch_loss
from tuning.parametrize import Parametrization

GROUPS = {
    "none (exact)": [],
    "commands: xi^(2 alpha1 - 1) in u_t,c and U_M,c (Eq. 29, 42)": [
        (
            "smooth_sig(xi_t, 2.0 * a1 - 1.0, aux_eps)",
            "smooth_sig(jax.lax.stop_gradient(xi_t), 2.0 * a1 - 1.0, aux_eps)",
        ),
        (
            "smooth_sig(xi_M, 2.0 * a1 - 1.0, aux_eps)",
            "smooth_sig(jax.lax.stop_gradient(xi_M), 2.0 * a1 - 1.0, aux_eps)",
        ),
    ],
    "decay: K_chi |xi|^(alpha1 + 2) (Eq. 30, 43)": [
        ("-gains.K_chit * sig(xi_t, a1 + 2.0)", "-gains.K_chit * sig(jax.lax.stop_gradient(xi_t), a1 + 2.0)"),
        ("-gains.K_chiM * sig(xi_M, a1 + 2.0)", "-gains.K_chiM * sig(jax.lax.stop_gradient(xi_M), a1 + 2.0)"),
    ],
    "f_chi xi (Eq. 30, 43)": [
        ("gains.K_chitf * f_chit * xi_t", "gains.K_chitf * f_chit * jax.lax.stop_gradient(xi_t)"),
        ("gains.K_chiMf * f_chiM * xi_M", "gains.K_chiMf * f_chiM * jax.lax.stop_gradient(xi_M)"),
    ],
    "U_1^alpha1 xi^2 (Eq. 30, 43)": [
        ("+ sig(U_t1, a1) * xi_t * xi_t)", "+ sig(U_t1, a1) * jax.lax.stop_gradient(xi_t * xi_t))"),
        ("+ sig(U_M1, a1) * xi_M * xi_M)", "+ sig(U_M1, a1) * jax.lax.stop_gradient(xi_M * xi_M))"),
    ],
}
GROUPS["all three terms of the chi dynamics"] = sum((GROUPS[k] for k in list(GROUPS)[2:5]), [])


# The functions of one controller step, rebuilt together so that paper_step calls the edited ones.
STEP_FUNCTIONS = ("position_step", "thrust_step", "attitude_step", "rate_step", "anti_windup_update",
                  "observers_update", "paper_step")


def variant_step(paper, edits):
    """paper_step rebuilt with the textual edits applied to the step's functions (each edit must
    occur exactly once among them)."""
    srcs = {f: inspect.getsource(getattr(paper, f)) for f in STEP_FUNCTIONS}
    for old, new in edits:
        hits = [f for f in srcs if old in srcs[f]]
        if len(hits) != 1 or srcs[hits[0]].count(old) != 1:
            raise RuntimeError(f"the controller's source changed: {old!r} found in {hits}")
        srcs[hits[0]] = srcs[hits[0]].replace(old, new)
    ns = dict(paper.__dict__)
    for f in STEP_FUNCTIONS:
        exec(compile(srcs[f], paper.__file__, "exec"), ns)
    return ns["paper_step"]


def main(argv=None):
    p = command_parser(__doc__, epilog=False)
    p.add_argument("--out", default="results/overflow")
    p.add_argument("--horizon", type=float, default=8.0, help="seconds (default 8: beyond the ~7 s where it overflows)")
    p.add_argument("--samples", type=int, default=8, help="training scenarios (default 8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dt", type=float, default=2e-3)
    args = p.parse_args(argv)
    if args.samples < 1 or not args.horizon > 0 or args.seed < 0:
        p.error("--samples must be >= 1, --horizon > 0, --seed >= 0")
    prepare_out(p, args.out, files=("overflow_ablation.json",))
    args.float32 = False
    setup_precision(args)


    g0 = ftcjax.Gains.paper()
    par = Parametrization(g0, ftcjax.get_controller("proposed").tunable)
    scs, _ = sample_scenarios(args.seed, args.samples, ftcjax.Scenario.case2())
    base = ftcjax.get_controller("proposed")
    rows = []
    for i, (label, edits) in enumerate(GROUPS.items()):
        name = f"overflow_ablation_{i}"         # one name per variant: its own compiled program
        variant = paper.PaperVariant(sign_eps=0.05)
        spec = ftcjax.ControllerSpec(name, functools.partial(paper.paper_init, variant=variant),
                                     functools.partial(variant_step(paper, edits), variant=variant),
                                     ftcjax.Gains, tunable=base.tunable)
        ftcjax.register_controller(spec)
        try:
            cfg = ftcjax.SimConfig(dt=args.dt, duration=args.horizon, log_every=50, remat=True, controller=name)
            t0 = time.time()
            v, gr = jax.jit(jax.value_and_grad(lambda th, cfg=cfg: batch_loss(cfg, par.to_gains(th), scs)[0]))(
                par.to_theta(g0)
            )
            rows.append(dict(cut=label, loss=float(v), grad_norm=float(jnp.linalg.norm(gr)),
                             finite=bool(np.all(np.isfinite(np.asarray(gr)))), seconds=time.time() - t0))
        finally:
            ftcjax.unregister_controller(name)
        print(f"{label:62s} loss {rows[-1]['loss']:.6f}  |grad| {rows[-1]['grad_norm']:.4g}", flush=True)
    write_json(os.path.join(args.out, "overflow_ablation.json"),
               dict(settings=dict(vars(args), precision="float64", sign_eps=0.05, aux_eps=0.0,
                                  devices=jax.device_count()), rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
