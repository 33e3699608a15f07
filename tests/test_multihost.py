"""Two processes on this machine (jax.distributed, coordinator on 127.0.0.1, one CPU device
each) run a small Monte Carlo sweep together with the README's command; their per-sample metrics
equal a one-process run of the same samples within the tolerance stated for different device
counts (1e-4 m: the partitioned program rounds differently and the observers' sign amplifies
round-off)."""

import os
import socket
import subprocess
import sys

import jax
import numpy as np

import ftcjax
from ftcjax import devices, sweep
from ftcjax.sampling import ScenarioRanges

ARGS = ["--controllers", "proposed", "--samples", "4", "--chunk", "4", "--duration", "0.5", "--dt", "2.5e-3",
        "--log-every", "10", "--keep-worst", "0", "--no-turbulence", "--seed", "3"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one(tmp_path):
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu",
               JAX_ENABLE_X64="1")
    procs = [subprocess.Popen([sys.executable, "-m", "experiments.monte_carlo", *ARGS, "--out", str(tmp_path),
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:
        outs = [p.communicate(timeout=400) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert all(p.returncode == 0 for p in procs), [o[1][-1500:] for o in outs]
    two = np.load(tmp_path / "samples.npz")
    cfg = ftcjax.SimConfig(dt=2.5e-3, duration=0.5, log_every=10, controller="proposed")
    one = sweep.run_sweep(cfg, ftcjax.Gains.paper(), 4, seed=3, base=ftcjax.Scenario.case2(),
                          ranges=ScenarioRanges(n_turb=0), chunk=4)
    for k in ("rmse", "max_error", "final_error"):
        np.testing.assert_allclose(two[f"proposed_{k}"], one.metrics[k], rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(two["proposed_diverged"], one.metrics["diverged"])


def test_collective_flags_only_for_a_jaxlib_that_knows_them(monkeypatch):
    """XLA aborts at start-up on a flag it does not know: the collective timeout flags (jaxlib
    >= 0.8.2) are added for a new jaxlib and not for an old one; a user's own setting is kept.
    Once the backend has started, XLA_FLAGS is left as it is: the compile cache hashes it into
    every key, so a change would only make the process's later programs miss the cache."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    jax.devices()                                     # the backend has started
    assert devices._backend_started()
    devices.patient_cpu_collectives()
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    monkeypatch.setattr(devices, "_backend_started", lambda: False)   # as before JAX's start
    monkeypatch.setattr(devices, "_jaxlib_version", lambda: (0, 8, 1))
    devices.patient_cpu_collectives()
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    monkeypatch.setattr(devices, "_jaxlib_version", lambda: (0, 10, 2))
    devices.patient_cpu_collectives()
    assert all(f in os.environ["XLA_FLAGS"] for f in devices.CPU_COLLECTIVE_FLAGS)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_collective_timeout_seconds=5")
    devices.patient_cpu_collectives()
    assert "--xla_cpu_collective_timeout_seconds=5" in os.environ["XLA_FLAGS"]
    assert os.environ["XLA_FLAGS"].count("xla_cpu_collective_timeout_seconds") == 1
    assert devices._jaxlib_version() >= (0, 6, 1)          # the installed one, read without starting JAX
