"""Dryden turbulence, the scenario sampler and the Monte Carlo sweep runner."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import welch

import ftcjax
from experiments import monte_carlo
from experiments.monte_carlo import faults_table
from ftcjax import metrics as M
from ftcjax import sweep
from ftcjax.sampling import PARAM_NAMES, ScenarioRanges, sample_scenarios
from ftcjax.turbulence import dryden_components, dryden_psd, low_altitude, turbulence_signal

SIG, L, V = jnp.asarray([1.2, 1.2, 0.8]), jnp.asarray([40.0, 40.0, 5.0]), 5.0
_trapezoid = getattr(np, "trapezoid", None) or np.trapz       # NumPy < 2 names it trapz


def band_integral(sigma, L, V, W, axis):
    """Closed-form integral of the Dryden PSD over [0, W]: u: (2/pi) atan(X); v, w:
    (2 atan(X) - X/(1+X^2))/pi, with X = L W / V (partial fractions)."""
    X = L * W / V
    return sigma ** 2 * (2 / np.pi * np.arctan(X) if axis == 0 else (2 * np.arctan(X) - X / (1 + X ** 2)) / np.pi)


def test_dryden_psd_integrates_to_sigma_squared():
    w = np.linspace(0, 2000.0, 2_000_001)
    for ax in range(3):
        psd = np.asarray(dryden_psd(jnp.asarray(w), SIG[ax], L[ax], V, ax))
        assert np.isclose(_trapezoid(psd, w), band_integral(float(SIG[ax]), float(L[ax]), V, 2000.0, ax), rtol=1e-4)
        assert np.isclose(band_integral(float(SIG[ax]), float(L[ax]), V, 1e9, ax), float(SIG[ax]) ** 2, rtol=1e-6)


def test_turbulence_ensemble_variance():
    """Across 4000 independent keys, Var s(t) at a fixed t equals the PSD's integral over the
    synthesised band. Monte Carlo error of a variance from 4000 Gaussian draws ~ sqrt(2/4000) = 2.2 %
    (plus the random-frequency quadrature, < 1 % at n = 64): tolerance 8 %."""
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    wmax = 20.0 * V / float(jnp.min(L))

    def one(k):
        a, f, p = dryden_components(k, SIG, L, V, n=64)
        return turbulence_signal(3.7, a, f, p)

    s = np.asarray(jax.jit(jax.vmap(one))(keys))
    for ax in range(3):
        want = band_integral(float(SIG[ax]), float(L[ax]), V, wmax, ax)
        assert np.isclose(s[:, ax].var(), want, rtol=0.08), (ax, s[:, ax].var(), want)


def test_turbulence_spectrum_welch():
    """One long realisation (n = 400 cosines, 4096 s at 8 Hz): Welch's PSD estimate, averaged over
    octave bands from 0.4 rad/s (each holding >= 8 of the synthesised lines), matches the Dryden
    PSD within 25 % (about 30 averaged Welch segments per estimate)."""
    a, f, p = dryden_components(jax.random.PRNGKey(0), SIG, L, V, n=400, omega_max=20.0)
    t = np.arange(0, 4096, 0.125)
    s = np.asarray(jax.jit(jax.vmap(lambda tt: turbulence_signal(tt, a, f, p)))(jnp.asarray(t)))
    for ax in (0, 2):
        fr, P = welch(s[:, ax], fs=8.0, nperseg=2048)
        w, P = 2 * np.pi * fr, P / (2 * np.pi)          # per Hz -> per rad/s
        want = np.asarray(dryden_psd(jnp.asarray(w), SIG[ax], L[ax], V, ax))
        for lo in (0.4, 0.8, 1.6, 3.2, 6.4):  # >= 8 synthesised lines per band (spacing 0.05)
            sel = (w >= lo) & (w < 2 * lo)
            assert np.isclose(P[sel].mean(), want[sel].mean(), rtol=0.25), (ax, lo, P[sel].mean(), want[sel].mean())


def test_low_altitude_model():
    sig, Ls = low_altitude(5.0, 7.7)   # 16.4 ft
    d = 0.177 + 0.000823 * (5 / 0.3048)
    assert np.isclose(float(sig[2]), 0.77) and np.isclose(float(sig[0]), 0.77 / d ** 0.4)
    assert np.isclose(float(Ls[2]), 5.0) and np.isclose(float(Ls[0]), 5.0 / d ** 1.2)


def test_sampler_reproducible_and_sliceable():
    a, Pa = sample_scenarios(7, 6)
    b, Pb = sample_scenarios(7, 2, start=3)
    np.testing.assert_array_equal(np.asarray(Pa[3:5]), np.asarray(Pb))
    np.testing.assert_array_equal(np.asarray(a.dist.turb_amp[3:5]), np.asarray(b.dist.turb_amp))
    c, Pc = sample_scenarios(8, 6)
    assert not np.allclose(np.asarray(Pa), np.asarray(Pc))
    assert Pa.shape == (6, len(PARAM_NAMES))
    r = ScenarioRanges.paper()
    i = PARAM_NAMES.index
    assert np.all((Pa[:, i("mass")] >= r.mass[0]) & (Pa[:, i("mass")] <= r.mass[1]))
    np.testing.assert_allclose(np.asarray(a.plant.m), 0.55 * np.asarray(Pa[:, i("mass")]), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(a.dist.wind_w), axis=-1), Pa[:, i("wind_speed")], rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(a.x0.quat), axis=-1), 1.0, rtol=1e-12)


def test_draws_of_any_size_in_a_bucket_are_one_program_and_the_same_samples():
    """Sample i depends only on (seed, base, ranges, i): draws of 3, 5 and 7 (one bucket,
    ``draw_size`` 8) hold bitwise the first samples of a draw of 16 on every leaf, and the three
    share one compiled sampling program (its cache grows by one entry at most, not three:
    none when an earlier test compiled that bucket)."""
    from ftcjax import sampling  # noqa: PLC0415
    assert [sampling.draw_size(n) for n in (1, 8, 9, 4096, 4097)] == [8, 8, 16, 4096, 8192]
    big = jax.tree_util.tree_leaves(sample_scenarios(11, 16))
    before = sampling._sample_jit._cache_size()
    for n in (3, 5, 7):
        leaves = jax.tree_util.tree_leaves(sample_scenarios(11, n))
        assert all(np.array_equal(np.asarray(x), np.asarray(y)[:n]) for x, y in zip(leaves, big, strict=True))
        assert all(np.shape(x)[:1] == (n,) for x in leaves)
    assert sampling._sample_jit._cache_size() - before <= 1


def test_sampler_none_is_the_base():
    """Collapsed ranges: the base plant, reference, coefficients and initial state exactly; the
    sampled disturbances (wind, CoM offset) are zero, as documented."""
    base = ftcjax.Scenario.case2()
    s, _ = sample_scenarios(0, 2, base, ScenarioRanges.none())
    s1 = ftcjax.index(s, 1)
    for part in ("plant", "ref", "coeffs", "x0"):
        for x, y in zip(
            jax.tree_util.tree_leaves(getattr(s1, part)), jax.tree_util.tree_leaves(getattr(base, part)), strict=True
        ):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-15)
    assert not np.any(np.asarray(s.dist.wind_w)) and not np.any(np.asarray(s.dist.P_C))
    assert s.dist.turb_amp.shape == (2, 0, 3)


def test_sampler_bad_inputs():
    with pytest.raises(ValueError, match="mass"):
        sample_scenarios(0, 2, ranges=dataclasses.replace(ScenarioRanges.paper(), mass=(1.2, 0.8)))
    with pytest.raises(ValueError, match="n must"):
        sample_scenarios(0, 0)
    with pytest.raises(ValueError, match="seed"):
        sample_scenarios(-1, 2)
    with pytest.raises(ValueError, match="att0"):
        sample_scenarios(0, 2, ranges=dataclasses.replace(ScenarioRanges.paper(), att0=(2.0, 0.1, 0.1)))


CFG = ftcjax.SimConfig(dt=1e-3, duration=1.0, log_every=50)


def test_sweep_independent_of_chunk_size():
    """Micro-batching makes each sample's arithmetic independent of its chunk: bitwise equal."""
    g = ftcjax.Gains.paper()
    a = sweep.run_sweep(CFG, g, 6, seed=2, chunk=6, micro_batch=3)
    b = sweep.run_sweep(CFG, g, 6, seed=2, chunk=3, micro_batch=3)
    for k in sweep.METRICS + ("diverged",):
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.err, b.err)


