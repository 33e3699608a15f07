"""The README's benchmark table is the committed benchmark run, and the benchmark's peer worker
refuses clearly where Crazyflow is absent (nothing here times anything: speed is measured by
``python -m experiments.benchmark``, never asserted in tests)."""

import json
import os
import subprocess
import sys

from experiments import benchmark

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "docs", "bench_2core_float32.json")


def test_readme_benchmark_table_is_the_committed_run():
    with open(BENCH) as f:
        res = json.load(f)
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    t = benchmark.table(res)
    assert t in readme
    # every target the run was judged against is in the table, with the run's own figure
    assert f"{res['derived']['grad_over_forward_B1024_all_devices']:.3f}" in t
    assert f"{res['derived']['first_compile_s_B1024']:.1f} s" in t


def test_peer_flags_are_checked_before_anything_runs():
    for argv, msg in ((["--peer-only"], "--peer-only needs --peer"),
                      (["--peer", "crazyflow", "--peer-rounds", "0"], "--peer-rounds must be >= 1")):
        r = subprocess.run([sys.executable, "-m", "experiments.benchmark", *argv], cwd=ROOT, capture_output=True,
                           text=True)
        assert r.returncode == 2 and msg in r.stderr, r.stderr


def test_peer_worker_without_crazyflow_names_the_fix():
    """This environment does not have Crazyflow (it pins another JAX); the worker says how to
    provide it, in one line, instead of a traceback."""
    try:
        import crazyflow  # noqa: F401
        import pytest
        pytest.skip("crazyflow is installed here")
    except ImportError:
        pass
    r = subprocess.run([sys.executable, "-m", "experiments.peer_crazyflow", "--batches", "4", "--steps", "2"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 1
    assert "--peer-python" in r.stderr and "Traceback" not in r.stderr
