"""Kept programs compiled in the background: ``start(program, *args)`` (``Program.warm``).

A cold start compiles its programs one after another, yet XLA's compilation does not hold
Python's lock and uses ~1.4 of a 2-core machine's cores on average. ``start`` compiles a
``ftcjax.trace_cache.Program`` for the arguments a later call will pass (same shapes, dtypes,
weak types and placement) in a background thread (``WARM_THREADS`` at once) and returns at once;
that call waits for it and runs what was compiled. The tracing holds Python's lock and the
compilation does not, so the compilation overlaps with the caller's own work (another program's
compilation, a rollout): ``tuning.init`` warms the first step's gradient and projection while it
restores theta and computes the starting loss (docs/performance.md, "The tuner's step,
accounted for"). The programs are those the calls would compile, so results are bitwise the same.

A background thread does not inherit its caller's thread-local JAX settings (``with
jax.enable_x64()``, ``jax.default_matmul_precision``, a mesh in context): where they differ from
the caller's, the background compilation does nothing and the call compiles as it would have.
An error in the background is not raised there: the call then compiles (and raises) as it would
have. Off with ``FTCJAX_NO_BACKGROUND_COMPILE=1``, and in runs of several processes (each
compiles its programs in the same order).
"""

from __future__ import annotations

import concurrent.futures
import os
import threading

import jax

from .tracing import fewer_collections

__all__ = ["start", "wait", "drop", "enabled", "ENV_OFF", "WARM_THREADS"]

ENV_OFF = "FTCJAX_NO_BACKGROUND_COMPILE"
WARM_THREADS = 2            # programs compiled at once in the background
_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def enabled() -> bool:
    """Whether ``start`` compiles in the background (module docstring)."""
    return os.environ.get(ENV_OFF, "").strip().lower() in ("", "0", "false", "no") and jax.process_count() == 1


def _context() -> tuple:
    """What a trace reads besides its arguments and source, as the calling thread sees it: JAX's
    settings, the default device and the mesh in context."""
    from . import trace_cache  # noqa: PLC0415  (trace_cache imports this module)

    return trace_cache._environment(), str(jax.config.jax_default_device), repr(jax.sharding.get_abstract_mesh())


def _background() -> concurrent.futures.ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(WARM_THREADS, thread_name_prefix="ftcjax-compile")
        return _pool


def start(prog, *args) -> bool:
    """Start compiling ``prog`` for ``args`` in the background (module docstring). Returns whether
    a compilation was started: not when off, for traced or uncacheable arguments, or when this
    call key is compiled or warming already."""
    from . import trace_cache  # noqa: PLC0415

    if not enabled():
        return False
    statics, dyn, args = prog._canonical(args)
    try:
        mem_key, leaves = prog._call_key(statics, dyn)
    except (trace_cache.Uncacheable, TypeError):
        return False
    with prog._lock:
        if mem_key in prog._warming or mem_key in prog._mem:
            return False
        prog._warming[mem_key] = _background().submit(_compile, prog, args, mem_key, leaves, _context())
    return True


def _compile(prog, args, mem_key, leaves, context):
    """In the background: the call's entry (traced or loaded) and its compilation, as the call
    itself would make them."""
    with fewer_collections():
        _compile_now(prog, args, mem_key, leaves, context)


def _compile_now(prog, args, mem_key, leaves, context):
    from . import trace_cache  # noqa: PLC0415

    if _context() != context:       # the caller's thread-local settings: the call compiles itself
        return
    where = trace_cache.folder()
    entry = None
    if where is not None:
        statics, tdef, sig = mem_key
        entry = prog._entry(where, statics, tdef, leaves, sig)
        with prog._lock:
            prog._mem.setdefault(mem_key, entry)
            entry = prog._mem[mem_key]
    if entry is None:
        prog.jitted.lower(*args).compile()
    else:
        entry[0].lower(*trace_cache._committed(leaves)).compile()


def wait(prog, statics, dyn) -> None:
    """Before a call of ``prog``: wait for the background compilation of its key, if any (its
    error, if any, is left for the call to meet again)."""
    from . import trace_cache  # noqa: PLC0415

    try:
        mem_key, _ = prog._call_key(statics, dyn)
    except (trace_cache.Uncacheable, TypeError):
        return
    with prog._lock:
        fut = prog._warming.pop(mem_key, None)
    if fut is not None:
        try:
            fut.result()
        except Exception:  # noqa: BLE001  (the call compiles as it would have)
            pass


def drop(prog) -> None:
    """Forget every background compilation of ``prog`` no call has waited for (those not started
    yet are cancelled): for a caller that will not make the calls it warmed, e.g. after an error."""
    with prog._lock:
        futs, prog._warming = list(prog._warming.values()), {}
    for f in futs:
        f.cancel()