def test_resimulated_samples_are_the_scored_ones_bitwise():
    """resimulate with the sweep's micro-batch and chunk puts each sample at its sweep position
    modulo the micro-batch, so its trajectory's RMSE is bitwise the scored one: samples from two
    chunks, three of them colliding on one position (chunk 5, groups of 3), in a shuffled order."""
    g = ftcjax.Gains.paper()
    res = sweep.run_sweep(CFG, g, 7, seed=4, chunk=5, micro_batch=3)
    idx = [6, 1, 4, 3, 0]
    logs = sweep.resimulate(CFG, g, idx, seed=4, micro_batch=res.info["micro_batch"], chunk=res.info["chunk"],
                              n=res.info["n"])
    np.testing.assert_array_equal(np.asarray(ftcjax.metrics.rmse_norm(logs)), res.metrics["rmse"][idx])
    np.testing.assert_array_equal(np.asarray(ftcjax.metrics.error_norm(logs)).astype(np.float32), res.err[idx])


def test_sweep_runs_a_baseline():
    """run_sweep takes any registered controller with its own gains pytree (here SE(3)): finite
    metrics, float dtype recorded from the gains."""
    cfg = dataclasses.replace(CFG, controller="se3")
    r = sweep.run_sweep(cfg, ftcjax.SE3Gains.default(), 3, seed=2, chunk=3, micro_batch=3)
    assert r.info["controller"] == "se3" and r.info["dtype"] == "float64"
    assert np.all(np.isfinite(r.metrics["rmse"])) and not np.any(r.metrics["diverged"])


