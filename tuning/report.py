"""What a tuning run reports: the summary line (the chosen gains against the starting gains, the
restored start and the defaults, with their held-out crashes) and the figures (losses and
margins, the gains' change, tracking before and after)."""

from __future__ import annotations

import os

import jax
import numpy as np

import ftcjax
from ftcjax.files import save_figure
from tuning.settings import TuneSettings

__all__ = ["summary_line", "figures", "fmt"]


def fmt(v, spec=".4f"):
    return "  -   " if v is None else format(v, spec)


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
    margins = [
        h["smallest"] for h in history if h["phase"] in ("tune", "es", "start") and h.get("smallest") is not None
    ]
    end = chosen if chosen and chosen.get("val_rmse") is not None else (vals[-1] if vals else None)
    parts = []
    if end and first.get("val_rmse"):
        what = "--gains" if s.gains else "the controller's defaults"
        txt = (f"held-out mean RMSE (exact controller, {s.val_samples} samples"
               + (f" of each of {len(s.families())} families, weighted" if len(s.families()) > 1 else "")
               + f") of the chosen gains: "
               f"{_change(first['val_rmse'], end['val_rmse'])} against the starting gains ({what})")
        if start.get("restored") and start.get("val_rmse"):
            txt += f", {_change(start['val_rmse'], end['val_rmse'])} against the restored start"
        if defaults and defaults.get("val_rmse"):
            txt += f", {_change(defaults['val_rmse'], end['val_rmse'])} against the defaults"
        parts.append(txt + f"; CVaR95 {fmt(first.get('val_cvar95'))} -> {fmt(end.get('val_cvar95'))} m")
    parts.append(
        f"{len(tune)} steps, {int(state.refused)} refused by the constraint, {int(getattr(state, 'rejected', 0))} "
        f"rejected by the descent check, {int(state.nonfinite)} non-finite gradients"
    )
    if margins:
        parts.append(f"smallest margin at every iterate >= {min(margins):.4f} (floor {s.margin_floor}); "
                     f"final {margins[-1]:.4f}")
    fams = (end or {}).get("families")
    if fams:
        parts.append("per family (held-out objective, mean RMSE, crashed of " + f"{s.val_samples}): " + ", ".join(
            f"{name} {f['val_loss']:.4g}, {fmt(f.get('val_rmse'))} m, {f['val_diverged']}" for name, f in fams.items()))
    line = "; ".join(parts)
    n_div = end.get("val_diverged") if end else None
    n_val = s.val_samples * len(s.families())
    if n_div:
        line += (f"\nWARNING: the chosen gains crash {n_div} of {n_val} held-out flights "
                 f"(the starting gains: {first.get('val_diverged')})")
    elif n_div == 0:
        line += f"\nthe chosen gains crash 0 of {n_val} held-out flights"
    return line


def figures(run, history, out):
    """tune_loss.png, tune_gains.png and tune_tracking.png of a finished ``tune.Run`` in ``out``."""
    import matplotlib  # noqa: PLC0415  (only to draw: importing tuning stays light, picks no display)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  (after the Agg backend is chosen)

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
    fig.tight_layout(), save_figure(fig, os.path.join(out, "tune_loss.png"), dpi=130), plt.close(fig)
    spec = ftcjax.get_controller(run.s.controller)
    g1 = spec.gains_cls.from_json(os.path.join(out, "tuned_gains.json"), run.dtype)
    names = list(spec.tunable)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ratio = [float(np.asarray(getattr(g1, n))) / float(np.asarray(getattr(run.g0, n))) for n in names]
    ax.bar(range(len(names)), ratio), ax.axhline(1, color="k", lw=0.8)
    ax.set_xticks(range(len(names)), names, rotation=60), ax.set_ylabel("tuned / initial"), ax.set_yscale("log")
    fig.tight_layout(), save_figure(fig, os.path.join(out, "tune_gains.png"), dpi=130), plt.close(fig)
    sub = ftcjax.stack([ftcjax.index(run.val, i) for i in range(min(3, run.s.val_samples))])
    # a validation that fits one group per device: its groups, so that the three flights, padded to
    # one group per device, run the validation's program; a larger one: groups of their own (a
    # program of their own either way, and one group of 8 pads less than one of the validation's)
    n_val, n_dev = ftcjax.batch_size(run.val), jax.device_count()
    mb = ftcjax.resolve_micro_batch("auto", n_val, n_dev)
    mb = mb if n_val <= mb * n_dev else "auto"
    before = ftcjax.rollout_batch(run.val_cfg, run.g0, sub, micro_batch=mb)
    after = ftcjax.rollout_batch(run.val_cfg, g1, sub, micro_batch=mb)
    n = ftcjax.batch_size(sub)
    fig, ax = plt.subplots(1, n, figsize=(4.4 * n, 4), squeeze=False)
    for i in range(n):
        a = ax[0, i]
        a.plot(np.asarray(before.ref_pos[i, :, 0]), np.asarray(before.ref_pos[i, :, 1]), "k:", label="reference")
        a.plot(np.asarray(before.state.pos_w[i, :, 0]), np.asarray(before.state.pos_w[i, :, 1]), label="initial gains")
        a.plot(np.asarray(after.state.pos_w[i, :, 0]), np.asarray(after.state.pos_w[i, :, 1]), label="tuned gains")
        a.set_xlabel("x (m)"), a.set_ylabel("y (m)"), a.set_title(f"validation sample {i}")
    ax[0, 0].legend(fontsize=8)
    fig.tight_layout(), save_figure(fig, os.path.join(out, "tune_tracking.png"), dpi=130), plt.close(fig)
