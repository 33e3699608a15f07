"""The JAX closed loop against the independent NumPy implementation (experiments/reference_numpy)."""
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from experiments.reference_numpy import NumpyClosedLoop, x0_from_ftcjax

DT, T = 1e-3, 2.0


def _pair(case, variant, sign_eps, duration=T):
    sc = getattr(ftcjax.Scenario, case)()
    scs = ftcjax.stack([sc, sc.replace(x0=sc.x0.replace(pos_w=jnp.asarray([0.3, -0.2, 0.1])))])
    cfg = ftcjax.SimConfig(dt=DT, duration=duration, log_every=10,
                           controller=ftcjax.paper_controller(variant, sign_eps=sign_eps))
    lj = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), scs)
    ln = NumpyClosedLoop.from_ftcjax(scs, ftcjax.Gains.paper(), variant, sign_eps=sign_eps).run(
        x0_from_ftcjax(scs), DT, cfg.n_steps, 10)
    return lj, ln


@pytest.mark.parametrize("variant", ["proposed", "bs", "no_do", "no_aux"])
def test_same_trajectory_as_numpy_over_2s(variant):
    # Case 2 (wind, drag, CoM, motor lag, RK4), the full paper loop. With the observers' sign
    # replaced by its smooth surrogate (width 1e-2) the loop has no discontinuity, and the two
    # implementations agree to round-off (measured <= 5e-15 m over 2 s, float64): 1e-6 m required.
    lj, ln = _pair("case2", variant, 1e-2)
    np.testing.assert_allclose(ln["pos"], lj.state.pos_w, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ln["u_cmd"], lj.u_cmd, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ln["t"], lj.t[0], atol=1e-12)


def test_exact_sign_agrees_until_chatter():
    # With the exact (discontinuous) sign the two agree to round-off while the observer errors are
    # large (first 0.5 s of Case 1: measured 8e-10 m); once the observers slide, a sign decided by
    # round-off is amplified (documented in docs/guide/reliability.md, Numerics), so the check stops there.
    lj, ln = _pair("case1", "proposed", 0.0, duration=0.5)
    np.testing.assert_allclose(ln["pos"], lj.state.pos_w, rtol=0, atol=1e-6)
    # without observers the exact loop stays together over the full 2 s of Case 2 (measured 7e-15)
    lj, ln = _pair("case2", "no_do", 0.0)
    np.testing.assert_allclose(ln["pos"], lj.state.pos_w, rtol=0, atol=1e-6)
