"""Metrics on a synthetic Log whose values are known in closed form."""
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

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


def _flight(err, quat, omega):
    n = len(err)
    z3 = jnp.zeros((n, 3))
    st = PlantState(pos_w=jnp.asarray(err), vel_w=z3, quat=jnp.asarray(quat), omega_b=jnp.asarray(omega),
                    u_a=jnp.zeros((n, 4)))
    return Log(t=jnp.linspace(0.0, 1.0, n), state=st, ref_pos=z3, ref_vel=z3, u_cmd=jnp.zeros((n, 4)),
               u_sat=jnp.zeros((n, 4)), ctrl={}, diverged=jnp.asarray(False), diverged_t=jnp.zeros(n, bool))


def test_near_crash_against_a_direct_computation_zero_below_and_smooth_at_its_thresholds():
    """near_crash against NumPy from the definition (tilt by arccos of the body z axis, norms by
    sqrt: an independent route to the same numbers); exactly 0 for a flight that stays below every
    threshold; bounded by 3; finite gradients at zero error and exactly at each threshold, where
    the bounded excess r^2 / (1 + r^2) has zero slope. Tolerance 1e-12: float64 round-off of a few
    dozen operations."""
    rng = np.random.default_rng(3)
    n = 40
    err = rng.normal(0, 2.0, (n, 3))
    rot = Rotation.from_rotvec(rng.normal(0, 0.8, (n, 3)))
    quat = np.roll(rot.as_quat(), 1, axis=-1)                     # scipy (x, y, z, w) -> (w, x, y, z)
    omega = rng.normal(0, 8.0, (n, 3))
    got = float(metrics.near_crash(_flight(err, quat, omega), error=2.0, tilt_deg=40.0, rate=10.0, sharpness=5.0))
    tilt = np.degrees(np.arccos(np.clip(rot.as_matrix()[:, 2, 2], -1, 1)))   # body z against earth z

    def b(x):
        r = np.maximum(x - 1, 0)
        return r ** 2 / (1 + r ** 2)
    d = (b(np.linalg.norm(err, axis=1) ** 2 / 4.0) + b((1 - np.cos(np.radians(tilt))) / (1 - np.cos(np.radians(40))))
         + b(np.linalg.norm(omega, axis=1) ** 2 / 100.0))
    want = np.log(np.mean(np.exp(5.0 * d))) / 5.0
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert d.mean() <= got <= d.max() <= 3.0
    calm = _flight(0.1 * err / np.abs(err).max(), np.tile([1.0, 0, 0, 0], (n, 1)), 0.01 * omega)
    assert float(metrics.near_crash(calm)) == 0.0
    # gradients: at zero error, and exactly at each threshold
    grad = jax.grad(lambda p, q, w: metrics.near_crash(_flight(p, q, w)), argnums=(0, 1, 2))
    level = np.tile([1.0, 0, 0, 0], (n, 1))
    g = grad(jnp.zeros((n, 3)), jnp.asarray(level), jnp.zeros((n, 3)))
    assert all(np.all(np.asarray(x) == 0) for x in g)
    c = np.cos(np.radians(30.0))                                    # a 60-degree tilt about x
    g = grad(jnp.tile(jnp.asarray([2.0, 0, 0]), (n, 1)), jnp.tile(jnp.asarray([c, np.sqrt(1 - c * c), 0, 0]), (n, 1)),
             jnp.tile(jnp.asarray([0, 10.0, 0]), (n, 1)))
    assert all(np.all(np.isfinite(np.asarray(x))) and np.all(np.abs(np.asarray(x)) < 1e-12) for x in g)


def test_thrust_headroom_closed_form():
    """thrust_headroom on a thrust ramp: with u in [0.1, 2] and start 0.9, s = 1.81; rows at
    u = 2 (the limit) count 1, at 1.905 count 0.25, below s count 0: the time mean is
    (1 + 0.25) / 5 for the five rows below, exactly (1e-12: round-off)."""
    t = np.linspace(0, 4, 5)
    u = np.zeros((5, 4))
    u[:, 0] = [1.0, 1.8, 1.905, 2.0, 0.5]
    log = _log(np.zeros((5, 3)), u, u, t)
    got = float(metrics.thrust_headroom(log, [0.1, -1, -1, -1], [2.0, 1, 1, 1], 0.9))
    np.testing.assert_allclose(got, 1.25 / 5, rtol=1e-12)
    assert float(metrics.thrust_headroom(log, [0.1, -1, -1, -1], [2.0, 1, 1, 1], 0.99)) < got
