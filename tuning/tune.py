"""Gradient-based gain tuning over Monte Carlo scenario batches, inside the stability conditions.

    python -m tuning.tune --samples 16 --val-samples 64 --iters 10 --duration 10 --out results/tune_quick
    python -m tuning.tune --resume DIR [--iters N]          # continue an interrupted run
    python -m tuning.tune --method es ...                   # black-box baseline, same rollout budget

Method (``tuning/core.py``): the controller's tunable gains are parametrised so that positivity
and 2/3 < alpha1 < 1 hold by construction; the objective (``tuning/objective.py``) is the mean (or
CVaR, ``--cvar``) over a training batch (``--samples``, seed ``--seed``) of the time-integrated
squared position error plus small penalties, a crashed flight costing more than any flight that
did not crash (``--crash-weight``), on the smooth training surrogate of the controller
(``--sign-eps`` for the observers' sign, ``--aux-eps`` for the anti-windup cube root; no
cotangent clip unless ``--aux-grad-clip``), whose reverse-mode gradient is exact
(``python -m tuning.gradcheck``); optax Adam with global-norm clipping; then a projection onto
{every constraint >= ``--margin-floor``} (the stability margins of Eq. 52/62 for the paper's law,
``--bounds``, ``--state``), so every iterate is feasible. A non-finite gradient skips the step
(counted, and reported); three in a row stop the run with an error.

Validation: every ``--val-every`` iterations, on a held-out batch drawn with seed ``--seed + 1``
(``--val-samples``), with the exact non-smooth controller at ``--val-dt``: the objective (crashes
counted), mean RMSE and CVaR95 of the RMSE over the flights that did not crash, and the crashed
count. The best iterate is the one with the lowest held-out objective, so gains that crash more
held-out flights are never chosen over gains that crash fewer. The controller's default gains are
validated too, and the summary states the change against them as well as against the start.

Resume: ``--resume DIR`` continues from DIR/checkpoint.npz with DIR/settings.json; only
``--iters``, ``--val-every`` and ``--ckpt-every`` may be given again (a new budget and reporting);
any other flag is refused.

Writes DIR/tuned_gains.json (the last iterate), DIR/best_gains.json (lowest held-out objective so
far, marked ``best`` in the history; its validation in ``history.json``'s last record as ``chosen``), DIR/history.json, DIR/settings.json, DIR/checkpoint.npz,
DIR/tune_loss.png, DIR/tune_gains.png, DIR/tune_tracking.png. Before starting it uses one XLA
device per CPU core (``ftcjax.devices.use_all_cores``) unless XLA_FLAGS already sets a count.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from experiments.common import add_plugin_arg, file_system_errors
from tuning.settings import RESUMABLE, SCENARIOS, TuneSettings

_HELP = dict(
    controller="controller name (default proposed)", scenario="base scenario of the sampler (default case2)",
    samples="training scenarios (default 64)", val_samples="held-out scenarios (default 1024)",
    iters="budget: gradient evaluations (adam) or batch rollouts (es) (default 50)",
    lr="Adam step size in log-gain (default 0.08)", clip="global-norm gradient clip (default 1)",
    seed="training seed; validation uses seed + 1 (default 0)", duration="simulated seconds (default 20)",
    dt="training step, s (default 2e-3)", val_dt="validation step, s (default 1e-3)",
    log_every="log decimation (default 50)", sign_eps="observer sign surrogate for training (0: exact; default 0.05)",
    aux_eps="anti-windup cube-root surrogate for training (0: exact; default 0.01)",
    aux_grad_clip="opt-in clip of the anti-windup states' cotangent (0: off, the default)",
    cvar="optimise CVaR at this level (e.g. 0.9) instead of the mean", w_sat="saturation penalty weight (default 0.01)",
    w_effort="effort penalty weight (default 1e-3)",
    crash_weight="a crashed flight costs this x D^2 T, D the divergence threshold, T the horizon (>= 1; default 1)",
    bounds="bound set of the stability constraint (default near_hover)",
    state="anti-windup state of the constraint (default unsaturated)",
    margin_floor="every iterate keeps every constraint >= this relative margin (default 0.01)",
    projection_iters="Gauss-Newton steps of the projection (default 8)",
    descent_steps="monotone descent: halvings tried before a step that raises the loss is rejected (0: off; default 5)",
    descent_tol="relative rise of the training loss a step may cause (default 5e-3)",
    sample_clip="clip each sample's gradient to this multiple of the median per-sample norm (0: off; default 5)",
    method="adam (gradients) or es (evolution strategy, same rollout budget)",
    grad_mode="reverse (default) or forward-mode gradients", population="ES population, even (default 8)",
    es_sigma="ES perturbation in log-gain (default 0.1)", float32="train in float32 (default float64)",
    gains="starting gains JSON (default: the controller's defaults)",
    val_every="iterations between validations (default 10)", ckpt_every="iterations between checkpoints (default 5)")
def _choices():
    from ftcjax.stability import BOUND_SETS, STATES
    return dict(method=("adam", "es"), grad_mode=("reverse", "forward"), state=STATES, bounds=BOUND_SETS,
                scenario=SCENARIOS)


def _parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1], argument_default=argparse.SUPPRESS)
    add_plugin_arg(p)
    p.add_argument("--out", help="output folder (default results/tune)")
    p.add_argument("--resume", help="continue the run saved in this folder (its settings are reused; "
                                    f"only {', '.join('--' + r.replace('_', '-') for r in RESUMABLE)} may change)")
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    for f in dataclasses.fields(TuneSettings):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            p.add_argument(flag, action="store_true", help=_HELP[f.name])
            continue
        typ = {"int": int, "float": float, "str": str, "Optional[float]": float, "Optional[str]": str}[str(f.type)]
        p.add_argument(flag, type=typ, choices=_choices().get(f.name), help=_HELP[f.name])
    return p


def _write(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)


def _fmt(v, spec=".4f"):
    return "  -   " if v is None else format(v, spec)


class Run:
    """The host loop around ``tuning.core``: validation, checkpoints, progress, results."""

    def __init__(self, settings: TuneSettings, out: str, progress: bool = True):
        import jax
        import jax.numpy as jnp
        import ftcjax
        from ftcjax.sampling import sample_scenarios
        self.s, self.out, self.progress = settings, out, progress
        os.makedirs(out, exist_ok=True)
        self.dtype = jnp.float32 if settings.float32 else jnp.float64
        self.tuner = settings.tuner()
        spec = ftcjax.get_controller(settings.controller)
        self.defaults = spec.default_gains(self.dtype)
        self.g0 = spec.gains_cls.from_json(settings.gains, self.dtype) if settings.gains else self.defaults
        base = ftcjax.Scenario.named(settings.scenario, self.dtype)
        self.train, _ = sample_scenarios(settings.seed, settings.samples, base)
        self.val, _ = sample_scenarios(settings.seed + 1, settings.val_samples, base)
        if jax.device_count() > 1 and settings.samples % jax.device_count() == 0:
            self.train = ftcjax.shard_samples(self.train)
        self.val_cfg = ftcjax.SimConfig(dt=settings.val_dt, duration=settings.duration, log_every=settings.log_every,
                                        controller=settings.controller)
        self.has_constraint = self.tuner.active_constraint is not None

    # -- validation on the exact controller
    def validate(self, gains):
        """Held-out objective (crashes counted), mean RMSE and CVaR95 over the flights that did not
        crash, and the crashed count."""
        import numpy as np
        import ftcjax
        from tuning.objective import per_sample_cost
        log = ftcjax.rollout_batch(self.val_cfg, gains, self.val)
        sc, _ = per_sample_cost(log, self.val, self.val_cfg, self.tuner.objective)
        J, crashed, rmse = (np.asarray(x) for x in sc)
        ok = ~crashed
        out = dict(val_loss=float(np.asarray(self.tuner.objective.aggregate(sc.J))), val_diverged=int(crashed.sum()))
        if not ok.any():
            return dict(out, val_rmse=None, val_cvar95=None)
        return dict(out, val_rmse=float(rmse[ok].mean()), val_cvar95=float(ftcjax.metrics.cvar(rmse[ok], 0.95)))

    # -- checkpoints
    def save(self, state, history):
        import jax
        import numpy as np
        leaves = jax.tree_util.tree_leaves(state)
        tmp = os.path.join(self.out, "checkpoint.tmp.npz")
        np.savez(tmp, **{f"leaf_{i}": np.asarray(l) for i, l in enumerate(leaves)})
        os.replace(tmp, os.path.join(self.out, "checkpoint.npz"))
        _write(os.path.join(self.out, "history.json"), history)

    def load(self):
        import jax
        import jax.numpy as jnp
        import numpy as np
        from tuning import core
        template = core.state_template(self.tuner, self.g0, self.train)
        leaves, tdef = jax.tree_util.tree_flatten(template)
        d = np.load(os.path.join(self.out, "checkpoint.npz"))
        if len(d.files) != len(leaves):
            raise ValueError(f"{self.out}/checkpoint.npz does not match these settings "
                             f"({len(d.files)} arrays, expected {len(leaves)})")
        new = [jnp.asarray(d[f"leaf_{i}"], dtype=l.dtype) for i, l in enumerate(leaves)]
        with open(os.path.join(self.out, "history.json")) as fh:
            history = json.load(fh)
        return jax.tree_util.tree_unflatten(tdef, new), history

    def _record(self, state, info, t0):
        import numpy as np
        rec = dict(phase=self.s.method if self.s.method == "es" else "tune", iter=int(state.evals),
                   step=int(state.steps), elapsed=time.time() - t0)
        for k, v in info._asdict().items():
            v = np.asarray(v)
            rec[k] = bool(v) if v.dtype == bool else (int(v) if np.issubdtype(v.dtype, np.integer) else float(v))
        rec["train_loss"] = rec.pop("loss")
        for k in ("smallest", "rmse"):
            if rec.get(k) is not None and not np.isfinite(rec[k]):
                rec[k] = None
        rec.update(refused_total=int(state.refused), rejected_total=int(state.rejected),
                   nonfinite_total=int(state.nonfinite))
        return rec

    def _start(self, t0):
        """The initial validations (defaults, and the starting gains when they differ) and the
        restored start; raises RestoreError (one line, what to change) if it cannot be restored."""
        import jax.numpy as jnp
        import numpy as np
        from tuning import core
        state = core.init(self.tuner, self.g0, self.train, seed=self.s.seed)    # restore first: fail fast
        tv = time.time()
        history = [dict(phase="initial", iter=-1, elapsed=0.0, **self.validate(self.g0))]
        self.t_val0 = time.time() - tv
        if self.s.gains:
            history.append(dict(phase="defaults", iter=-1, elapsed=time.time() - t0, **self.validate(self.defaults)))
        par = core.parametrization(self.tuner, self.g0)
        moved = float(jnp.linalg.norm(state.theta - par.to_theta(self.g0)))
        sm = float(state.smallest)
        start = dict(phase="start", iter=0, elapsed=time.time() - t0, train_loss=float(state.loss),
                     restored=moved > 0, restore_distance=moved, smallest=sm if np.isfinite(sm) else None)
        # the start competes for the best iterate (unmoved: its validation is the initial one)
        start.update(self.validate(core.gains_of(state)) if moved > 0 else
                     {k: v for k, v in history[0].items() if k.startswith("val_")})
        start["best"] = True
        core.gains_of(state).to_json(os.path.join(self.out, "best_gains.json"))
        history.append(start)
        return state, history

    def run(self, resume=False):
        import numpy as np
        from tuning import core
        s = self.s
        if resume:
            state, history = self.load()
            history = [h for h in history if h["phase"] != "chosen"]     # recomputed at the end
            t0 = time.time() - (history[-1]["elapsed"] if history else 0.0)
        else:
            t0 = time.time()
            state, history = self._start(t0)
            self.save(state, history)
        step_times = []
        val_times = [self.t_val0] if hasattr(self, "t_val0") else []     # the first includes compilation
        run_nonfinite = 0
        per_step = s.population + 1 if s.method == "es" else 1
        while int(state.evals) < s.iters:
            t_it = time.time()
            state, info = core.step(state, self.train)
            rec = self._record(state, info, t0)
            step_times.append(time.time() - t_it)
            if not rec["finite"]:
                run_nonfinite += 1
                sys.stderr.write(f"\nstep {rec['step']}: non-finite gradient, step skipped "
                                 f"({rec['nonfinite_total']} so far)\n")
                if run_nonfinite >= 3:
                    history.append(rec)
                    self.save(state, history)
                    raise RuntimeError(f"{run_nonfinite} non-finite gradients in a row (iteration {rec['iter']}); "
                                       "the run stopped without writing tuned gains. Use the smooth training "
                                       "surrogates (--sign-eps, --aux-eps > 0), a shorter --duration, or "
                                       "--aux-grad-clip as a last resort")
            else:
                run_nonfinite = 0
            last = int(state.evals) >= s.iters
            if rec["step"] % s.val_every == 0 or last:
                tv = time.time()
                v = self.validate(core.gains_of(state))
                val_times.append(time.time() - tv)
                prev = [h["val_loss"] for h in history if h.get("val_loss") is not None and h["phase"] in ("tune", "es", "start")]
                if not prev or v["val_loss"] < min(prev):
                    core.gains_of(state).to_json(os.path.join(self.out, "best_gains.json"))
                    rec["best"] = True
                rec.update(v)
            history.append(rec)
            self._progress(state, rec, history, step_times, val_times, per_step)
            if rec["step"] % s.ckpt_every == 0 or last:
                self.save(state, history)
        if self.progress:
            sys.stderr.write("\n")
        gains = core.gains_of(state)
        gains.to_json(os.path.join(self.out, "tuned_gains.json"))
        history = [h for h in history if h["phase"] != "chosen"] + [self.chosen(history)]
        self.save(state, history)
        return gains, history, state

    def chosen(self, history):
        """The record of the chosen (best) gains: its held-out validation (from the history)."""
        src = [h for h in history if h.get("best")][-1]
        keys = ("val_loss", "val_rmse", "val_cvar95", "val_diverged", "smallest")
        return dict(phase="chosen", iter=src["iter"], step=src.get("step", 0), **{k: src.get(k) for k in keys})

    def _progress(self, state, rec, history, step_times, val_times, per_step):
        import numpy as np
        s = self.s
        # Time left: steps at the median uncompiled step time, plus the validations still due at
        # the median uncompiled validation time. The first step and the first validation of a
        # process compile (a resumed run's too), so no ETA is shown before a second step.
        per = float(np.median(step_times[1:])) if len(step_times) > 1 else float("nan")
        t_val = float(np.median(val_times[1:])) if len(val_times) > 1 else (val_times[0] if val_times else 0.0)
        n_left = -(-(s.iters - int(state.evals)) // per_step)
        eta = n_left * per + (n_left // s.val_every + (n_left > 0)) * t_val
        if not self.progress:
            return
        if len(step_times) == 2:
            vt = f"{t_val:.0f} s per validation" if len(val_times) > 1 else \
                f"the first validation {t_val:.0f} s (with compilation)"
            sys.stderr.write(f"\nfirst step {step_times[0]:.0f} s (compilation), then {per:.1f} s per step, "
                             f"{vt}: at most about {eta / 60:.0f} min left for {n_left} steps\n")
        val = next((h for h in reversed(history) if h.get("val_rmse") is not None), {})
        sys.stderr.write(f"\r{s.method} {int(state.evals)}/{s.iters} loss {rec['train_loss']:.4g} "
                         f"val {_fmt(val.get('val_rmse'))} m crashed {val.get('val_diverged', '-')} "
                         f"margin {_fmt(rec['smallest'], '+.3f')} refused {rec['refused_total']} "
                         f"rejected {rec['rejected_total']} elapsed {rec['elapsed']:6.0f}s ETA "
                         + (f"{eta:6.0f}s   " if np.isfinite(eta) else "     - s   "))
        sys.stderr.flush()


def _change(a, b):
    ch = 100 * (b - a) / a
    return f"{a:.4f} m -> {b:.4f} m ({abs(ch):.1f} % {'lower' if ch < 0 else 'higher'})"


def summary_line(history, s: TuneSettings, state):
    """The run's result (lower / higher said as it is): the chosen gains' held-out mean RMSE against
    the starting gains (the controller's defaults, or ``--gains``), against the restored start when
    the start was restored, and against the defaults when ``--gains`` was given; the chosen gains'
    held-out crashes on the last line."""
    first = next(h for h in history if h["phase"] == "initial")
    start = next((h for h in history if h["phase"] == "start"), {})
    defaults = next((h for h in history if h["phase"] == "defaults"), None)
    chosen = next((h for h in reversed(history) if h["phase"] == "chosen"), None)
    vals = [h for h in history if h.get("val_rmse") is not None and h["phase"] in ("tune", "es", "start")]
    tune = [h for h in history if h["phase"] in ("tune", "es")]
    margins = [h["smallest"] for h in history if h["phase"] in ("tune", "es", "start") and h.get("smallest") is not None]
    end = chosen if chosen and chosen.get("val_rmse") is not None else (vals[-1] if vals else None)
    parts = []
    if end and first.get("val_rmse"):
        what = "--gains" if s.gains else "the controller's defaults"
        txt = (f"held-out mean RMSE (exact controller, {s.val_samples} samples) of the chosen gains: "
               f"{_change(first['val_rmse'], end['val_rmse'])} against the starting gains ({what})")
        if start.get("restored") and start.get("val_rmse"):
            txt += f", {_change(start['val_rmse'], end['val_rmse'])} against the restored start"
        if defaults and defaults.get("val_rmse"):
            txt += f", {_change(defaults['val_rmse'], end['val_rmse'])} against the defaults"
        parts.append(txt + f"; CVaR95 {_fmt(first.get('val_cvar95'))} -> {_fmt(end.get('val_cvar95'))} m")
    parts.append(f"{len(tune)} steps, {int(state.refused)} refused by the constraint, {int(getattr(state, 'rejected', 0))} "
                 f"rejected by the descent check, {int(state.nonfinite)} non-finite gradients")
    if margins:
        parts.append(f"smallest margin at every iterate >= {min(margins):.4f} (floor {s.margin_floor}); "
                     f"final {margins[-1]:.4f}")
    line = "; ".join(parts)
    n_div = end.get("val_diverged") if end else None
    if n_div:
        line += (f"\nWARNING: the chosen gains crash {n_div} of {s.val_samples} held-out flights "
                 f"(the starting gains: {first.get('val_diverged')})")
    elif n_div == 0:
        line += f"\nthe chosen gains crash 0 of {s.val_samples} held-out flights"
    return line


def figures(run: Run, history, out):
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import ftcjax
    tune = [h for h in history if h["phase"] in ("tune", "es", "start")]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    it = [h["iter"] for h in tune if h.get("train_loss") is not None]
    ax[0].plot(it, [h["train_loss"] for h in tune if h.get("train_loss") is not None], label="train loss (surrogate)")
    vi = [(h["iter"], h["val_loss"], h["val_rmse"]) for h in history if h.get("val_loss") is not None]
    vi = [(max(v[0], 0), v[1], v[2]) for v in vi]
    if vi:
        ax[0].plot([v[0] for v in vi], [v[1] for v in vi], "o-", label="validation loss (exact)")
        ax2 = ax[0].twinx()
        ax2.plot([v[0] for v in vi], [v[2] for v in vi], "s--", color="C3", label="validation mean RMSE (m)")
        ax2.set_ylabel("validation mean RMSE (m)", color="C3")
    ax[0].set_xlabel("iteration (gradient evaluations / rollouts)"), ax[0].set_ylabel("loss"), ax[0].set_yscale("log")
    ax[0].legend(fontsize=8)
    ms = [(h["iter"], h["smallest"]) for h in tune if h.get("smallest") is not None]
    if ms:
        ax[1].plot([m[0] for m in ms], [m[1] for m in ms], ".-", label="smallest constraint (relative margin)")
        ax[1].axhline(run.s.margin_floor, color="k", lw=0.8, ls="--", label="floor")
        ref = [h["iter"] for h in tune if h.get("refused")]
        if ref:
            ax[1].plot(ref, [run.s.margin_floor] * len(ref), "rx", label="refused step")
    ax[1].set_xlabel("iteration"), ax[1].set_ylabel("smallest relative margin")
    if ms:
        ax[1].legend(fontsize=8)
    else:
        ax[1].text(0.5, 0.5, f"{run.s.controller}: no stability constraint", ha="center", transform=ax[1].transAxes)
    fig.tight_layout(), fig.savefig(os.path.join(out, "tune_loss.png"), dpi=130), plt.close(fig)
    spec = ftcjax.get_controller(run.s.controller)
    g1 = spec.gains_cls.from_json(os.path.join(out, "tuned_gains.json"), run.dtype)
    names = list(spec.tunable)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ratio = [float(np.asarray(getattr(g1, n))) / float(np.asarray(getattr(run.g0, n))) for n in names]
    ax.bar(range(len(names)), ratio), ax.axhline(1, color="k", lw=0.8)
    ax.set_xticks(range(len(names)), names, rotation=60), ax.set_ylabel("tuned / initial"), ax.set_yscale("log")
    fig.tight_layout(), fig.savefig(os.path.join(out, "tune_gains.png"), dpi=130), plt.close(fig)
    sub = ftcjax.stack([ftcjax.index(run.val, i) for i in range(min(3, run.s.val_samples))])
    before = ftcjax.rollout_batch(run.val_cfg, run.g0, sub)
    after = ftcjax.rollout_batch(run.val_cfg, g1, sub)
    n = ftcjax.batch_size(sub)
    fig, ax = plt.subplots(1, n, figsize=(4.4 * n, 4), squeeze=False)
    for i in range(n):
        a = ax[0, i]
        a.plot(np.asarray(before.ref_pos[i, :, 0]), np.asarray(before.ref_pos[i, :, 1]), "k:", label="reference")
        a.plot(np.asarray(before.state.pos_w[i, :, 0]), np.asarray(before.state.pos_w[i, :, 1]), label="initial gains")
        a.plot(np.asarray(after.state.pos_w[i, :, 0]), np.asarray(after.state.pos_w[i, :, 1]), label="tuned gains")
        a.set_xlabel("x (m)"), a.set_ylabel("y (m)"), a.set_title(f"validation sample {i}")
    ax[0, 0].legend(fontsize=8)
    fig.tight_layout(), fig.savefig(os.path.join(out, "tune_tracking.png"), dpi=130), plt.close(fig)


def settings_from_args(p, args):
    """TuneSettings from parsed arguments (fresh run) or from DIR/settings.json (``--resume``)."""
    given = {k: v for k, v in vars(args).items() if k not in ("out", "resume", "no_progress", "plugin")}
    if getattr(args, "resume", None):
        path = os.path.join(args.resume, "settings.json")
        if not os.path.isfile(path) or not os.path.isfile(os.path.join(args.resume, "checkpoint.npz")):
            p.error(f"--resume {args.resume}: no settings.json and checkpoint.npz there")
        with open(path) as fh:
            saved = TuneSettings.from_dict(json.load(fh)["settings"])
        fixed = [k for k in given if k not in RESUMABLE and given[k] != getattr(saved, k)]
        if fixed:
            p.error("--resume keeps the saved settings; these may not change: "
                    + ", ".join(f"--{k.replace('_', '-')} (saved {getattr(saved, k)!r})" for k in fixed)
                    + f". Only {', '.join('--' + r.replace('_', '-') for r in RESUMABLE)} may be given again")
        s = saved.replace(**{k: v for k, v in given.items() if k in RESUMABLE})
    else:
        s = TuneSettings(**given)
    try:
        s.validate()
    except ValueError as e:
        p.error(str(e))
    if s.gains:
        if not os.path.isfile(s.gains):
            p.error(f"--gains {s.gains}: no such file")
    return s


@file_system_errors("tuning.tune")
def main(argv=None):
    p = _parser()
    args = p.parse_args(argv)
    s = settings_from_args(p, args)
    out = getattr(args, "resume", None) or getattr(args, "out", "results/tune")
    if os.path.exists(out) and not os.path.isdir(out):
        p.error(f"--out {out}: exists and is not a folder")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".write_test")
        open(probe, "w").close()
        os.remove(probe)
    except OSError as e:
        p.error(f"--out {out}: not writable ({e.strerror})")
    from ftcjax.devices import device_summary, use_all_cores
    use_all_cores()
    import jax
    jax.config.update("jax_enable_x64", not s.float32)
    if s.gains:
        import ftcjax
        try:
            ftcjax.get_controller(s.controller).gains_cls.from_json(s.gains)
        except (ValueError, OSError, TypeError) as e:
            p.error(f"--gains {s.gains}: {e}")
    _write(os.path.join(out, "settings.json"), dict(settings=s.to_dict(), precision="float32" if s.float32 else "float64",
                                                    **device_summary()))
    from tuning.projection import RestoreError
    run = Run(s, out, progress=not getattr(args, "no_progress", False))
    try:
        gains, history, state = run.run(resume=bool(getattr(args, "resume", None)))
    except RestoreError as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    figures(run, history, out)
    print(f"wrote {out}/tuned_gains.json, best_gains.json, history.json, checkpoint.npz, tune_*.png")
    print(summary_line(history, s, state))     # its last line: the chosen gains' held-out crashes


if __name__ == "__main__":
    main()
