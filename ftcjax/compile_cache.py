"""Compiled programs kept between runs: JAX's persistent compilation cache in a per-user folder.

A closed-loop rollout or a tuner step takes tens of seconds to a few minutes to compile on a CPU
and milliseconds to load from disk. ``enable()`` turns on JAX's persistent cache so that a second
run of the same command (same program, JAX, XLA flags and devices: JAX's cache key covers them)
loads what the first compiled. Every command of this project and ``ftcjax.devices.use_all_cores``
call it.

Where (the first that applies):

* ``FTCJAX_NO_CACHE=1`` (or a command's ``--no-compile-cache``): off;
* ``FTCJAX_CACHE_DIR``: that folder;
* JAX's own ``JAX_COMPILATION_CACHE_DIR``, if the user set it: left as it is;
* otherwise ``$XDG_CACHE_HOME/ftcjax/jax`` (``~/.cache/ftcjax/jax``).

The folder is created private to the user (mode 700: JAX trusts what it loads from it). A folder
that cannot be written is reported in one line on stderr and the run compiles without a cache; a
damaged entry (truncated, or failing zlib's checksum) is reported in one line and recompiled, the
run goes on. Clear it with ``python -m ftcjax.compile_cache --clear`` (or delete the folder);
``python -m ftcjax.compile_cache`` says where it is and how large.

The cache changes no result: an entry is the executable XLA compiled for that exact program.
Call ``enable`` before the first compilation of the process: JAX opens its cache once.

The same folder's ``traced/`` subfolder keeps the traced programs of the rollout, the tuner's
gradient, training rollout and projection (``ftcjax.trace_cache``), so that a warm run skips
JAX's tracing as well; ``FTCJAX_NO_TRACE_CACHE=1`` turns that part off alone.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import warnings

import jax

__all__ = ["ENV_DIR", "ENV_OFF", "MIN_COMPILE_SECS", "default_dir", "configured_dir", "enable", "active_dir",
           "disabled_by_env", "size_bytes", "clear", "main"]

ENV_DIR = "FTCJAX_CACHE_DIR"
ENV_OFF = "FTCJAX_NO_CACHE"
# Programs that compile faster than this are not written (JAX's default is 1 s). 0: every
# program is kept, the small ones of eager operations too (a command's setup compiles 70-180 of
# them, ~30 ms each; loading one takes about half that): a warm tiny tune then started in 8.3-10 s
# against 10.3-12.3 s with 0.5 (three runs each, 2 cores). They add a few MB to the folder.
MIN_COMPILE_SECS = 0.0

_state = dict(dir=None, warned=False, hooked=False)


def disabled_by_env() -> bool:
    """Whether ``FTCJAX_NO_CACHE`` asks for no cache (any value but '', '0', 'false', 'no')."""
    return os.environ.get(ENV_OFF, "").strip().lower() not in ("", "0", "false", "no")


def default_dir() -> str:
    """The per-user folder: ``$XDG_CACHE_HOME/ftcjax/jax``, else ``~/.cache/ftcjax/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "ftcjax", "jax")


def configured_dir() -> str | None:
    """The folder ``enable()`` would use now (None when the cache is off by the environment)."""
    if disabled_by_env():
        return None
    return os.environ.get(ENV_DIR) or os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir()


def _warn(msg: str):
    """One line on stderr, once per process."""
    if not _state["warned"]:
        _state["warned"] = True
        sys.stderr.write(f"ftcjax: {msg}\n")
        sys.stderr.flush()


def _hook_warnings():
    """JAX reports a cache entry it cannot read or write as a two-line UserWarning per entry;
    show it as one line (once per process) and leave every other warning to the usual display."""
    if _state["hooked"]:
        return
    _state["hooked"] = True
    shown = warnings.showwarning

    def showwarning(message, category, filename, lineno, file=None, line=None):
        text = str(message)
        if "persistent compilation cache" in text and text.startswith("Error "):
            what = "read" if text.startswith("Error reading") else "write"
            cause = text.split(": ", 1)[1] if ": " in text else text
            _warn(f"compilation cache {_state['dir']}: could not {what} an entry ({cause[:160]}); "
                  "compiling it instead, the run goes on")
            return
        return shown(message, category, filename, lineno, file, line)

    warnings.showwarning = showwarning


def enable(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default ``configured_dir()``).

    Returns the folder in use, or None when the cache is off (``FTCJAX_NO_CACHE``) or the folder
    cannot be written (then one line on stderr says so and nothing else changes). Idempotent."""
    if path is None and disabled_by_env():
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.path.abspath(os.path.expanduser(path or configured_dir()))
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        probe = os.path.join(path, f".write_test_{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        _warn(f"compilation cache {path} cannot be used ({e.strerror or e}); compiling without it "
              f"(set {ENV_DIR} to another folder, or {ENV_OFF}=1)")
        return None
    _state["dir"] = path
    _hook_warnings()
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", path)
    if jax.config.jax_persistent_cache_min_compile_time_secs == 1.0:      # JAX's default: not the user's
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    return path


def active_dir() -> str | None:
    """The folder ``enable`` opened in this process (None before, or when the cache is off)."""
    return _state["dir"]


def size_bytes(path: str | None = None) -> int:
    """Bytes held by the cache folder (0 if absent)."""
    path = path or configured_dir() or default_dir()
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total


def clear(path: str | None = None) -> str:
    """Delete the cache folder (the next run compiles anew); returns its path."""
    path = path or configured_dir() or default_dir()
    shutil.rmtree(path, ignore_errors=True)
    return path


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m ftcjax.compile_cache",
                                description="Where ftcjax keeps compiled programs, how large, and how to clear it.")
    p.add_argument("--clear", action="store_true", help="delete the cache folder")
    args = p.parse_args(argv)
    path = configured_dir()
    if path is None:
        print(f"the compilation cache is off ({ENV_OFF} is set); its default folder is {default_dir()}")
        path = default_dir()
    if args.clear:
        print(f"cleared {clear(path)}")
        return
    n = sum(len(f) for _, _, f in os.walk(path)) if os.path.isdir(path) else 0
    traced = os.path.join(path, "traced")
    k = len(os.listdir(traced)) if os.path.isdir(traced) else 0
    print(f"{path}: {n} entries ({k} of them traced programs, in traced/), {size_bytes(path) / 2 ** 20:.1f} MiB "
          "(clear: python -m ftcjax.compile_cache --clear)")


if __name__ == "__main__":
    main()
