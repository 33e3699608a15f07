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
any other flag is refused. A damaged checkpoint is named and the one before it
(checkpoint.prev.npz) used (``tuning.checkpoint``). One run writes a folder at a time (DIR/.lock);
a fresh run into a folder holding another is refused unless ``--overwrite``. Ctrl-C and SIGTERM
write the last finished step's checkpoint and the history (marked incomplete) and exit 130 / 143.

Writes DIR/tuned_gains.json (the result: the chosen iterate, lowest held-out objective; its
validation in ``history.json``'s last record as ``chosen``), DIR/best_gains.json (the same iterate,
kept up to date during the run, so an interrupted run has it too), DIR/last_gains.json (the last
iterate, whatever its held-out objective),
DIR/history.json, DIR/settings.json, DIR/checkpoint.npz (and checkpoint.prev.npz),
DIR/tune_loss.png, DIR/tune_gains.png, DIR/tune_tracking.png. Before starting it uses one XLA
device per CPU core (``ftcjax.devices.use_all_cores``) unless XLA_FLAGS already sets a count.
"""

from __future__ import annotations

import functools
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import ftcjax
from ftcjax.cli import (
    Terminated,
    apply_cache_arg,
    file_system_errors,
    handle_sigterm,
    hold_folder,
    prepare_out,
    raise_if_interrupted,
    refuse_other_run,
    write_text,
)
from ftcjax.devices import device_summary, use_all_cores
from ftcjax.sampling import sample_scenarios
from tuning import core
from tuning.checkpoint import (
    RUN_FILES,
    CheckpointError,
    read_checkpoint,
    write_checkpoint,
    write_settings,
)
from tuning.mixture import Mixture
from tuning.objective import per_sample_cost
from tuning.projection import RestoreError
from tuning.report import figures, fmt, summary_line
from tuning.settings import TuneSettings
from tuning.tune_args import _check_inputs, _parser, settings_from_args  # noqa: F401  (the command's flags)


class Run:
    """The host loop around ``tuning.core``: validation, checkpoints, progress, results."""

    def __init__(self, settings: TuneSettings, out: str, progress: bool = True):
        self.s, self.out, self.progress = settings, out, progress
        os.makedirs(out, exist_ok=True)
        self.dtype = jnp.float32 if settings.float32 else jnp.float64
        self.tuner = settings.tuner()
        spec = ftcjax.get_controller(settings.controller)
        self.defaults = spec.default_gains(self.dtype)
        self.g0 = spec.gains_cls.from_json(settings.gains, self.dtype) if settings.gains else self.defaults
        self.families = settings.families()
        trains, self.vals = [], []
        for fam in self.families:
            base = ftcjax.Scenario.from_spec(fam, self.dtype)
            train, _ = sample_scenarios(settings.seed, settings.samples, base)
            if jax.device_count() > 1 and settings.samples % jax.device_count() == 0:
                train = ftcjax.shard_samples(train)
            trains.append(train)
            self.vals.append(sample_scenarios(settings.seed + 1, settings.val_samples, base)[0])
        # one family: its batch itself (the program of a single-family run); several: a Mixture
        self.train = trains[0] if len(trains) == 1 else Mixture(trains, settings.family_weights(), self.families)
        self.val = self.vals[0]
        self.weights = self.train.weights if isinstance(self.train, Mixture) else (1.0,)    # normalised
        self.val_cfg = ftcjax.SimConfig(dt=settings.val_dt, duration=settings.duration, log_every=settings.log_every,
                                        controller=settings.controller)
        self.has_constraint = self.tuner.active_constraint is not None

    # -- validation on the exact controller
    def validate(self, gains):
        """Held-out objective (crashes counted), mean RMSE and CVaR95 over the flights that did not
        crash, and the crashed count. With several families: each family's (``families``), and
        their weighted sums (objective, RMSE, CVaR95; crashes: the total)."""
        fam = [self._validate_one(gains, v) for v in self.vals]
        if len(fam) == 1:
            return fam[0]
        w = self.weights
        out = dict(val_loss=sum(wi * f["val_loss"] for wi, f in zip(w, fam, strict=True)),
                   val_diverged=sum(f["val_diverged"] for f in fam))
        for k in ("val_rmse", "val_cvar95"):
            out[k] = None if any(f[k] is None for f in fam) else sum(wi * f[k] for wi, f in zip(w, fam, strict=True))
        out["families"] = dict(zip(self.families, fam, strict=True))
        return out

    def _validate_one(self, gains, val):
        log = ftcjax.rollout_batch(self.val_cfg, gains, val)
        sc, loss = _scored(self.tuner.objective, self.val_cfg, log, val)
        J, crashed, rmse = (np.asarray(x) for x in sc)
        ok = ~crashed
        out = dict(val_loss=float(loss), val_diverged=int(crashed.sum()))
        if not ok.any():
            return dict(out, val_rmse=None, val_cvar95=None)
        return dict(out, val_rmse=float(rmse[ok].mean()), val_cvar95=float(ftcjax.metrics.cvar(rmse[ok], 0.95)))

    # -- checkpoints (tuning.checkpoint: the state and its history in one verified file)
    def save(self, state, history):
        write_checkpoint(self.out, jax.tree_util.tree_leaves(state), history)

    def load(self):
        template = core.state_template(self.tuner, self.g0, self.train)
        leaves, tdef = jax.tree_util.tree_flatten(template)
        saved, history, name = read_checkpoint(self.out, warn=lambda m: sys.stderr.write(f"warning: {m}\n"))
        shapes = [tuple(l.shape) for l in leaves]
        if len(saved) != len(leaves) or [tuple(a.shape) for a in saved] != shapes:
            raise CheckpointError(f"{self.out}/{name} does not match these settings ({len(saved)} arrays, expected "
                                  f"{len(leaves)}); start afresh in another folder")
        new = [jnp.asarray(a, dtype=l.dtype) for a, l in zip(saved, leaves, strict=True)]
        return jax.tree_util.tree_unflatten(tdef, new), history

    def _record(self, state, info, t0):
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
                     {k: v for k, v in history[0].items() if k.startswith("val_") or k == "families"})
        start["best"] = True
        core.gains_of(state).to_json(os.path.join(self.out, "best_gains.json"))
        history.append(start)
        return state, history

    def run(self, resume=False):
        """Tune to the budget (or continue a saved run). Returns (the last iterate's gains, the history,
        the last state); the files hold the chosen gains (``tuned_gains.json``) and the last
        (``last_gains.json``)."""
        s = self.s
        if resume:
            state, history = self.load()
            history = [h for h in history if h["phase"] not in ("chosen", "interrupted")]   # recomputed
            t0 = time.time() - (history[-1]["elapsed"] if history else 0.0)
        else:
            t0 = time.time()
            state, history = self._start(t0)
            self._all_crashed(history[0], "held-out", s.val_samples * len(self.families), "val_diverged")
            self.save(state, history)
        self.state, self.history = state, history
        step_times = []
        val_times = [self.t_val0] if hasattr(self, "t_val0") else []     # the first includes compilation
        run_nonfinite = 0
        per_step = s.population + 1 if s.method == "es" else 1
        while int(state.evals) < s.iters:
            t_it = time.time()
            state, info = core.step(state, self.train)
            rec = self._record(state, info, t0)
            if rec["step"] == 1:
                self._all_crashed(rec, "training", s.samples * len(self.families), "n_diverged")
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
                prev = [
                    h["val_loss"]
                    for h in history
                    if h.get("val_loss") is not None and h["phase"] in ("tune", "es", "start")
                ]
                if not prev or v["val_loss"] < min(prev):
                    core.gains_of(state).to_json(os.path.join(self.out, "best_gains.json"))
                    rec["best"] = True
                rec.update(v)
            history.append(rec)
            self.state, self.history = state, history            # the last completed step
            self._progress(state, rec, history, step_times, val_times, per_step)
            if rec["step"] % s.ckpt_every == 0 or last:
                self.save(state, history)
            raise_if_interrupted()                 # a signal that landed where Python dropped it
        if self.progress:
            sys.stderr.write("\n")
        gains = core.gains_of(state)
        gains.to_json(os.path.join(self.out, "last_gains.json"))
        # the result is the chosen iterate (best held-out objective), not the last one
        with open(os.path.join(self.out, "best_gains.json")) as fh:
            write_text(os.path.join(self.out, "tuned_gains.json"), fh.read())
        history = [h for h in history if h["phase"] != "chosen"] + [self.chosen(history)]
        self.save(state, history)
        return gains, history, state

    def _all_crashed(self, rec, which, n, key):
        if rec.get(key) == n:
            raise RunStopped(f"every one of the {n} {which} flights crashed with the starting gains (dt "
                             f"{self.s.dt if which == 'training' else self.s.val_dt} s, {self.s.duration} s): "
                             "nothing to tune from; use a smaller --dt or --val-dt, or other --gains")

    def interrupted(self, terminated: bool):
        """After Ctrl-C or SIGTERM: the last completed step's checkpoint and the history (its last
        record marks it incomplete), so that --resume continues; best_gains.json is already the
        best validated iterate so far."""
        if getattr(self, "state", None) is None:
            return False
        rec = dict(phase="interrupted", complete=False, signal="SIGTERM" if terminated else "SIGINT",
                   step=int(self.state.steps), iter=int(self.state.evals))
        self.save(self.state, self.history + [rec])
        return True

    def chosen(self, history):
        """The record of the chosen (best) gains: its held-out validation (from the history)."""
        src = [h for h in history if h.get("best")][-1]
        keys = ("val_loss", "val_rmse", "val_cvar95", "val_diverged", "smallest") + (
            ("families",) if "families" in src else ())
        return dict(phase="chosen", iter=src["iter"], step=src.get("step", 0), **{k: src.get(k) for k in keys})

    def _progress(self, state, rec, history, step_times, val_times, per_step):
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
                         f"val {fmt(val.get('val_rmse'))} m crashed {val.get('val_diverged', '-')} "
                         f"margin {fmt(rec['smallest'], '+.3f')} refused {rec['refused_total']} "
                         f"rejected {rec['rejected_total']} elapsed {rec['elapsed']:6.0f}s ETA "
                         + (f"{eta:6.0f}s   " if np.isfinite(eta) else "     - s   "))
        sys.stderr.flush()


@functools.partial(jax.jit, static_argnums=(0, 1))
def _scored(objective, cfg, log, scenarios):
    """A validation log's per-sample costs and the objective's aggregate of them, as one compiled
    program (op by op, each of the metrics' operations compiled a small program of its own)."""
    sc, _ = per_sample_cost(log, scenarios, cfg, objective)
    return sc, objective.aggregate(sc.J)


class RunStopped(RuntimeError):
    """A run that cannot go on (one line: why and what to change)."""


def _clear(out):
    """Remove the files a fresh run had written before it stopped with nothing to resume."""
    for f in RUN_FILES:
        if os.path.exists(os.path.join(out, f)):
            os.remove(os.path.join(out, f))


@file_system_errors("tuning.tune")
def main(argv=None):
    """The command; returns its exit status (0 done, 130 Ctrl-C, 143 SIGTERM: resumable)."""
    p = _parser(__doc__)
    args = p.parse_args(argv)
    s = settings_from_args(p, args)
    resume = bool(getattr(args, "resume", None))
    out = getattr(args, "resume", None) or getattr(args, "out", "results/tune")
    if os.path.exists(out) and not os.path.isdir(out):
        p.error(f"--out {out}: exists and is not a folder")
    apply_cache_arg(args)
    use_all_cores()
    jax.config.update("jax_enable_x64", not s.float32)
    _check_inputs(p, s)                       # nothing is created on disk before this
    prepare_out(p, out, files=RUN_FILES)
    hold_folder(p, out, "tuning run")         # one writer per folder (as sweeps)
    if not resume:
        refuse_other_run(p, out, getattr(args, "overwrite", False), files=RUN_FILES)
        write_settings(out, s.to_dict(), precision="float32" if s.float32 else "float64", **device_summary())
    run = Run(s, out, progress=not getattr(args, "no_progress", False))
    restore_sigterm = handle_sigterm()
    try:
        gains, history, state = run.run(resume=resume)
    except (RestoreError, RunStopped, CheckpointError) as e:
        if not resume and not os.path.exists(os.path.join(out, "checkpoint.npz")):
            _clear(out)                         # nothing to resume: leave the folder as it was found
        p.exit(2, f"\n{p.prog}: error: {e}\n")
    except KeyboardInterrupt as e:
        terminated = isinstance(e, Terminated)
        saved = run.interrupted(terminated)
        if not saved and not resume:
            _clear(out)
        sys.stderr.write(f"\n{'terminated (SIGTERM)' if terminated else 'interrupted'}: "
                         + (f"checkpoint and history written at step {int(run.state.steps)} (incomplete); the best "
                            f"gains so far are {out}/best_gains.json; continue with python -m tuning.tune --resume "
                            f"{out}\n" if saved else "before the start was checkpointed: nothing kept, start again\n"))
        return 143 if terminated else 130
    finally:
        restore_sigterm()
    figures(run, history, out)
    print(f"wrote {out}/tuned_gains.json (the chosen gains, step {history[-1]['step']}), last_gains.json, "
          "best_gains.json, history.json, checkpoint.npz, tune_*.png")
    print(summary_line(history, s, state))     # its last line: the chosen gains' held-out crashes
    return 0


if __name__ == "__main__":
    from ftcjax.cli import exit_now
    exit_now(main())
