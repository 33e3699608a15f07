"""Metrics on a synthetic Log whose values are known in closed form."""
import jax.numpy as jnp
import numpy as np

from ftcjax import metrics
from ftcjax.types import Log, PlantState


def _log(err, u_cmd, u_sat, t):
    sh = np.shape(t)
    z3 = jnp.zeros(sh + (3,))
    st = PlantState(pos_w=jnp.asarray(err), vel_w=z3, quat=jnp.zeros(sh + (4,)), omega_b=z3,
                    u_a=jnp.zeros(sh + (4,)))
    return Log(t=jnp.asarray(t), state=st, ref_pos=z3, ref_vel=z3, u_cmd=jnp.asarray(u_cmd),
               u_sat=jnp.asarray(u_sat), ctrl={}, diverged=jnp.asarray(False), diverged_t=jnp.zeros(sh, bool))


def test_metrics_closed_forms():
    t = np.linspace(0, 10, 11)
    err = np.zeros((11, 3))
    err[:, 0] = 1.0                      # constant 1 m in x
    err[:4, 1] = 2.0                     # 2 m in y until t = 3 s
    u = np.ones((11, 4))
    us = u.copy()
    us[:3, 0] = 0.5                      # u_t saturated at t = 0, 1, 2
    us[5, 2] = 0.9                       # one saturated row of u_theta
    log = _log(err, u, us, t)
    np.testing.assert_allclose(metrics.position_rmse(log), [1.0, np.sqrt(16 / 11), 0.0])
    np.testing.assert_allclose(metrics.rmse_norm(log), np.sqrt((11 + 16) / 11))
    np.testing.assert_allclose(metrics.max_abs_error(log), [1.0, 2.0, 0.0])
    np.testing.assert_allclose(metrics.final_abs_error(log), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(metrics.steady_abs_error(log, 5.0), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(metrics.sat_fraction(log), [3 / 11, 0.0, 1 / 11, 0.0])
    assert float(metrics.desaturation_time(log)) == 3.0
    assert float(metrics.desaturation_time(log, 3)) == 0.0
    assert float(metrics.settling_time(log, tol=1.5)) == 4.0
    assert float(metrics.settling_time(log, tol=0.5)) == 10.0      # never settles: final time
    # batched Logs: the same numbers per sample
    b = _log(np.stack([err, 2 * err]), np.stack([u, u]), np.stack([us, us]), np.stack([t, t]))
    np.testing.assert_allclose(metrics.max_abs_error(b)[1], [2.0, 4.0, 0.0])
    np.testing.assert_allclose(metrics.desaturation_time(b), [3.0, 3.0])


def test_steady_error_std_is_numpys_over_the_window():
    """The fluctuation of |e| over the last 5 s equals NumPy's population std of the same rows
    (t >= 5 s on a 1 s grid: 6 rows); a constant error has none. Float round-off: 1e-12."""
    t = np.linspace(0, 10, 11)
    rng = np.random.default_rng(0)
    err = rng.normal(size=(11, 3))
    err[:, 2] = -0.3
    log = _log(err, np.ones((11, 4)), np.ones((11, 4)), t)
    want = np.abs(err[5:]).std(axis=0)
    np.testing.assert_allclose(metrics.steady_abs_error_std(log, 5.0), want, rtol=1e-12, atol=1e-15)
    assert float(metrics.steady_abs_error_std(log, 5.0)[2]) < 1e-15
    b = _log(np.stack([err, 2 * err]), np.ones((2, 11, 4)), np.ones((2, 11, 4)), np.stack([t, t]))
    np.testing.assert_allclose(metrics.steady_abs_error_std(b, 5.0)[1], 2 * want, rtol=1e-12)