SHARD_SCRIPT = r"""
import json, jax, numpy as np, ftcjax
from ftcjax import sweep
cfg = ftcjax.SimConfig(dt=1e-3, duration=1.0, log_every=50)
r = sweep.run_sweep(cfg, ftcjax.Gains.paper(), 6, seed=2, chunk=6, micro_batch=2)
print(json.dumps({"devices": jax.device_count(), **{k: np.asarray(v).tolist() for k, v in r.metrics.items()}}))
"""


def test_sweep_same_on_two_devices():
    """1 vs 2 host devices: the same samples and metrics. Not bitwise: the partitioned program
    rounds differently and the observers' sign amplifies round-off to ~1e-5 m over 1 s
    (test_simulate); metrics agree to 1e-4 m / 1e-3 relative, the flags exactly."""
    from conftest import run_on_two_devices  # noqa: PLC0415  (SHARD_SCRIPT imports this module)
    two = run_on_two_devices(SHARD_SCRIPT)
    assert two["devices"] == 2
    one = sweep.run_sweep(CFG, ftcjax.Gains.paper(), 6, seed=2, chunk=6, micro_batch=2)
    for k in ("rmse", "max_error", "final_error", "sat_any_fraction"):
        np.testing.assert_allclose(two[k], one.metrics[k], rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(two["diverged"], one.metrics["diverged"])


def test_divergence_flagged_and_excluded():
    """Mass up to 2.6x: above 1.85x the motors cannot lift the vehicle, it falls past the 5 m
    divergence threshold, is flagged, counted as a failure and left out of the statistics."""
    cfg = ftcjax.SimConfig(dt=1e-3, duration=3.0, log_every=50, diverge_pos_error=5.0)
    r = dataclasses.replace(ScenarioRanges.none(), mass=(0.9, 2.6))
    res = sweep.run_sweep(cfg, ftcjax.Gains.paper(), 8, seed=0, ranges=r, chunk=8,
                          base=ftcjax.Scenario.case1().replace(ref=ftcjax.Reference.step((0.0, 0.0, -1.0))))
    mass = res.params[:, PARAM_NAMES.index("mass")]
    div = res.metrics["diverged"]
    assert div.any() and not div.all()
    assert np.all(div[mass > 2.0]) and not np.any(div[mass < 1.5])
    st = sweep.statistics(res)
    assert st["n_diverged"] == int(div.sum())
    assert st["success_rate"] <= 1 - div.mean() + 1e-12
    flat = [v for m in sweep.METRICS for v in st[m].values()]
    assert np.all(np.isfinite(flat))
    assert np.all(np.isfinite(res.err))
    assert set(res.worst(int(div.sum()))) == set(np.flatnonzero(div))


def test_sweep_bad_inputs():
    with pytest.raises(ValueError, match="chunk"):
        sweep.run_sweep(CFG, ftcjax.Gains.paper(), 4, chunk=0)
    with pytest.raises(ValueError, match="success_tol"):
        sweep.run_sweep(CFG, ftcjax.Gains.paper(), 4, success_tol=0.0)


def test_sweep_metrics_are_ftcjax_metrics():
    """The sweep's per-sample metrics are computed by ftcjax.metrics: equal on the same logs to the
    metrics functions called directly, and to plain numpy formulas (RMSE of the error norm, the
    any-channel saturation fraction)."""
    cfg = CFG                # the program of the other tests' 3-sample chunks (groups of 3)
    res = sweep.run_sweep(cfg, ftcjax.Gains.paper(), 3, seed=4, chunk=3, micro_batch=3)
    scs, _ = sample_scenarios(4, 3, ftcjax.Scenario.case2())
    log = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), scs, micro_batch=3)
    e = np.linalg.norm(np.asarray(log.pos_error), axis=-1)
    np.testing.assert_array_equal(res.metrics["rmse"], np.asarray(M.rmse_norm(log)))
    np.testing.assert_allclose(res.metrics["rmse"], np.sqrt(np.mean(e ** 2, -1)), rtol=1e-14)
    np.testing.assert_array_equal(res.metrics["max_error"], np.asarray(M.max_error(log)))
    np.testing.assert_array_equal(res.metrics["final_error"], np.asarray(M.final_error(log)))
    sat = np.mean(np.any(np.asarray(log.u_cmd) != np.asarray(log.u_sat), -1), -1)
    np.testing.assert_allclose(res.metrics["sat_any_fraction"], sat, rtol=0, atol=0)
    hover = np.asarray(scs.plant.hover_throttle)
    u = np.asarray(log.u_sat) - np.stack([hover, 0 * hover, 0 * hover, 0 * hover], -1)[:, None, :]
    np.testing.assert_allclose(res.metrics["effort"], np.mean(np.sum(u * u, -1), -1), rtol=1e-12)


