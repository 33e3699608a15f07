"""A tuning folder's files, verified: what ``python -m tuning.tune`` writes and reads back.

* ``settings.json``: ``{"kind": "tuning.tune", "format": FORMAT, "settings": {...}, ...}``.
  ``read_settings`` names, in one line, a folder that holds something else (a Monte Carlo sweep,
  a comparison, the paper's results, a file) or settings of another format.
* ``checkpoint.npz``: the state's leaves (``leaf_0`` ...), the history up to that state (JSON
  bytes, ``history``) and a SHA-256 ``digest`` of both. A write keeps the one before as
  ``checkpoint.prev.npz``, so a checkpoint damaged on disk (truncated, a flipped bit) is named
  and the run resumes from the previous one (``read_checkpoint``). The state and the history it
  holds are always one consistent pair: ``history.json`` beside it is a readable copy.

Every file goes through ``ftcjax.files`` (written to a temporary, then renamed).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile

import numpy as np

from ftcjax.cli import describe_kind
from ftcjax.files import save_npz, write_json

__all__ = ["KIND", "FORMAT", "RUN_FILES", "CheckpointError", "read_settings", "write_settings", "write_checkpoint",
           "read_checkpoint", "what_folder_holds"]

KIND = "tuning.tune"
FORMAT = 2
CHECKPOINT, PREVIOUS = "checkpoint.npz", "checkpoint.prev.npz"
# The files a tuning run leaves in its folder (a fresh run refuses a folder holding any of them).
RUN_FILES = (
    "settings.json", CHECKPOINT, PREVIOUS, "history.json", "tuned_gains.json", "best_gains.json", "last_gains.json",
)


class CheckpointError(ValueError):
    """A tuning folder that cannot be resumed; the message is one line saying why and what to do."""


def what_folder_holds(folder: str) -> str | None:
    """What another command left in ``folder`` (None: nothing recognised)."""
    has = lambda name: os.path.exists(os.path.join(folder, name))  # noqa: E731
    if has("chunks") or has("summary.json") or has("samples.npz"):
        return "a Monte Carlo sweep (experiments.monte_carlo)"
    if has("comparison.json") or has("scores"):
        return "a comparison (experiments.compare)"
    if has("paper_results.json"):
        return "the paper's results (experiments.paper)"
    return None


def write_settings(folder: str, settings: dict, **extra) -> None:
    write_json(os.path.join(folder, "settings.json"), dict(kind=KIND, format=FORMAT, settings=settings, **extra))


def read_settings(folder: str) -> dict:
    """The saved settings dict of the tuning run in ``folder``; ``CheckpointError`` (one line) if
    ``folder`` is not a resumable tuning run."""
    if not os.path.exists(folder):
        raise CheckpointError(f"{folder}: no such folder")
    if not os.path.isdir(folder):
        raise CheckpointError(f"{folder} is a file, not a tuning run's folder")
    path = os.path.join(folder, "settings.json")
    other = what_folder_holds(folder)
    if not os.path.isfile(path):
        raise CheckpointError(f"{folder} holds {other}, not a tuning run" if other else
                              f"{folder}: no settings.json there, so it holds no tuning run")
    try:
        with open(path) as fh:
            d = json.load(fh)
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is damaged (not valid JSON: {e}); the run cannot be resumed, start afresh "
                              "in another folder or with --overwrite") from None
    if not isinstance(d, dict) or not isinstance(d.get("settings"), dict):
        raise CheckpointError(f"{path} holds no tuning settings" + (f" ({folder} holds {other})" if other else ""))
    kind = d.get("kind")
    if kind is not None and kind != KIND:
        raise CheckpointError(f"{folder} holds {describe_kind(kind)}, not a tuning run")
    if kind is None and other:
        raise CheckpointError(f"{folder} holds {other}, not a tuning run")
    fmt = d.get("format", 1)
    if fmt != FORMAT:
        raise CheckpointError(f"{path}: tuning settings of format {fmt}, this version reads format {FORMAT} only; "
                              "start afresh in another folder")
    if not os.path.exists(os.path.join(folder, CHECKPOINT)) and not os.path.exists(os.path.join(folder, PREVIOUS)):
        raise CheckpointError(f"{folder}: settings.json but no {CHECKPOINT} there, so there is nothing to resume")
    return d["settings"]


def _digest(leaves, history_bytes: bytes) -> str:
    h = hashlib.sha256()
    for a in leaves:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(history_bytes)
    return h.hexdigest()


def write_checkpoint(folder: str, leaves, history: list) -> None:
    """The state's leaves and the history up to it, with their digest; the checkpoint before is
    kept as checkpoint.prev.npz. Then history.json, a readable copy of the same history."""
    leaves = [np.asarray(a) for a in leaves]
    hb = json.dumps(history).encode()
    path = os.path.join(folder, CHECKPOINT)
    if os.path.exists(path):
        os.replace(path, os.path.join(folder, PREVIOUS))
    save_npz(path, history=np.frombuffer(hb, np.uint8), digest=np.asarray(_digest(leaves, hb)),
             **{f"leaf_{i}": a for i, a in enumerate(leaves)})
    write_json(os.path.join(folder, "history.json"), history)


def _read_one(path: str):
    """(leaves, history) of one checkpoint file, or raise ValueError saying how it is damaged."""
    try:
        with np.load(path) as d:
            names = d.files
            if "digest" not in names or "history" not in names:
                raise ValueError("it has no digest or no history (not written by this version)")
            n = sum(1 for f in names if f.startswith("leaf_"))
            leaves = [d[f"leaf_{i}"] for i in range(n)]
            hb = d["history"].tobytes()
            digest = str(d["digest"])
    except FileNotFoundError:
        raise ValueError("it is missing") from None
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as e:
        raise ValueError(f"it is unreadable ({type(e).__name__}: {e})" if str(e) else
                         f"it is unreadable ({type(e).__name__})") from None
    except ValueError as e:
        raise ValueError(f"it is unreadable ({e})") from None
    if _digest(leaves, hb) != digest:
        raise ValueError("its digest does not match its contents")
    try:
        history = json.loads(hb.decode())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"its history is not valid JSON ({e})") from None
    return leaves, history


def read_checkpoint(folder: str, warn=None):
    """(leaves, history, file name) of the newest intact checkpoint in ``folder``. A damaged
    checkpoint.npz is named through ``warn`` (one line) and the previous one is used;
    ``CheckpointError`` (one line, what to do) when neither is intact."""
    path = os.path.join(folder, CHECKPOINT)
    try:
        return (*_read_one(path), CHECKPOINT)
    except ValueError as e:
        first = f"{path}: {e}"
    prev = os.path.join(folder, PREVIOUS)
    if not os.path.exists(prev):
        raise CheckpointError(f"{first}, and no earlier checkpoint is kept; the run cannot be resumed: start afresh "
                              "in another folder or with --overwrite")
    try:
        leaves, history = _read_one(prev)
    except ValueError as e:
        raise CheckpointError(f"{first}, and the earlier {prev}: {e}; the run cannot be resumed: start afresh in "
                              "another folder or with --overwrite") from None
    if warn is not None:
        last = history[-1] if history else {}
        warn(f"{first}; resuming from the earlier {PREVIOUS} (step {last.get('step', 0)})")
    return leaves, history, PREVIOUS
