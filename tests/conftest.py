"""Tests run in float64 by default (JAX_ENABLE_X64); float32 paths pass float32 arrays explicitly.

Rank promotion is strict so that a silent broadcast between mismatched shapes fails loudly.
"""
import os

os.environ.setdefault("JAX_ENABLE_X64", "1")
# Set as a variable, not only in this process's config, so that the commands the tests run in
# subprocesses trace under the same settings: their traced programs (ftcjax.trace_cache, whose
# key holds these settings) are then the ones the workers kept, loaded instead of traced again.
os.environ.setdefault("JAX_NUMPY_RANK_PROMOTION", "raise")
# No background compilation (ftcjax.warming) here: many tests call tuning.init without a step, and
# the first step's gradient it would warm (~10-40 s of compilation each) would outlive the test
# and compete with the next ones for the two cores. tests/test_trace_cache.py tests the mechanism
# with it on.
os.environ.setdefault("FTCJAX_NO_BACKGROUND_COMPILE", "1")
# Compiled programs are kept on disk for the run, the subprocesses the tests start included (they
# inherit the variable): a program that one xdist worker or subprocess compiled is loaded, not
# compiled again, by the others. The cache key is the program itself, so a changed program is
# compiled anew; results are those of the same compiled code.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache",
                                   "jax_compilation_cache"))

import contextlib
import errno
import gc
import json
import subprocess
import sys

import jax  # noqa: E402
import numpy as np
import pytest

from ftcjax import compile_cache, tracing

pytest_plugins = ("compile_report",)     # --compile-report FILE: where each test's seconds go

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# The same folder keeps traced programs too (ftcjax.trace_cache), for this process and the others.
compile_cache.enable()
# The library traces with the collector's young-generation threshold raised (ftcjax.tracing); the
# tests' own jitted functions, traced outside the library's entry points, get the same here.
gc.set_threshold(tracing.GEN0, *gc.get_threshold()[1:])


def run_on_two_devices(script: str) -> dict:
    """Run ``script`` in a fresh Python with 2 host devices (float64) from the repository root;
    return the JSON object printed on its last stdout line."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_ENABLE_X64="1")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", script], env=env, cwd=root, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture
def full_disk(monkeypatch):
    """A disk that fills while ``np.savez`` writes (every checkpoint and chunk goes through it):
    a few bytes land in the file, then ENOSPC. Undone when the test ends; ``full_disk.undo()``
    restores ``np.savez`` sooner."""
    def savez(path, *a, **kw):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(np, "savez", savez)

    class Undo:
        @staticmethod
        def undo():
            monkeypatch.undo()
    return Undo


@contextlib.contextmanager
def lock_held_by_another_process(folder):
    """folder/.lock held by a live process that says it is "pid 4242 on testhost"."""
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, os, time\n"
                               f"fd = os.open({str(folder / '.lock')!r}, os.O_RDWR | os.O_CREAT)\n"
                               "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, b'pid 4242 on testhost')\n"
                               "print('held', flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield
    finally:
        holder.kill()
        holder.wait()
