"""Files written atomically: the one writer every result, checkpoint and chunk goes through.

A file is written to a temporary beside it (``.NAME.tmp.EXT`` in the same folder, so the rename
stays on one file system) and renamed over the target once complete: a reader sees the old file or
the new one, never a part. If the write fails (a full disk, an interrupt), the temporary is removed
and the error propagates with its path.
"""

from __future__ import annotations

import contextlib
import json
import os

import numpy as np

__all__ = ["atomic_path", "write_json", "write_text", "save_npz", "save_figure", "temporary_name"]


def temporary_name(path: str, per_process: bool = False) -> str:
    """The temporary that ``atomic_path`` writes ``path`` through: ``.NAME.tmp.EXT`` beside it
    (the extension kept last, as ``np.savez`` requires); ``.NAME.PID.tmp.EXT`` with
    ``per_process``."""
    folder, name = os.path.split(path)
    stem, ext = os.path.splitext(name)
    return os.path.join(folder, f".{stem}.{os.getpid()}.tmp{ext}" if per_process else f".{stem}.tmp{ext}")


@contextlib.contextmanager
def atomic_path(path: str, make_folder: bool = True, per_process: bool = False):
    """Yield a temporary path to write; on a clean exit it replaces ``path``, on any exception
    (KeyboardInterrupt included) it is removed and the exception re-raised. ``per_process``: a
    temporary of this process's own, for a file that several processes may write at once (each
    renames a whole file into place, so a reader still sees no part)."""
    folder = os.path.dirname(path)
    if make_folder and folder:
        os.makedirs(folder, exist_ok=True)
    tmp = temporary_name(path, per_process)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_json(path: str, obj, indent: int = 2) -> None:
    """``obj`` as JSON to ``path``, atomically."""
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        json.dump(obj, fh, indent=indent, sort_keys=False)


def write_text(path: str, text: str) -> None:
    """``text`` to ``path``, atomically."""
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        fh.write(text)


def save_npz(path: str, compressed: bool = False, **arrays) -> None:
    """``np.savez(path, **arrays)`` (``np.savez_compressed`` if ``compressed``), atomically;
    ``path`` should end in ``.npz``."""
    with atomic_path(path) as tmp:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)


def save_figure(fig, path: str, **savefig_kw) -> None:
    """``fig.savefig(path, **savefig_kw)``, atomically (the format from ``path``'s extension)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **savefig_kw)
