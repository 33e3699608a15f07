"""The flags of ``python -m tuning.tune`` and their checks, before anything is traced: the parser
(its help from the settings' fields), ``settings_from_args`` (the flags, or a resumed run's saved
settings, as ``TuneSettings``) and ``_check_inputs`` (files and ranges)."""

from __future__ import annotations

import argparse
import dataclasses
import os

import jax.numpy as jnp

import ftcjax
from ftcjax.cli import (
    add_cache_arg,
    add_plugin_arg,
    command_parser,
    scenario_help,
)
from ftcjax.stability import BOUND_SETS_HELP, STATES
from tuning.checkpoint import (
    CheckpointError,
    read_checkpoint,
    read_settings,
)
from tuning.settings import RESUMABLE, TuneSettings

_HELP = dict(
    controller="controller name (default proposed)",
    scenario=scenario_help() + "; or several separated by commas, a mixture of flight families trained and "
             "validated together, each with --samples and --val-samples flights (default case2)",
    weights="with several --scenario families: their weights in the objective, e.g. 2,1,1 (default equal)",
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
    w_near="weight of the near-crash term: a soft maximum of how far a flight goes past --near-error, --near-tilt "
           "and --near-rate (0: off, the default)",
    near_error="position error where the near-crash term starts, m (default 2)",
    near_tilt="tilt where the near-crash term starts, degrees (default 60)",
    near_rate="body rate where the near-crash term starts, rad/s (default 10)",
    w_headroom="weight of the thrust-headroom term: the time the applied thrust spends in the top of its range "
               "(0: off, the default)",
    headroom="the fraction of the thrust range above which the headroom term counts (default 0.9)",
    bounds="bound set of the stability constraint: " + BOUND_SETS_HELP.replace("%", "%%") + " (default near_hover)",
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
    return dict(method=("adam", "es"), grad_mode=("reverse", "forward"), state=STATES)


def _parser(doc: str):
    p = command_parser(doc, argument_default=argparse.SUPPRESS)
    add_plugin_arg(p)
    p.add_argument("--out", help="output folder (default results/tune)")
    p.add_argument("--resume", help="continue the run saved in this folder (its settings are reused; "
                                    f"only {', '.join('--' + r.replace('_', '-') for r in RESUMABLE)} may change)")
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    p.add_argument("--overwrite", action="store_true",
                   help="a fresh run into a folder that holds another tuning run replaces it (otherwise refused)")
    add_cache_arg(p)
    for f in dataclasses.fields(TuneSettings):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            p.add_argument(flag, action="store_true", help=_HELP[f.name])
            continue
        typ = {"int": int, "float": float, "str": str, "Optional[float]": float, "Optional[str]": str}[str(f.type)]
        p.add_argument(flag, type=typ, choices=_choices().get(f.name), help=_HELP[f.name])
    return p




def settings_from_args(p, args):
    """TuneSettings from parsed arguments (fresh run) or from DIR/settings.json (``--resume``)."""
    given = {k: v for k, v in vars(args).items() if k not in ("out", "resume", "no_progress", "plugin",
                                                              "no_compile_cache", "overwrite")}
    if getattr(args, "resume", None):
        if getattr(args, "overwrite", False):
            p.error("--resume continues a run; --overwrite starts one afresh: give one of them")
        try:
            saved = TuneSettings.from_dict(read_settings(args.resume))
        except (CheckpointError, TypeError) as e:
            p.exit(2, f"{p.prog}: error: --resume {e}\n")
        except ValueError as e:
            p.exit(2, f"{p.prog}: error: --resume {args.resume}: its settings.json holds {e}\n")
        fixed = [k for k in given if k not in RESUMABLE and given[k] != getattr(saved, k)]
        if fixed:
            p.error("--resume keeps the saved settings; these may not change: "
                    + ", ".join(f"--{k.replace('_', '-')} (saved {getattr(saved, k)!r})" for k in fixed)
                    + f". Only {', '.join('--' + r.replace('_', '-') for r in RESUMABLE)} may be given again")
        try:
            read_checkpoint(args.resume)            # a damaged checkpoint is named now, before anything runs
        except CheckpointError as e:
            p.exit(2, f"{p.prog}: error: --resume {e}\n")
        s = saved.replace(**{k: v for k, v in given.items() if k in RESUMABLE})
    else:
        s = TuneSettings(**given)
    try:
        s.validate()
    except ValueError as e:
        p.error(str(e))
    if s.gains:
        if os.path.isdir(s.gains):
            p.error(f"--gains {s.gains}: is a folder, not a gains JSON file")
        if not os.path.isfile(s.gains):
            p.error(f"--gains {s.gains}: no such file")
    return s


def _check_inputs(p, s):
    """Every input read and checked before anything is written: the gains file, the scenario."""

    dtype = jnp.float32 if s.float32 else jnp.float64
    if s.gains:
        try:
            ftcjax.get_controller(s.controller).gains_cls.from_json(s.gains, dtype)
        except (ValueError, OSError, TypeError) as e:
            p.error(f"--gains {s.gains}: {e}")
    for fam in s.families():
        try:
            ftcjax.Scenario.from_spec(fam, dtype).validate()
        except ValueError as e:
            p.error(f"--scenario {e}")
