"""The true plant against independent references: solve_ivp, closed forms, geometry."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import ftcjax
from ftcjax import quaternion as Q
from ftcjax.integrators import INTEGRATORS
from ftcjax.model import A_a, channels_to_motors, motors_to_channels, plant_derivative, saturate
from ftcjax.params import DisturbanceParams, PlantParams
from ftcjax.simulate import integrate
from ftcjax.types import PlantState


def _flat(x: PlantState):
    return np.concatenate([np.asarray(x.pos_w), np.asarray(x.vel_w), np.asarray(x.quat),
                           np.asarray(x.omega_b), np.asarray(x.u_a)])


def _unflat(y):
    y = jnp.asarray(y)
    return PlantState(pos_w=y[0:3], vel_w=y[3:6], quat=y[6:10], omega_b=y[10:13], u_a=y[13:17])


def test_allocation_matrix_geometry():
    A = np.asarray(A_a())
    np.testing.assert_array_equal(A @ A.T, 4 * np.eye(4))
    u = jnp.asarray([1.2, 0.1, -0.2, 0.05])
    np.testing.assert_allclose(motors_to_channels(channels_to_motors(u)), u, atol=1e-15)
    # Independent derivation: rotors at (x_i, y_i) in FRD (1 FR, 2 FL, 3 RL, 4 RR), thrust along
    # -z_b; the moment r x F = (-y T, x T, 0) must match A_p A_a's signs (docs/readings.md, Frames).
    pos = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], float)  # (x, y) signs
    for i in range(4):
        Tm = np.zeros(4)
        Tm[i] = 1.0
        roll, pitch = (A @ Tm)[1], (A @ Tm)[2]
        m = np.cross([pos[i, 0], pos[i, 1], 0.0], [0, 0, -1.0])
        assert np.sign(roll) == np.sign(m[0]) and np.sign(pitch) == np.sign(m[1])


def test_saturation_eq10():
    lo, hi = jnp.asarray([0.1, -1, -1, -1.0]), jnp.asarray([2.0, 1, 1, 1])
    np.testing.assert_array_equal(saturate(jnp.asarray([3.0, -2, 0.5, 1.5]), lo, hi), [2.0, -1, 0.5, 1])


def _constant_input_problem():
    plant = PlantParams.paper()
    dist = DisturbanceParams.paper().replace(t_wind=jnp.asarray(100.0))   # drag on, no wind
    q0 = Q.from_euler(jnp.asarray([0.1, -0.05, 0.3]))
    x0 = PlantState(pos_w=jnp.asarray([0.0, 0.0, -1.0]), vel_w=jnp.asarray([1.0, -0.5, 0.2]), quat=q0,
                    omega_b=jnp.asarray([0.2, -0.1, 0.3]), u_a=jnp.full(4, 0.25))
    u = jnp.asarray([1.1, 0.002, -0.001, 0.003])
    f = jax.jit(lambda t, x: plant_derivative(t, x, u, plant, dist))
    return f, x0


def _reference_solution(f, x0, T, rtol, atol):
    """solve_ivp (DOP853) of the same plant, the state at T as a flat vector."""
    return solve_ivp(lambda t, y: _flat(f(t, _unflat(y))), (0, T), _flat(x0), method="DOP853",
                     rtol=rtol, atol=atol).y[:, -1]


def _fixed_step(f, x0, T, dt, method):
    """ftcjax.integrate stepped from 0 to T, the final state as a flat vector."""
    step = jax.jit(lambda x, t: integrate(f, t, x, dt, method))
    x = x0
    for k in range(int(round(T / dt))):
        x = step(x, k * dt)
    return _flat(x)


def test_open_loop_matches_solve_ivp():
    f, x0 = _constant_input_problem()
    T, dt = 5.0, 1e-3
    ref = _reference_solution(f, x0, T, 1e-10, 1e-12)
    x = _fixed_step(f, x0, T, dt, "rk4")
    # RK4's global error at dt = 1 ms is ~C dt^4 ~ 1e-10 here; the solve_ivp reference is
    # accurate to ~1e-9 (rtol 1e-10 over states of size ~10), so 1e-6 is the required bound.
    err = np.abs(x - ref)
    err[6:10] = np.minimum(err[6:10], np.abs(x[6:10] + ref[6:10]))
    assert err.max() < 1e-6, err.max()


@pytest.mark.parametrize("name,T,dts", [("rk4", 1.0, (0.02, 0.01, 0.005)), ("heun", 1.0, (0.01, 0.005, 0.0025)),
                                         ("euler", 0.5, (0.002, 0.001))])
def test_each_integrator_has_its_declared_order(name, T, dts):
    """Halving dt divides each integrator's global error by 2^order, the order its object declares
    (``Integrator.order``), against solve_ivp at 1e-13; +-0.4 allows the next-order terms at
    these steps. Its stage times are the distinct times it evaluates f at."""
    integ = INTEGRATORS[name]
    f, x0 = _constant_input_problem()
    ref = _reference_solution(f, x0, T, 1e-13, 1e-14)
    errs = [np.abs(_fixed_step(f, x0, T, dt, integ) - ref).max() for dt in dts]
    orders = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert np.all(np.abs(orders - integ.order) < 0.4), (name, errs, orders)
    seen = []
    integ.step(lambda t, x: (seen.append(float(t)), f(t, x))[1], 1.0, x0, 0.1)
    assert sorted(set(seen)) == [float(v) for v in integ.stage_times(1.0, 0.1)]
    assert len(seen) == integ.evaluations


def test_hover_stays_put():
    plant = PlantParams.paper()
    sc = ftcjax.Scenario.case1().replace(dist=DisturbanceParams.none(), x0=ftcjax.hover_state(plant))
    cfg = ftcjax.SimConfig(dt=1e-3, duration=10.0, controller="open_loop", log_every=100)
    log = ftcjax.rollout(cfg, ftcjax.OpenLoopGains.hover(plant), sc)
    drift = np.abs(np.asarray(log.state.pos_w)).max()
    assert drift < 1e-9, drift     # exact balance: only round-off (~1e-15 per step) accumulates


def test_free_fall():
    plant = PlantParams.paper().replace(u_min=jnp.asarray([0.0, -1, -1, -1]))
    x0 = ftcjax.hover_state(plant).replace(u_a=jnp.zeros(4))
    sc = ftcjax.Scenario.case1().replace(plant=plant, dist=DisturbanceParams.none(), x0=x0)
    cfg = ftcjax.SimConfig(dt=1e-3, duration=2.0, controller="open_loop", log_every=10)
    log = ftcjax.rollout(cfg, ftcjax.OpenLoopGains(u=jnp.zeros(4)), sc)
    z = np.asarray(log.state.pos_w[:, 2])
    # z = g t^2 / 2 is a quadratic, integrated exactly by RK4: only round-off remains.
    np.testing.assert_allclose(z, 0.5 * 9.81 * np.asarray(log.t) ** 2, atol=1e-10)
    np.testing.assert_allclose(np.asarray(log.state.pos_w[:, :2]), 0.0, atol=1e-15)


def test_quaternion_stays_unit_in_closed_loop():
    cfg = ftcjax.SimConfig(dt=1e-3, duration=2.0, log_every=10)
    log = ftcjax.rollout(cfg, ftcjax.Gains.paper(), ftcjax.Scenario.case1())
    np.testing.assert_allclose(np.linalg.norm(np.asarray(log.state.quat), axis=-1), 1.0, atol=1e-14)
