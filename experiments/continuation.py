"""Continuation over the bound sets: tune the paper's law under one thrust band, then widen the band
step by step to the full envelope, each stage starting from the gains the previous stage chose.

    python -m experiments.continuation --start docs/tuned/proposed_band40.json \\
        --stages band60,band80,full_envelope --out results/continuation -- \\
        --samples 64 --val-samples 1024 --iters 30 --lr 0.08 --dt 2e-3 --val-dt 1e-3 --duration 20 --val-every 10

Everything after ``--`` is passed to every stage's ``python -m tuning.tune`` (its flags; not
``--bounds``, ``--gains`` or ``--out``, which this script sets). Stage k runs in DIR/k_BOUNDS with
``--bounds BOUNDS --gains`` the previous stage's ``best_gains.json`` (the first stage's: ``--start``),
which the tuner restores onto the new band where they violate it (``tuning.restore``). The stages
run in one process, so they share the compiled rollout and gradient programs.

A stage whose folder already holds a finished run (its history's last record ``chosen``) is not
run again, and an interrupted stage is resumed (``--resume``), so an interrupted continuation is
continued by the same command. Writes
DIR/continuation.json: per stage its bound set, start file, the restore (moved or not, smallest
margin), the chosen iterate's held-out validation, and the chosen gains' smallest margin on the
stage's band (``ftcjax.stability.margin_on``).
"""

from __future__ import annotations

import json
import os
import sys

import ftcjax
from ftcjax.cli import command_parser, file_system_errors, prepare_out, write_json
from ftcjax.stability import BOUND_SETS_HELP, is_bound_set, margin_on
from tuning.tune import main as tune_main

_OWN = ("--bounds", "--gains", "--out", "--resume")


def parse_stages(text: str):
    """``band60,band80,full_envelope`` -> the list; ValueError naming the bad item."""
    stages = [s.strip() for s in text.split(",") if s.strip()]
    if not stages:
        raise ValueError("give at least one bound set")
    for s in stages:
        if not is_bound_set(s):
            raise ValueError(f"{s!r} is not a bound set: each must be {BOUND_SETS_HELP}")
    if len(set(stages)) != len(stages):
        raise ValueError(f"a list without repeats, got {stages}")
    return stages


def _finished(folder: str):
    """The history of the finished run in ``folder`` (its last record ``chosen``), or None."""
    path = os.path.join(folder, "history.json")
    if not (os.path.isfile(path) and os.path.isfile(os.path.join(folder, "best_gains.json"))):
        return None
    hist = json.loads(open(path).read())
    return hist if hist and hist[-1].get("phase") == "chosen" else None


def run(start: str, stages, out: str, tune_args, progress=True):
    """continuation.json's content (module docstring); runs the stages not yet finished."""
    rows, prev = [], start
    for k, bounds in enumerate(stages):
        folder = os.path.join(out, f"{k}_{bounds}")
        hist = _finished(folder)
        if hist is None:
            if progress:
                sys.stderr.write(f"stage {k + 1}/{len(stages)}: {bounds}, from {prev}\n")
            if os.path.isfile(os.path.join(folder, "checkpoint.npz")):     # an interrupted stage
                rc = tune_main(["--resume", folder])
            else:
                rc = tune_main(list(tune_args) + ["--bounds", bounds, "--gains", prev, "--out", folder,
                                                  "--overwrite"])
            if rc not in (0, None):
                raise RuntimeError(f"stage {bounds}: tuning.tune exited with status {rc}")
            hist = _finished(folder)
            if hist is None:
                raise RuntimeError(f"stage {bounds}: tuning.tune ended without a chosen iterate in {folder}")
        chosen = hist[-1]
        best = os.path.join(folder, "best_gains.json")
        st = next((h for h in hist if h.get("phase") == "start"), {})
        rows.append(dict(stage=k, bounds=bounds, start_file=prev, folder=folder, best_gains=best,
                         restored=st.get("restored"), restore_distance=st.get("restore_distance"),
                         start_smallest=st.get("smallest"),
                         chosen={key: chosen.get(key) for key in ("step", "val_loss", "val_rmse", "val_cvar95",
                                                                  "val_diverged")},
                         margin_on_band=margin_on(ftcjax.Gains.from_json(best), bounds)))
        if progress:
            c = rows[-1]["chosen"]
            sys.stderr.write(f"  {bounds}: chosen step {c['step']}, held-out mean {c['val_rmse']:.4f} m, "
                             f"CVaR95 {c['val_cvar95']:.4f} m, {c['val_diverged']} crashed, "
                             f"margin {rows[-1]['margin_on_band']:+.4f}\n")
        prev = best
    return dict(start=start, stages=list(stages), tune_args=list(tune_args), rows=rows)


@file_system_errors("experiments.continuation")
def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    tune_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = command_parser(__doc__)
    p.add_argument("--start", required=True, help="the first stage's starting gains JSON")
    p.add_argument("--stages", required=True, metavar="BOUNDS,...",
                   help="the bound sets, narrowest first, e.g. band60,band80,full_envelope")
    p.add_argument("--out", default="results/continuation", help="output folder (default results/continuation)")
    args = p.parse_args(own)
    try:
        stages = parse_stages(args.stages)
    except ValueError as e:
        p.error(f"--stages: {e}")
    if not os.path.isfile(args.start):
        p.error(f"--start: {args.start}: no such file")
    clash = [a for a in tune_args if a.split("=", 1)[0] in _OWN]
    if clash:
        p.error(f"after --: {', '.join(clash)} is set by this script per stage; remove it")
    prepare_out(p, args.out, files=("continuation.json",))
    res = run(args.start, stages, args.out, tune_args)
    write_json(os.path.join(args.out, "continuation.json"), res)
    print(f"wrote {args.out}/continuation.json")
    return 0


if __name__ == "__main__":
    from ftcjax.cli import exit_now
    exit_now(main())
