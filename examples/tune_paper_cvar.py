"""Tune the paper's law for its tail (CVaR_0.9) inside the stability conditions over the whole
thrust envelope (Eq. 52 and 62 at every thrust the inputs allow), with the pieces of ``tuning``.

    python -m examples.tune_paper_cvar                        # 32 samples, 30 steps, Case 2
"""
import argparse

import jax
import optax

import ftcjax
import tuning
from ftcjax.sampling import sample_scenarios


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, default=32, help="training flights (default 32)")
    p.add_argument("--steps", type=int, default=30, help="tuning steps (default 30)")
    p.add_argument("--duration", type=float, default=20.0, help="flight time, s (default 20)")
    p.add_argument("--dt", type=float, default=2e-3, help="training step, s (default 2e-3)")
    args = p.parse_args(argv)
    ftcjax.compile_cache.enable()          # compiled programs kept for the next run (FTCJAX_NO_CACHE=1: off)
    train, _ = sample_scenarios(0, args.samples, ftcjax.Scenario.case2())
    sim = tuning.TRAIN_SIM.replace(dt=args.dt, duration=args.duration)   # smooth training surrogates
    tuner = tuning.Tuner(controller="proposed", sim=sim, objective=tuning.Objective(cvar=0.9),
                         optimizer=optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.05)),
                         constraint=tuning.Constraint(bounds="full_envelope", floor=0.01))
    # The paper's gains fail the full envelope: init restores them onto the feasible set first.
    state = tuning.init(tuner, ftcjax.Gains.paper(), train)
    print(f"restored start: smallest margin {float(state.smallest):+.4f}, CVaR0.9 loss {float(state.loss):.4f}")
    for i in range(args.steps):
        state, info = tuning.step(state, train)
        print(f"step {i + 1}: CVaR0.9 loss {float(info.loss):.4f} -> {float(info.new_loss):.4f}, "
              f"smallest margin {float(info.smallest):+.4f}", flush=True)
    gains = tuning.gains_of(state)
    m = ftcjax.stability.margins(gains)                      # every condition over the full envelope
    print(", ".join(f"{k} {float(m[k]):+.4f}" for k in ("inner_smallest", "outer_smallest", "smallest")))
    return gains, m


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
