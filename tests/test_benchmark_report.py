"""The user guide's benchmark table (docs/guide/benchmark.md) is the committed benchmark run, and
the benchmark's peer worker refuses clearly where Crazyflow is absent (nothing here times anything: speed is measured by
``python -m experiments.benchmark``, never asserted in tests)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import ftcjax.devices
from experiments import bench_sweep, bench_tuning, benchmark, gauge, peer_crazyflow

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "docs", "bench_2core_float32.json")
TUNING = os.path.join(ROOT, "docs", "bench_tuning.json")


def test_readme_benchmark_table_is_the_committed_run():
    with open(BENCH) as f:
        res = json.load(f)
    with open(os.path.join(ROOT, "docs", "guide", "benchmark.md")) as f:
        readme = f.read()
    t = benchmark.table(res)
    assert t in readme
    # every target the run was judged against is in the table, with the run's own figure
    assert f"{res['derived']['grad_over_forward_B1024_all_devices']:.3f}" in t
    assert f"{res['derived']['first_compile_s_B1024']:.1f} s" in t


def test_readme_tuner_profile_is_the_committed_run():
    with open(TUNING) as f:
        res = json.load(f)
    with open(os.path.join(ROOT, "docs", "guide", "benchmark.md")) as f:
        readme = f.read()
    prof = res["tuning_profile"]
    assert bench_tuning.profile_table(prof) in readme
    assert bench_tuning.targets_table(prof, res.get("quick_tune")) in readme
    with open(os.path.join(ROOT, "README.md")) as f:
        assert bench_tuning.targets_table(prof, res.get("quick_tune")) in f.read()
    for p in prof:
        # the pieces a step was split into add up to its wall time: within 5 %, since each figure is
        # a median over the timed steps on its own (the medians of parts need not sum to the
        # median of the whole), plus 50 ms of host dispatch between pieces
        pieces = sum(v for k, v in p["step_pieces_s"].items() if k != "descent_trials")
        assert abs(p["step_s"] - pieces) <= 0.05 * p["step_s"] + 0.05, p


def test_tuner_targets_read_the_right_profiles():
    """Verdicts from a made-up set of profiles: each target reads its own batch, precision and cache."""
    def prof(B, precision, cache, step, first, init=1.0):
        return dict(B=B, steps=20000, precision=precision, compilation_cache=cache, step_s=step, first_step_s=first,
                    init_s=init)
    ps = [prof(64, "float64", "cold", 2.0, 20.0, init=15.0), prof(64, "float64", "warm", 2.0, 4.0, init=0.5),
          prof(64, "float32", "cold", 1.0, 1.0), prof(1024, "float64", "cold", 31.0, 90.0)]
    t = bench_tuning.targets(ps)
    # the first step's targets count init as well (it compiles the step's programs in the background)
    assert list(t.values()) == [2.0, 31.0, 35.0, 4.5]
    table = bench_tuning.targets_table(ps)
    assert "| tuner step 64 x 20000, float64 (s) <= 3 | 2.0 s | met |" in table
    assert "| tuner step 1024 x 20 s, float64 (s) <= 30 | 31.0 s | missed |" in table
    assert "| init + first step 64 x 20000, float64, cold cache (s) <= 30 | 35.0 s | missed |" in table
    assert "| init + first step 64 x 20000, float64, warm cache (s) <= 5 | 4.5 s | met |" in table
    assert "not measured" in bench_tuning.targets_table(ps[:1])


def test_gauge_reads_a_loop_of_small_kernels_and_shows_in_the_profile_table():
    """The gauge (experiments.gauge) times a fixed launch-bound loop on every device; its reading
    is positive and finite, and its loop really is a chain of kernels (each stage's sum ends a
    fusion, so XLA cannot merge the stages): the figure measures launches, as the engine's loops
    are bound. (How it follows a slowdown is measured, not asserted: docs/performance.md.)"""
    r = gauge.reading(repeats=1)
    assert np.isfinite(r["loop_us"]) and r["loop_us"] > 0 and r["matmul_gflops"] > 0
    compiled, _ = gauge._loop()
    assert compiled.as_text().count("fusion(") >= gauge.LOOP_KERNELS
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        gauge.reading(repeats=0)
    s = gauge.span({"loop_us": 2.0}, {"loop_us": 4.0})
    assert s["loop_us"] == 3.0 and s["before"]["loop_us"] == 2.0
    p = dict(B=64, steps=20000, precision="float64", compilation_cache="cold", init_s=1.0, first_step_s=2.0,
             step_s=3.0, step_pieces_s={"estimate": 3.0}, validation_per_step_s=0.1, host_per_step_s=0.01)
    assert bench_tuning.profile_table([p]).splitlines()[-1].endswith("| 0.010 | - |")
    assert bench_tuning.profile_table([p | {"gauge": s}]).splitlines()[-1].endswith("| 0.010 | 3.00 |")


def test_peer_flags_are_checked_before_anything_runs():
    for argv, msg in (
        (["--tuning-only"], "--tuning-only needs --tuning"),
        (["--peer-only"], "--peer-only needs --peer"),
        (["--peer", "crazyflow", "--peer-rounds", "0"], "--peer-rounds must be >= 1"),
    ):
        r = subprocess.run([sys.executable, "-m", "experiments.benchmark", *argv], cwd=ROOT, capture_output=True,
                           text=True)
        assert r.returncode == 2 and msg in r.stderr, r.stderr


def test_peer_worker_without_crazyflow_names_the_fix():
    """This environment does not have Crazyflow (it pins another JAX); the worker says how to
    provide it, in one line, instead of a traceback."""
    try:
        import crazyflow  # noqa: F401, PLC0415  (an optional peer: is it installed?)
        pytest.skip("crazyflow is installed here")
    except ImportError:
        pass
    r = subprocess.run([sys.executable, "-m", "experiments.peer_crazyflow", "--batches", "4", "--steps", "2"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 1
    assert "--peer-python" in r.stderr and "Traceback" not in r.stderr


def test_the_peer_table_is_the_committed_run():
    """docs/guide/benchmark.md's Crazyflow table is rendered from docs/bench_peer_crazyflow.json,
    whose ratios are each round's two rates and whose peer ran without ftcjax's fusion flag."""
    with open(os.path.join(ROOT, "docs", "bench_peer_crazyflow.json")) as f:
        peer = json.load(f)["peer"]
    with open(os.path.join(ROOT, "docs", "guide", "benchmark.md")) as f:
        assert peer_crazyflow.table(peer) in f.read()
    for r in peer["rounds"]:
        assert abs(r["ratio"] - r["ftcjax_sample_steps_per_s"] / r["peer_world_steps_per_s"]) < 1e-9 * r["ratio"]
        assert r["peer"]["finite"] and r["peer"]["steps"] == r["steps"]
        assert ftcjax.devices.MULTI_OUTPUT_FUSION_FLAG not in r["peer"]["xla_flags"]
    for B, med in peer["ratio_median"].items():
        assert med == float(np.median([r["ratio"] for r in peer["rounds"] if str(r["B"]) == B]))
    with open(os.path.join(ROOT, "README.md")) as f:
        assert f"**{peer['ratio_median']['4096']:.2f}x** at B = 4096" in f.read()


def test_the_peer_runs_under_its_own_xla_defaults():
    """The peer's XLA_FLAGS drop the fusion flag that ``import ftcjax`` puts into this process's
    (it slowed Crazyflow's step 2.2-2.5x, experiments/peer_crazyflow.py), keep the user's other
    flags and set the device count once, whatever count was inherited."""
    assert peer_crazyflow.MULTI_OUTPUT_FUSION_FLAG == ftcjax.devices.MULTI_OUTPUT_FUSION_FLAG
    inherited = (f"--xla_force_host_platform_device_count=8 {ftcjax.devices.MULTI_OUTPUT_FUSION_FLAG} "
                 "--xla_cpu_collective_timeout_seconds=86400 --xla_dump_to=/tmp/d")
    got = peer_crazyflow.peer_xla_flags(inherited, 2).split()
    assert got == ["--xla_cpu_collective_timeout_seconds=86400", "--xla_dump_to=/tmp/d",
                   "--xla_force_host_platform_device_count=2"]
    assert peer_crazyflow.peer_xla_flags("", 1) == "--xla_force_host_platform_device_count=1"


def test_the_sweep_table_is_the_committed_run():
    """docs/guide/benchmark.md's sweep table is rendered from docs/bench_sweep.json, whose sweep
    timed every chunk's pieces and whose ratio is the two rates it names."""
    with open(os.path.join(ROOT, "docs", "bench_sweep.json")) as f:
        r = json.load(f)["sweep"]
    with open(os.path.join(ROOT, "docs", "guide", "benchmark.md")) as f:
        guide = f.read()
    assert bench_sweep.table(r) in guide
    rate = r["sample_steps_per_s"]
    assert abs(r["sweep_over_forward_same_family"] - rate["sweep"] / rate["forward (sweep scenarios)"]) < 1e-12
    assert set(r["sweep_pieces_s"]) == {"sample", "rollout", "to_host", "metrics"}
    # the pieces are timed inside the sweep's own rounds: together they cannot exceed its median much
    assert sum(r["sweep_pieces_s"].values()) <= 1.1 * r["seconds"]["sweep"]
