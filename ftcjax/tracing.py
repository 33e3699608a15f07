"""Tracing with fewer garbage collections.

Tracing and lowering a closed-loop program allocate millions of short-lived Python objects (the
jaxpr's equations, tracers, MLIR builders). With Python's default thresholds the cyclic garbage
collector runs a young-generation pass every 700 net allocations and scans the survivors again
and again, which is ~25 % of a rollout gradient's tracing and lowering (measured: 5.5 s against
4.2 s with a young-generation threshold of 100,000; docs/performance.md, "Tracing with fewer
garbage collections"). Reference counting frees nearly all of those objects without the
collector; the collector is only needed for cycles, which it still collects, less often.

``fewer_collections()`` raises the young generation's threshold to ``GEN0`` for as long as any
thread is inside it (it nests, and is safe across the background compilation's threads) and
restores the previous thresholds when the last one leaves, unless the program changed them
meanwhile. A collector that is off, or a threshold already higher, is left alone. The library's
compiled entry points (``ftcjax.trace_cache.Program``'s calls, ``ftcjax.rollout``, the background
compilation) run inside it. While any of them runs, the whole process has the raised threshold
(it is one setting): a background compilation keeps it raised for its ~10-60 s.
"""

from __future__ import annotations

import contextlib
import gc
import threading

__all__ = ["fewer_collections", "GEN0"]

GEN0 = 100_000

_lock = threading.Lock()
_depth = 0
_saved: tuple | None = None      # the thresholds to restore (None: this module changed nothing)


def _raised(thresholds: tuple) -> tuple:
    return (GEN0, *thresholds[1:])


@contextlib.contextmanager
def fewer_collections():
    """Run the body with the young generation's collection threshold raised to ``GEN0``."""
    global _depth, _saved
    with _lock:
        if _depth == 0:
            now = gc.get_threshold()
            _saved = now if 0 < now[0] < GEN0 else None
            if _saved is not None:
                gc.set_threshold(*_raised(_saved))
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved is not None:
                if gc.get_threshold() == _raised(_saved):       # not changed by the program meanwhile
                    gc.set_threshold(*_saved)
                _saved = None