MC = ["--controllers", "proposed", "--samples", "5", "--chunk", "2", "--duration", "0.5", "--dt", "2.5e-3",
      "--log-every", "10", "--keep-worst", "0", "--no-turbulence"]


def _mc(args, env=None, **kw):
    env = dict(os.environ if env is None else env, XLA_FLAGS="--xla_force_host_platform_device_count=1",
               JAX_ENABLE_X64="1")
    return subprocess.Popen([sys.executable, "-m", "experiments.monte_carlo", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_sweep_survives_sigkill_and_resumes(tmp_path):
    """A sweep killed with SIGKILL after two of its three chunks (the third, of another size,
    compiles anew: the kill lands there), resumed with --resume: the per-sample results equal an
    uninterrupted run's bitwise (same device count, same chunks), and the finished chunks were
    reused, not recomputed. The killed sweep and its resume compile into a cache of their own, so
    that the kill finds the third chunk compiling; the uninterrupted run is the same command run
    in this process (one device too), on the suite's cache, so the comparison also holds across
    processes."""
    full, cut = tmp_path / "full", tmp_path / "cut"
    own = dict(env=dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache")))
    b = _mc(MC + ["--out", str(cut)], **own)
    chunks = cut / "chunks" / "proposed"
    t0 = time.time()
    while not (chunks.is_dir() and len([f for f in os.listdir(chunks) if f.endswith(".npz") and f[0] != "."]) >= 2):
        assert b.poll() is None and time.time() - t0 < 240, b.communicate()
        time.sleep(0.02)
    b.send_signal(signal.SIGKILL)
    b.wait()
    assert not (cut / "summary.json").exists()
    c = _mc(["--resume", str(cut)], **own)
    out, err = c.communicate(timeout=300)
    assert c.returncode == 0, err[-2000:]
    assert len(jax.devices()) == 1
    assert monte_carlo.main(MC + ["--out", str(full)]) == 0
    s = json.loads((cut / "summary.json").read_text())
    assert s["complete"] and s["controllers"]["proposed"]["resumed_chunks"] == 2
    sizes = ftcjax.simulate.MICRO_BATCH_SIZES + ftcjax.simulate.SMALL_MICRO_BATCH_SIZES
    assert s["controllers"]["proposed"]["micro_batch"] in sizes                             # "auto", resolved
    fa, fc = np.load(full / "samples.npz"), np.load(cut / "samples.npz")
    for k in fa.files:
        np.testing.assert_array_equal(fa[k], fc[k])


def test_interrupted_sweep_writes_a_partial_summary(tmp_path, monkeypatch):
    """Ctrl-C during the second controller: summary.json is still written, marked incomplete, with
    the first controller's statistics; the exit code is 130. An input file that is not there is
    refused before any computation; so is an output folder where summary.json is a folder."""
    calls = []
    real = sweep.run_sweep

    def run(*a, **kw):
        calls.append(a[0].controller)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(sweep, "run_sweep", run)
    args = MC[:1] + ["proposed,se3"] + MC[2:]
    assert monte_carlo.main(args + ["--out", str(tmp_path)]) == 130
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["complete"] is False and "proposed" in s["controllers"] and "se3" not in s["controllers"]
    with pytest.raises(SystemExit):
        monte_carlo.main(args + ["--out", str(tmp_path / "b"), "--gains", str(tmp_path / "missing.json")])
    (tmp_path / "c" / "summary.json").mkdir(parents=True)
    with pytest.raises(SystemExit):
        monte_carlo.main(args + ["--out", str(tmp_path / "c")])


def test_sweep_refuses_chunks_of_another_sweep(tmp_path):
    cfg = dataclasses.replace(CFG, duration=0.2)   # the corrupt-chunk test's program (chunks of 2, groups of 2)
    sweep.run_sweep(cfg, ftcjax.Gains.paper(), 2, seed=1, chunk=2, micro_batch=2, out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="already holds"):
        sweep.run_sweep(cfg, ftcjax.Gains.paper(), 2, seed=1, chunk=2, micro_batch=2, out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="other settings"):
        sweep.run_sweep(cfg, ftcjax.Gains.paper(), 2, seed=9, chunk=2, micro_batch=2, out_dir=str(tmp_path),
                        resume=True)


def test_fault_statistics_split_and_the_readme_table():
    """fault_statistics splits success and RMSE by the sampled fault (counted by hand on a
    synthetic result), and the user guide's sensing-and-faults table (docs/guide/sweeps.md) is the committed summary."""
    n = 6
    P = np.zeros((n, len(PARAM_NAMES)))
    P[:, PARAM_NAMES.index("fault_motor")] = [-1, -1, 0, 2, 3, -1]
    P[:, PARAM_NAMES.index("fault_eff")] = [1.0, 1.0, 0.6, 0.9, 0.5, 1.0]
    div = np.array([False, False, False, False, True, False])
    rmse = np.array([0.1, 0.2, 0.3, 0.4, 9.0, 0.3])
    res = sweep.SweepResult(metrics={"rmse": rmse, "diverged": div}, params=P, t=np.zeros(2), err=np.zeros((n, 2)),
                            success=np.array([True, True, False, True, False, False]), info={})
    f = sweep.fault_statistics(res)
    h, b = f["healthy"], f["faulted_below"]
    assert (h["n"], h["n_diverged"], b["n"], b["n_diverged"], b["success_rate"]) == (3, 0, 2, 1, 0.0)
    np.testing.assert_allclose([h["success_rate"], h["rmse_mean"], b["rmse_mean"]], [2 / 3, 0.2, 0.3], rtol=1e-12)
    P[:, PARAM_NAMES.index("fault_motor")] = -1
    assert sweep.fault_statistics(res) is None
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "docs", "mc_sensing_faults", "summary.json")) as fh:
        summary = json.load(fh)
    with open(os.path.join(root, "docs", "guide", "sweeps.md")) as fh:
        assert faults_table(summary) in fh.read()


# --- one writer per folder, no silent overwrite, SIGTERM ---------------------------------------

def test_a_second_writer_and_a_fresh_sweep_over_another_are_refused(tmp_path, capsys):
    """A folder whose lock another process holds is refused in one line naming the holder; a
    lock file left by a dead process is taken over; a fresh sweep into a folder holding another
    sweep is refused before anything is written (settings.json byte for byte unchanged) unless
    --overwrite, which replaces it."""

    held = tmp_path / "held"
    held.mkdir()
    from conftest import lock_held_by_another_process  # noqa: PLC0415  (SHARD_SCRIPT imports this module)
    with lock_held_by_another_process(held):
        with pytest.raises(SystemExit):
            monte_carlo.main(MC + ["--out", str(held)])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert "another sweep is writing there (pid 4242 on testhost)" in err, err
        assert not (held / "settings.json").exists()
    # the holder died: its lock file remains, the lock does not
    assert monte_carlo.main(MC + ["--out", str(held)]) == 0
    assert "stale lock (pid 4242 on testhost" in capsys.readouterr().err
    before = (held / "settings.json").read_bytes()
    with pytest.raises(SystemExit):
        monte_carlo.main(MC[:-1] + ["--seed", "1", "--out", str(held)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "holds another run" in err and "--overwrite" in err, err
    assert (held / "settings.json").read_bytes() == before
    assert monte_carlo.main(MC + ["--seed", "1", "--overwrite", "--out", str(held)]) == 0
    assert json.loads((held / "settings.json").read_text())["settings"]["seed"] == 1


def test_sigterm_writes_a_partial_summary_and_resumes(tmp_path):
    """SIGTERM after the first finished chunk: exit status 143, summary.json marked incomplete,
    and --resume finishes the sweep with the finished chunks reused."""
    cut = tmp_path / "cut"
    b = _mc(MC + ["--out", str(cut)])
    chunks = cut / "chunks" / "proposed"
    t0 = time.time()
    while not (chunks.is_dir() and any(f.endswith(".npz") and f[0] != "." for f in os.listdir(chunks))):
        assert b.poll() is None and time.time() - t0 < 240, b.communicate()
        time.sleep(0.02)
    b.send_signal(signal.SIGTERM)
    out, err = b.communicate(timeout=120)
    assert b.returncode == 143, err[-2000:]
    assert "terminated (SIGTERM)" in err
    s = json.loads((cut / "summary.json").read_text())
    assert s["complete"] is False
    c = _mc(["--resume", str(cut)])
    out, err = c.communicate(timeout=300)
    assert c.returncode == 0, err[-2000:]
    s = json.loads((cut / "summary.json").read_text())
    assert s["complete"] and s["controllers"]["proposed"]["resumed_chunks"] >= 1


def test_corrupt_chunks_are_recomputed_on_resume(tmp_path, capsys):
    """A truncated chunk and one with a flipped byte (bad CRC) are each named in a one-line
    warning and recomputed on resume; the result equals the uninterrupted sweep's bitwise."""
    cfg = dataclasses.replace(CFG, duration=0.2)
    g = ftcjax.Gains.paper()
    full = sweep.run_sweep(cfg, g, 6, seed=1, chunk=2, micro_batch=2, out_dir=str(tmp_path))
    names = sorted(f for f in os.listdir(tmp_path) if f.endswith(".npz"))
    a, b = tmp_path / names[0], tmp_path / names[1]
    a.write_bytes(a.read_bytes()[:200])                               # truncated
    raw = bytearray(b.read_bytes())
    i = raw.find(b"rmse.npy") + 200                                    # inside the rmse array's data
    raw[i] ^= 0xFF
    b.write_bytes(bytes(raw))
    again = sweep.run_sweep(cfg, g, 6, seed=1, chunk=2, micro_batch=2, out_dir=str(tmp_path), resume=True)
    err = capsys.readouterr().err
    assert f"chunk {a} is unreadable" in err and f"chunk {b} is unreadable" in err, err
    assert again.info["resumed_chunks"] == 1
    for k in sweep.METRICS + ("diverged",):
        np.testing.assert_array_equal(full.metrics[k], again.metrics[k])


def test_a_full_disk_is_one_line_and_leaves_no_temporary(tmp_path, full_disk, capsys):
    """The disk fills while a chunk is written: the command ends with one line naming the file
    and the cause (exit status non-zero, no traceback), and no temporary file is left behind."""

    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        monte_carlo.main(MC + ["--out", str(out)])
    full_disk.undo()
    msg = str(e.value.code)
    assert msg.startswith("experiments.monte_carlo: error: ") and "No space left on device" in msg, msg
    assert ".tmp.npz" in msg and "\n" not in msg
    left = [os.path.join(d, f) for d, _, fs in os.walk(out) for f in fs if "tmp" in f]
    assert not left, left


def test_a_sweep_spec_is_the_loose_arguments():
    """SweepSpec is the one description: run_sweep given a spec equals run_sweep given the same
    settings as arguments, bitwise; the result carries the resolved spec, and resimulate with it
    reproduces the scored RMSE exactly."""
    g = ftcjax.Gains.paper()
    cfg = dataclasses.replace(CFG, duration=0.2)
    spec = sweep.SweepSpec(n=5, seed=6, chunk=3, micro_batch=2)
    a = sweep.run_sweep(cfg, g, spec)
    b = sweep.run_sweep(cfg, g, 5, seed=6, chunk=3, micro_batch=2)
    for k in sweep.METRICS + ("diverged",):
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])
    assert a.spec.micro_batch == 2 and a.spec.base is not None and a.spec.ranges is not None
    logs = sweep.resimulate(cfg, g, [4, 0], sweep=a.spec)
    np.testing.assert_array_equal(np.asarray(ftcjax.metrics.rmse_norm(logs)), a.metrics["rmse"][[4, 0]])
    with pytest.raises(ValueError, match="chunk must be an int >= 1"):
        sweep.run_sweep(cfg, g, sweep.SweepSpec(n=2, chunk=0))
