"""Tune the SE(3) baseline on a waypoint flight with sensor noise, with optax's Lion (not Adam).

    python -m examples.tune_se3_waypoints                    # 32 samples, 30 steps, 12 s flights
"""
import argparse

import jax
import numpy as np
import optax

import ftcjax
import tuning
from ftcjax.sampling import ScenarioRanges, sample_scenarios


def held_out(gains, batch, T):
    """Mean RMSE (m) of the flights that did not crash, and the crashed count, on the exact controller."""
    log = ftcjax.rollout_batch(ftcjax.SimConfig(dt=1e-3, duration=T, log_every=20, controller="se3"), gains, batch)
    crashed, rmse = np.asarray(log.diverged), np.asarray(ftcjax.metrics.rmse_norm(log))
    return (float(rmse[~crashed].mean()) if (~crashed).any() else float("nan")), int(crashed.sum())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, default=32, help="training and held-out flights (default 32)")
    p.add_argument("--steps", type=int, default=30, help="tuning steps (default 30)")
    p.add_argument("--duration", type=float, default=12.0, help="flight time, s (default 12)")
    p.add_argument("--dt", type=float, default=2e-3, help="training step, s (default 2e-3)")
    args = p.parse_args(argv)
    ftcjax.compile_cache.enable()          # compiled programs kept for the next run (FTCJAX_NO_CACHE=1: off)
    T = args.duration
    ref = ftcjax.Reference.waypoints([0.0, T / 3, 2 * T / 3, T], [[0, 0, 0], [3, 2, -2], [5, -1, -3], [2, 0, -1]])
    base = ftcjax.Scenario.case2().replace(ref=ref)
    ranges = ScenarioRanges.sensing(noise=1.0)                 # noise, biases on every measured signal
    train, _ = sample_scenarios(0, args.samples, base, ranges)
    test, _ = sample_scenarios(1, args.samples, base, ranges)
    tuner = tuning.Tuner(controller="se3", sim=ftcjax.SimConfig(dt=args.dt, duration=T, log_every=20),
                         objective=tuning.Objective(w_sat=0.01), optimizer=optax.lion(0.01), constraint=None)
    gains0 = ftcjax.get_controller("se3").default_gains()
    state = tuning.init(tuner, gains0, train)
    for i in range(args.steps):
        state, info = tuning.step(state, train)
        print(f"step {i + 1}: loss {float(info.loss):.4f} -> {float(info.new_loss):.4f}, "
              f"crashed {int(info.n_diverged)}, rejected {bool(info.rejected)}", flush=True)
    gains = tuning.gains_of(state)
    (r0, c0), (r1, c1) = held_out(gains0, test, T), held_out(gains, test, T)
    print(f"held-out mean RMSE {r0:.4f} m -> {r1:.4f} m, crashed {c0} -> {c1} of {args.samples}")
    return gains, (r0, c0), (r1, c1)


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
