"""A command's run: its output folder's one-writer lock, another run's files refused, its
signals (SIGTERM handled as Ctrl-C, an interrupt Python swallowed raised again) and its exit.
The commands reach these through ``ftcjax.cli``."""

from __future__ import annotations

import argparse
import atexit
import fcntl
import os
import shutil
import signal
import socket
import sys
import threading

__all__ = ["hold_folder", "refuse_other_run", "exit_now", "Terminated", "handle_sigterm", "raise_if_interrupted"]

_HELD = {}


def hold_folder(p: argparse.ArgumentParser, out: str, what: str = "sweep"):
    """Take ``out``'s one-writer lock for the rest of the process: ``fcntl.flock`` on out/.lock,
    which holds "pid N on HOST" while held. A folder another live process holds is refused in one
    line naming the holder. The operating system releases a dead process's lock, so a lock file
    left by a process that died is taken over (its holder is named on stderr). Cleared at exit."""
    out = os.path.abspath(out)
    if out in _HELD:
        return
    path = os.path.join(out, ".lock")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        p.error(f"--out {out}: cannot create its lock file {path} ({e.strerror or e})")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
        os.close(fd)
        p.error(f"--out {out}: another {what} is writing there ({holder}); wait for it or choose another folder")
    prev = os.read(fd, 200).decode(errors="replace").strip()
    if prev:
        sys.stderr.write(f"note: {out} had a stale lock ({prev}, no longer running); taken over\n")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode(), 0)
    _HELD[out] = fd

    def release():
        try:
            os.ftruncate(fd, 0)
            os.close(fd)
        except OSError:
            pass
        _HELD.pop(out, None)
    atexit.register(release)
    return release


def refuse_other_run(p: argparse.ArgumentParser, out: str, overwrite: bool, files=(), folders=()):
    """Before anything is written: refuse a fresh run into ``out`` when it holds another run's
    ``files`` or non-empty ``folders`` (one line: what is there and how to go on), unless
    ``overwrite``, in which case those are removed."""
    found = [f for f in files if os.path.exists(os.path.join(out, f))]
    found += [d for d in folders if os.path.isdir(os.path.join(out, d)) and os.listdir(os.path.join(out, d))]
    if not found:
        return
    if not overwrite:
        p.error(f"--out {out}: holds another run ({', '.join(found)}); continue it with --resume {out}, "
                "choose another folder, or pass --overwrite to replace it")
    for f in found:
        path = os.path.join(out, f)
        try:
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        except OSError as e:
            p.error(f"--overwrite: cannot remove {path} ({e.strerror or e})")


def exit_now(code) -> None:
    """End a command's process with ``code`` (an int; None is 0): flush stdout and stderr, run
    the exit handlers (the folder locks' release), then ``os._exit``. An interrupt can land while
    XLA compiles on its own threads; normal interpreter shutdown would then tear the runtime down
    under them (a segmentation fault after the command had already written its results), which
    ``os._exit`` skips."""
    code = 0 if code is None else code
    if not isinstance(code, int):              # a SystemExit message
        sys.stderr.write(f"{code}\n")
        code = 1
    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


class Terminated(KeyboardInterrupt):
    """SIGTERM (what batch schedulers send), handled like Ctrl-C."""


# Signals whose handler raised: Python drops an exception raised while it runs a garbage-collector
# callback or a finaliser (XLA's own gc callback among them: "Exception ignored in ..."), so a
# Ctrl-C or SIGTERM landing there would be lost; ``raise_if_interrupted`` raises it again.
_RAISED: list = []


def handle_sigterm():
    """Until the returned function is called, SIGTERM raises ``Terminated`` (a KeyboardInterrupt)
    in the main thread, so a command's Ctrl-C path (partial results, resumable) runs for it too;
    exit status 143. SIGINT keeps raising KeyboardInterrupt (unless it is ignored, as in a shell's
    background job). Both are recorded, so that one Python swallowed is raised again by
    ``raise_if_interrupted`` at the command's next safe point. The returned function restores the
    previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    _RAISED.clear()

    def raise_terminated(signum, frame):
        _RAISED.append(signum)
        raise Terminated()

    def raise_interrupt(signum, frame):
        _RAISED.append(signum)
        raise KeyboardInterrupt()
    previous = {signal.SIGTERM: signal.signal(signal.SIGTERM, raise_terminated)}
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, raise_interrupt)
    previous_hook = sys.unraisablehook

    def quiet_when_recorded(unraisable):
        # Python reports an exception it drops ("Exception ignored in ...", with a traceback)
        # through sys.unraisablehook; an interrupt of ours is not lost but raised again at the next
        # safe point, so it is not reported as an error.
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and _RAISED:
            return
        previous_hook(unraisable)
    sys.unraisablehook = quiet_when_recorded

    def restore():
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sys.unraisablehook = previous_hook
        _RAISED.clear()
    return restore


def raise_if_interrupted():
    """Raise the interrupt (``Terminated`` for SIGTERM, else KeyboardInterrupt) of a signal whose
    handler's exception Python swallowed (``_RAISED``); called where a command may stop: each
    progress update, each tuner step. Nothing happens when no signal came."""
    if _RAISED:
        signum = _RAISED[-1]
        _RAISED.clear()
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
