"""Gradient-based gain tuning over Monte Carlo scenario batches, inside the stability conditions.

    python -m tuning.tune --scenario case2 --samples 256 --iters 200 --out DIR
    python -m tuning.tune --resume DIR                 # continue an interrupted run
    python -m tuning.tune --method es ...              # black-box baseline, same rollout budget

Method (``--method adam``, the default): every gain of the paper's controller and alpha1 are
parametrised so that positivity and 2/3 < alpha1 < 1 hold by construction (tuning/parametrize.py);
the loss (tuning/loss.py) is the mean over a training batch (``--samples``, seed ``--seed``) of the
time-integrated squared position error plus small penalties, on a smooth surrogate of the observers'
sign (``--sign-eps``, training only); optax Adam with global-norm gradient clipping; reverse mode
through ``lax.scan`` with ``jax.checkpoint`` per logged block (``SimConfig.remat``) so memory stays
bounded, or forward mode (``--grad-mode forward``, jacfwd; cheaper for few gains).

Long horizons: the anti-windup states' dynamics are not Lipschitz at xi = 0 (in the cubic
coordinates chi = xi^3/3, d chi_{k+1}/d chi_k ~ 1 + 2 dt |U|^alpha1 / xi when an input saturates
while xi ~ 0), so on Case 2 beyond ~7 s the unclipped reverse pass overflows (1e120, then NaN).
The tuner clips the cotangent of chi_t, chi_M at every step to +-``--aux-grad-clip`` (default 1e3;
``SimConfig.aux_grad_clip``), training only: values are unchanged, and the finite-difference test
on 0.5 s still matches to 1e-4.

Stability conditions (ftcjax.stability, Eq. 52/62, bounds ``--bounds``): **a log-barrier plus
feasibility backtracking**. The objective adds -mu log(s) with s the smallest relative margin, so
the gradient turns away from the boundary before reaching it; and a step whose new gains have
s <= ``--margin-floor`` is halved until it does not (up to 12 times, else skipped), so that every
iterate keeps every margin positive, exactly (projection onto the feasible set has no closed form;
the barrier alone cannot guarantee it with a finite step). If the starting gains violate a
condition, a first phase ("restore", recorded in the history) raises s by normalised gradient
ascent until s > the floor.

Validation: every ``--val-every`` iterations, on a held-out batch drawn with seed ``--seed + 1``
(``--val-samples``), with the exact non-smooth controller at ``--val-dt``.

Any registered controller can be tuned (``--controller``, e.g. ``apm``, ``px4``, ``se3``: their
``TUNABLE`` gains, log-parametrised; the stability conditions apply to the paper's law only).

Writes DIR/tuned_gains.json (the last iterate; ``Gains.from_json``), DIR/best_gains.json (the
iterate with the lowest validation RMSE so far, marked ``best`` in the history), DIR/history.json, DIR/config.json,
DIR/checkpoint.npz (every ``--ckpt-every`` iterations: parameters, optimiser state, iteration),
DIR/tune_loss.png, DIR/tune_gains.png, DIR/tune_tracking.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

DEFAULTS = dict(scenario="case2", samples=256, val_samples=1024, iters=200, lr=0.05, clip=1.0,
                val_every=20, ckpt_every=5, seed=0, duration=20.0, dt=1e-3, val_dt=1e-3, log_every=50,
                sign_eps=0.05, aux_grad_clip=1e3, cvar=None, bounds="near_hover", margin_floor=0.01, barrier=0.01,
                grad_mode="reverse", method="adam", controller="proposed", population=8, es_sigma=0.1,
                float32=False, gains=None, w_sat=0.01, w_effort=1e-3, restore_step=0.05, restore_iters=300)


def _parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--out", default="results/tune", help="output folder (default results/tune)")
    a("--resume", default=None, help="continue the run saved in this folder (its settings are reused)")
    a("--scenario", choices=("case2", "case1"), default=DEFAULTS["scenario"])
    a("--samples", type=int, default=DEFAULTS["samples"], help="training scenarios (default 256)")
    a("--val-samples", type=int, default=DEFAULTS["val_samples"], help="held-out scenarios (default 1024)")
    a("--iters", type=int, default=DEFAULTS["iters"], help="optimiser iterations (default 200)")
    a("--lr", type=float, default=DEFAULTS["lr"], help="Adam step size in log-gain (default 0.05)")
    a("--clip", type=float, default=DEFAULTS["clip"], help="global-norm gradient clip (default 1)")
    a("--val-every", type=int, default=DEFAULTS["val_every"])
    a("--ckpt-every", type=int, default=DEFAULTS["ckpt_every"])
    a("--seed", type=int, default=DEFAULTS["seed"], help="training seed; validation uses seed + 1")
    a("--duration", type=float, default=DEFAULTS["duration"], help="simulated seconds (default 20)")
    a("--dt", type=float, default=DEFAULTS["dt"], help="training step, s (default 1e-3)")
    a("--val-dt", type=float, default=DEFAULTS["val_dt"], help="validation step, s (default 1e-3)")
    a("--log-every", type=int, default=DEFAULTS["log_every"])
    a("--sign-eps", type=float, default=DEFAULTS["sign_eps"],
      help="smooth observer sign for training (SimConfig.sign_eps; 0: exact; default 0.05)")
    a("--aux-grad-clip", type=float, default=DEFAULTS["aux_grad_clip"],
      help="clip the reverse-mode cotangent of the anti-windup states per step (SimConfig.aux_grad_clip; "
           "0: off; default 1e3)")
    a("--cvar", type=float, default=None, help="optimise CVaR at this level (e.g. 0.9) instead of the mean")
    a("--bounds", choices=("near_hover", "full_envelope"), default=DEFAULTS["bounds"],
      help="bound set of the stability conditions (default near_hover)")
    a("--margin-floor", type=float, default=DEFAULTS["margin_floor"],
      help="every iterate keeps the smallest relative margin above this (default 0.01)")
    a("--barrier", type=float, default=DEFAULTS["barrier"], help="log-barrier weight mu (default 0.01)")
    a("--grad-mode", choices=("reverse", "forward"), default=DEFAULTS["grad_mode"])
    a("--method", choices=("adam", "es"), default=DEFAULTS["method"],
      help="adam (gradients) or es (black-box evolution strategy with the same rollout budget)")
    a("--controller", default=DEFAULTS["controller"], help="controller name (default proposed)")
    a("--population", type=int, default=DEFAULTS["population"], help="ES population (default 8)")
    a("--es-sigma", type=float, default=DEFAULTS["es_sigma"], help="ES perturbation in log-gain (default 0.1)")
    a("--float32", action="store_true", help="float32 (default float64)")
    a("--gains", default=None, help="starting gains JSON (default the paper's)")
    a("--w-sat", type=float, default=DEFAULTS["w_sat"])
    a("--w-effort", type=float, default=DEFAULTS["w_effort"])
    return p


def _validate(p, c):
    for k in ("samples", "val_samples", "iters", "val_every", "ckpt_every", "log_every", "population"):
        if c[k] < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1, got {c[k]}")
    for k in ("lr", "clip", "duration", "dt", "val_dt", "es_sigma"):
        if not c[k] > 0:
            p.error(f"--{k.replace('_', '-')} must be > 0, got {c[k]}")
    if not 0 <= c["margin_floor"] < 1:
        p.error("--margin-floor must be in [0, 1)")
    if c["cvar"] is not None and not 0 < c["cvar"] < 1:
        p.error("--cvar must be in (0, 1)")
    for dt in (c["dt"], c["val_dt"]):
        n = round(c["duration"] / dt)
        if abs(n * dt - c["duration"]) > 1e-9 * c["duration"] or n % c["log_every"]:
            p.error(f"--duration must be a multiple of dt x --log-every for dt={dt}")


class Tuner:
    """The tuning state machine: build with a settings dict (DEFAULTS keys), then ``run``."""

    def __init__(self, c, out):
        import jax
        import jax.numpy as jnp
        import optax
        import ftcjax
        from ftcjax import stability as st
        from ftcjax.sampling import sample_scenarios
        from tuning.loss import LossConfig, batch_loss, per_sample_cost
        from tuning.parametrize import PAPER_TUNED, Parametrization

        self.c, self.out = c, out
        self.jax, self.jnp = jax, jnp
        dtype = jnp.float32 if c["float32"] else jnp.float64
        self.dtype = dtype
        spec = ftcjax.get_controller(c["controller"])
        self.paper_like = spec.gains_cls is ftcjax.Gains
        if c["gains"]:
            g0 = spec.gains_cls.from_json(c["gains"], dtype)
        else:
            g0 = spec.gains_cls.paper(dtype) if hasattr(spec.gains_cls, "paper") else spec.gains_cls.default(dtype)
        if self.paper_like and c["controller"] == "bs":
            names = tuple(n for n in PAPER_TUNED if n != "alpha1")
        elif self.paper_like:
            names = PAPER_TUNED
        else:
            names = tuple(getattr(spec.gains_cls, "TUNABLE", ()))
        self.par = Parametrization(g0, names)
        self.g0 = g0
        base = (ftcjax.Scenario.case2 if c["scenario"] == "case2" else ftcjax.Scenario.case1)(dtype)
        self.train, self.train_params = sample_scenarios(c["seed"], c["samples"], base)
        self.val, _ = sample_scenarios(c["seed"] + 1, c["val_samples"], base)
        if jax.device_count() > 1:
            self.train = ftcjax.shard_samples(self.train)
        self.cfg = ftcjax.SimConfig(dt=c["dt"], duration=c["duration"], log_every=c["log_every"],
                                    controller=c["controller"], remat=True, sign_eps=c["sign_eps"],
                                    aux_grad_clip=c.get("aux_grad_clip", 0.0))
        self.val_cfg = ftcjax.SimConfig(dt=c["val_dt"], duration=c["duration"], log_every=c["log_every"],
                                        controller=c["controller"])
        self.lc = LossConfig(c["w_sat"], c["w_effort"], c["cvar"]).validate()
        self.bounds = st.StabilityBounds.near_hover() if c["bounds"] == "near_hover" else None
        self._per_sample_cost = per_sample_cost

        def smallest(theta):
            if not self.paper_like:
                return jnp.asarray(1.0, dtype)
            g = self.par.to_gains(theta)
            b = st.StabilityBounds.full_envelope(g) if self.bounds is None else self.bounds
            return st.margins(g, b)["smallest"]

        def objective(theta, scs):
            loss, aux = batch_loss(self.cfg, self.par.to_gains(theta), scs, self.lc)
            s = smallest(theta)
            bar = -c["barrier"] * jnp.log(jnp.maximum(s, 1e-12)) if self.paper_like else 0.0
            return loss + bar, dict(aux, loss=loss, smallest=s)

        if c["grad_mode"] == "reverse":
            vg = jax.value_and_grad(objective, has_aux=True)
        else:
            def vg(theta, scs):
                val = objective(theta, scs)
                J = jax.jacfwd(lambda th: objective(th, scs)[0])(theta)
                return val, J
        self.vg = jax.jit(vg)
        self.fwd = jax.jit(lambda th, scs: objective(th, scs))
        self.smallest = jax.jit(smallest)
        self.sgrad = jax.jit(jax.value_and_grad(smallest))
        self.opt = optax.chain(optax.clip_by_global_norm(c["clip"]), optax.adam(c["lr"]))

    # -- validation on the exact controller
    def validate(self, theta):
        import numpy as np
        import ftcjax
        g = self.par.to_gains(theta)
        log = ftcjax.rollout_batch(self.val_cfg, g, self.val)
        J, _ = self._per_sample_cost(log, self.val, self.val_cfg.dt * self.val_cfg.log_every, self.lc)
        ok = ~np.asarray(log.diverged)
        rmse = np.sqrt(np.mean(np.sum(np.asarray(log.pos_error) ** 2, -1), -1))
        return dict(val_loss=float(np.asarray(J)[ok].mean()) if ok.any() else None,
                    val_rmse=float(rmse[ok].mean()) if ok.any() else None, val_diverged=int((~ok).sum())), log

    # -- checkpoints
    def save(self, theta, state, it, history, phase_done):
        import numpy as np
        leaves = self.jax.tree_util.tree_leaves(state)
        tmp = os.path.join(self.out, "checkpoint.tmp.npz")
        np.savez(tmp, theta=np.asarray(theta), iteration=it, restore_done=phase_done,
                 **{f"opt_{i}": np.asarray(l) for i, l in enumerate(leaves)})
        os.replace(tmp, os.path.join(self.out, "checkpoint.npz"))
        _write(os.path.join(self.out, "history.json"), history)

    def load(self, theta_like, state_like):
        import numpy as np
        d = np.load(os.path.join(self.out, "checkpoint.npz"))
        leaves, tdef = self.jax.tree_util.tree_flatten(state_like)
        new = [self.jnp.asarray(d[f"opt_{i}"], dtype=l.dtype) for i, l in enumerate(leaves)]
        with open(os.path.join(self.out, "history.json")) as fh:
            history = json.load(fh)
        return (self.jnp.asarray(d["theta"], self.dtype), self.jax.tree_util.tree_unflatten(tdef, new),
                int(d["iteration"]), history, bool(d["restore_done"]))

    def run(self, resume=False, progress=True):
        import numpy as np
        jnp, c = self.jnp, self.c
        theta = self.par.to_theta(self.g0).astype(self.dtype)
        state = self.opt.init(theta)
        history, start, restored = [], 0, False
        if resume:
            theta, state, start, history, restored = self.load(theta, state)
        t0 = time.time() - (history[-1]["elapsed"] if history else 0.0)
        floor = c["margin_floor"]
        if not history:  # the starting gains themselves, before any change
            v, _ = self.validate(theta)
            history.append(dict(phase="initial", iter=-1, smallest_margin=float(self.smallest(theta)),
                                elapsed=time.time() - t0, **v))
        # Phase 1: restore feasibility (recorded), unless done before the checkpoint.
        if self.paper_like and not restored:
            for k in range(c["restore_iters"]):
                s, gs = self.sgrad(theta)
                if float(s) > floor:
                    break
                theta = theta + c["restore_step"] * gs / jnp.maximum(jnp.linalg.norm(gs), 1e-30)
                history.append(dict(phase="restore", iter=k, smallest_margin=float(s), elapsed=time.time() - t0))
            s = float(self.smallest(theta))
            if s <= floor:
                raise RuntimeError(f"could not reach the stability conditions (smallest margin {s:.3g}) "
                                   f"in {c['restore_iters']} restore steps")
            state = self.opt.init(theta)
        restored = True
        if history[-1].get("phase") in ("restore", "initial"):
            v, _ = self.validate(theta)
            history.append(dict(phase="start", iter=start - 1, smallest_margin=float(self.smallest(theta)),
                                elapsed=time.time() - t0, **v))
            self.save(theta, state, start, history, restored)
        budget = c["iters"]
        it = start
        es = c["method"] == "es"
        key = self.jax.random.PRNGKey(c["seed"] + 7)
        while it < budget:
            rec = dict(phase="tune" if not es else "es", iter=it)
            if not es:
                (obj, aux), g = self.vg(theta, self.train)
                updates, new_state = self.opt.update(g, state, theta)
                step = updates
                for _ in range(12):  # feasibility backtracking: every iterate keeps s > floor
                    cand = theta + step
                    if not self.paper_like or float(self.smallest(cand)) > floor:
                        break
                    step = self.jax.tree_util.tree_map(lambda u: 0.5 * u, step)
                else:
                    cand, new_state = theta, state
                    rec["skipped"] = True
                theta, state = cand, new_state
                rec.update(train_loss=float(aux["loss"]), objective=float(obj), train_rmse=float(aux["rmse"]),
                           n_diverged=int(aux["n_diverged"]), grad_norm=float(jnp.linalg.norm(g)))
                it += 1
            else:  # antithetic ES, rank-based, infeasible candidates ranked last; P rollouts/generation
                P = max(2, c["population"] // 2 * 2)
                key, sk = self.jax.random.split(key)
                eps = self.jax.random.normal(sk, (P // 2, theta.shape[0]), self.dtype)
                eps = jnp.concatenate([eps, -eps])
                fits = []
                for e in eps:
                    cand = theta + c["es_sigma"] * e
                    if self.paper_like and float(self.smallest(cand)) <= floor:
                        fits.append(np.inf)
                        continue
                    fits.append(float(self.fwd(cand, self.train)[1]["loss"]))
                fits = np.asarray(fits)
                ranks = np.argsort(np.argsort(fits)).astype(float)
                util = -(ranks - ranks.mean()) / max(ranks.std(), 1e-12)   # low loss -> high utility
                grad = -jnp.asarray(util @ np.asarray(eps), self.dtype) / (P * c["es_sigma"])
                updates, new_state = self.opt.update(grad, state, theta)
                cand = theta + updates
                if not self.paper_like or float(self.smallest(cand)) > floor:
                    theta, state = cand, new_state
                best = int(np.argmin(fits))
                rec.update(train_loss=float(np.min(fits[np.isfinite(fits)])) if np.isfinite(fits).any() else None,
                           population_best=best, infeasible=int(np.sum(~np.isfinite(fits))))
                it += P   # budget counted in batch rollouts
            rec["smallest_margin"] = float(self.smallest(theta))
            rec["elapsed"] = time.time() - t0
            last = it >= budget
            every = max(1, c["val_every"] // P) * P if es else c["val_every"]
            if it % every == 0 or last:
                v, _ = self.validate(theta)
                prev = [h["val_rmse"] for h in history if h.get("val_rmse") is not None and h.get("phase") in ("tune", "es")]
                if v["val_rmse"] is not None and (not prev or v["val_rmse"] < min(prev)):
                    self.par.to_gains(theta).to_json(os.path.join(self.out, "best_gains.json"))
                    rec["best"] = True
                rec.update(v)
            history.append(rec)
            if progress:
                el = rec["elapsed"]
                done = it - start
                eta = el / max(done, 1) * (budget - it)
                sys.stderr.write(f"\r{c['method']} {it}/{budget} loss {rec.get('train_loss') or float('nan'):.4g} "
                                 f"val {history_last(history, 'val_rmse')} m  margin {rec['smallest_margin']:+.3f}  "
                                 f"elapsed {el:6.0f}s  ETA {eta:6.0f}s   ")
                sys.stderr.flush()
            if it % c["ckpt_every"] == 0 or last:
                self.save(theta, state, it, history, restored)
        if progress:
            sys.stderr.write("\n")
        gains = self.par.to_gains(theta)
        gains.to_json(os.path.join(self.out, "tuned_gains.json"))
        self.save(theta, state, it, history, restored)
        return gains, history


def history_last(history, key):
    for h in reversed(history):
        if h.get(key) is not None:
            return f"{h[key]:.4f}"
    return "  -   "


def _write(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)


def figures(tuner, history, out):
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import ftcjax
    tune = [h for h in history if h["phase"] in ("tune", "es", "start")]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    it = [h["iter"] for h in tune if h.get("train_loss") is not None]
    ax[0].plot(it, [h["train_loss"] for h in tune if h.get("train_loss") is not None], label="train loss (smooth sign)")
    vi = [(h["iter"], h["val_loss"], h["val_rmse"]) for h in tune if h.get("val_loss") is not None]
    if vi:
        ax[0].plot([v[0] for v in vi], [v[1] for v in vi], "o-", label="validation loss (exact)")
        ax2 = ax[0].twinx()
        ax2.plot([v[0] for v in vi], [v[2] for v in vi], "s--", color="C3", label="validation mean RMSE (m)")
        ax2.set_ylabel("validation mean RMSE (m)", color="C3")
    ax[0].set_xlabel("iteration"), ax[0].set_ylabel("loss"), ax[0].set_yscale("log"), ax[0].legend(fontsize=8)
    ax[1].plot([h["iter"] for h in history if h["phase"] not in ("restore", "initial")],
               [h["smallest_margin"] for h in history if h["phase"] not in ("restore", "initial")], label="tuning")
    rs = [h for h in history if h["phase"] == "restore"]
    if rs:
        ax[1].plot([h["iter"] - len(rs) for h in rs], [h["smallest_margin"] for h in rs], label="restore phase")
    ax[1].axhline(0, color="k", lw=0.8), ax[1].set_xlabel("iteration"), ax[1].set_ylabel("smallest relative margin")
    ax[1].legend(fontsize=8)
    fig.tight_layout(), fig.savefig(os.path.join(out, "tune_loss.png"), dpi=130), plt.close(fig)
    # gains over iterations (from checkpoints we only keep the final; re-derive from history is not
    # possible) -> plot initial vs tuned
    g1 = json.load(open(os.path.join(out, "tuned_gains.json")))["gains"]
    g0 = tuner.g0.to_dict()
    names = list(tuner.par.names)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ratio = [float(np.asarray(g1[n])) / float(np.asarray(g0[n])) for n in names]
    ax.bar(range(len(names)), ratio), ax.axhline(1, color="k", lw=0.8)
    ax.set_xticks(range(len(names)), names, rotation=60), ax.set_ylabel("tuned / initial"), ax.set_yscale("log")
    fig.tight_layout(), fig.savefig(os.path.join(out, "tune_gains.png"), dpi=130), plt.close(fig)
    # before / after tracking on 3 validation samples
    sub = ftcjax.stack([ftcjax.index(tuner.val, i) for i in range(3)])
    before = ftcjax.rollout_batch(tuner.val_cfg, tuner.g0, sub)
    after = ftcjax.rollout_batch(tuner.val_cfg, type(tuner.g0).from_dict(g1, tuner.dtype), sub)
    fig, ax = plt.subplots(1, 3, figsize=(13, 4))
    for i in range(3):
        ax[i].plot(np.asarray(before.ref_pos[i, :, 0]), np.asarray(before.ref_pos[i, :, 1]), "k:", label="reference")
        ax[i].plot(np.asarray(before.state.pos_w[i, :, 0]), np.asarray(before.state.pos_w[i, :, 1]), label="initial gains")
        ax[i].plot(np.asarray(after.state.pos_w[i, :, 0]), np.asarray(after.state.pos_w[i, :, 1]), label="tuned gains")
        ax[i].set_xlabel("x (m)"), ax[i].set_ylabel("y (m)"), ax[i].set_title(f"validation sample {i}")
    ax[0].legend(fontsize=8)
    fig.tight_layout(), fig.savefig(os.path.join(out, "tune_tracking.png"), dpi=130), plt.close(fig)


def main(argv=None):
    p = _parser()
    args = p.parse_args(argv)
    if args.resume:
        out = args.resume
        path = os.path.join(out, "config.json")
        if not os.path.exists(path) or not os.path.exists(os.path.join(out, "checkpoint.npz")):
            p.error(f"--resume {out}: no config.json / checkpoint.npz there")
        with open(path) as fh:
            c = json.load(fh)
    else:
        out = args.out
        c = {k: getattr(args, k, DEFAULTS[k]) for k in DEFAULTS}
        _validate(p, c)
    from experiments.common import patient_cpu_collectives
    patient_cpu_collectives()
    import jax
    jax.config.update("jax_enable_x64", not c["float32"])
    import ftcjax
    if c["controller"] not in ftcjax.CONTROLLERS:
        p.error(f"unknown controller {c['controller']!r}; valid: {', '.join(sorted(ftcjax.CONTROLLERS))}")
    os.makedirs(out, exist_ok=True)
    c_rec = dict(c, precision="float32" if c["float32"] else "float64", devices=jax.device_count())
    _write(os.path.join(out, "config.json"), c_rec)
    tuner = Tuner(c, out)
    gains, history = tuner.run(resume=bool(args.resume))
    figures(tuner, history, out)
    first = next(h for h in history if h["phase"] == "initial")
    lastv = [h for h in history if h.get("val_rmse") is not None][-1]
    print(f"validation mean RMSE (exact controller, {c['val_samples']} held-out samples): "
          f"{first['val_rmse']:.4f} m -> {lastv['val_rmse']:.4f} m "
          f"({100 * (1 - lastv['val_rmse'] / first['val_rmse']):.1f} % lower); smallest margin at every "
          f"iterate >= {min(h['smallest_margin'] for h in history if h['phase'] not in ('restore', 'initial')):.4f}")
    print(f"wrote {out}/tuned_gains.json, history.json, checkpoint.npz, tune_*.png")


if __name__ == "__main__":
    main()
