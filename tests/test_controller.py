"""The paper's controller: observers, filters, attitude law, variants, equilibrium, gradients."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from ftcjax import quaternion as Q
from ftcjax.controllers.open_loop import open_loop_init, open_loop_step
from ftcjax.controllers.paper import paper_step, safe_cbrt
from ftcjax.filters import ft_filter_update, quat_filter_update, thrust_direction_rate
from ftcjax.observer import observer_init, observer_update
from ftcjax.params import DisturbanceParams, Gains, NominalCoeffs, PlantParams


def _run_observer(d, K1, K2, dt, T, f_known):
    """Plant x' = f_known(t) + d (d constant), Euler with the same dt; the observer (Eq. 19)."""
    n = int(round(T / dt))

    def body(c, k):
        x, obs = c
        t = k * dt
        f = f_known(t)
        obs = observer_update(obs, x, f, K1, K2, dt)
        x = x + dt * (f + d)
        return (x, obs), obs.d_hat

    x0 = jnp.zeros(3)
    (_, obs), hist = jax.lax.scan(body, (x0, observer_init(x0)), jnp.arange(n))
    return np.asarray(hist)


@pytest.mark.parametrize("loop", ["velocity", "rate"])
def test_observer_converges_in_finite_time(loop):
    # Eq. (21) with K_1d = 10, K_2d = 8 and Eq. (22) with K_3d = 10, K_4d = 8 against a constant
    # disturbance. The estimate slews at most K_2 = 8 /s, so ||d|| = 1.2 needs >= 0.15 s; the
    # super-twisting transient adds a few tenths of a second: after T = 2 s the error must be
    # < 1e-3 ||d||. The Euler-discretised sign leaves a chatter of order K_2 dt = 8e-5 at dt = 1e-5.
    d = jnp.asarray([0.6, -0.8, 0.7])
    if loop == "velocity":
        f = lambda t: jnp.asarray([0.0, 0.0, 9.81]) - jnp.asarray([0.0, 0.0, 9.0])  # noqa: E731
    else:
        f = lambda t: 400.0 * jnp.asarray([0.01, -0.02, 0.0]) * jnp.sin(3.0 * t)  # noqa: E731
    dt = 1e-5
    hist = _run_observer(d, 10.0, 8.0, dt, 2.0, f)
    err = np.linalg.norm(hist - np.asarray(d), axis=-1)
    nd = float(np.linalg.norm(d))
    assert err[-20000:].max() < 1e-3 * nd, err[-20000:].max()
    # finite time, not asymptotic: the error is at chatter level well before T (by 1 s)
    assert err[int(1.0 / dt):].max() < 1e-3 * nd
    # and it could not have converged faster than the slew limit allows
    assert err[int(0.1 / dt)] > 0.1 * nd


def test_filter_settles_in_the_predicted_finite_time():
    # Eq. (26) toward a constant command: ||e||' = -K ||e||^a, so it reaches 0 exactly at
    # T = ||e0||^(1-a) / (K (1-a)) (0.6 s for ||e0|| = 1, K = 15, a = 8/9), not asymptotically.
    K, a, dt = 15.0, 8.0 / 9.0, 1e-5
    u = jnp.asarray([0.6, -0.8, 0.0])

    def body(y, k):
        return ft_filter_update(y, u, K, a, dt)[0], jnp.linalg.norm(y - u)

    _, e = jax.lax.scan(body, jnp.zeros(3), jnp.arange(int(1.0 / dt)))
    e = np.asarray(e)
    T = 1.0 / (K * (1 - a))
    t = np.arange(e.size) * dt
    pred = np.maximum(1 - K * (1 - a) * t, 0) ** (1 / (1 - a))        # closed-form ||e(t)||
    # Euler at dt = 1e-5 follows the closed form to ~1e-4 before T; after T only the
    # discretisation chatter of size ~(K dt)^(1/(1-a)) = 3e-28 remains.
    assert np.abs(e - pred)[t < T - 0.01].max() < 1e-3
    assert e[t > T + 0.01].max() < 1e-12


def test_filter_tracks_smooth_signal_with_predicted_lag():
    # Tracking u(t) with rate ||u'||, the filter runs behind by ||e|| ~ (||u'||/K)^(1/a).
    # With ||u'|| <= sqrt(1 + 4 + 0.25) and K = 15, a = 8/9 that is <= 0.12 m/s; with K = 150, 10x
    # the gain gives a lag ~13x smaller. Checked after a 2 s transient.
    dt = 1e-4
    u = lambda t: jnp.stack([jnp.sin(t), jnp.cos(2 * t), 0.5 * t])  # noqa: E731
    t = np.arange(int(5.0 / dt)) * dt
    ref = np.stack([np.sin(t), np.cos(2 * t), 0.5 * t], -1)
    a = 8.0 / 9.0
    for K in (15.0, 150.0):
        def body(y, k, K=K):
            return ft_filter_update(y, u(k * dt), K, a, dt)[0], y

        _, ys = jax.lax.scan(body, jnp.zeros(3), jnp.arange(t.size))
        err = np.linalg.norm(np.asarray(ys) - ref, axis=-1)[t > 2.0]
        bound = (np.sqrt(5.25) / K) ** (1 / a)
        assert err.max() < 1.05 * bound, (K, err.max(), bound)
        assert err.max() > 0.3 * bound       # and the lag is really there: the bound is tight


def test_quaternion_filter_aligns_thrust_direction():
    # Eq. (32)-(33): for a fixed desired direction R_3d the target attitude turns until
    # gamma = R_t^T R_3d = e3, in finite time (alpha3 = 0.875 < 1).
    R3d = jnp.asarray([0.3, -0.4, 0.866])
    R3d = R3d / jnp.linalg.norm(R3d)
    dt = 1e-4

    def body(q, k):
        w, gam = thrust_direction_rate(q, R3d, 15.0, 0.875, 0.0)
        return quat_filter_update(q, w, dt), gam

    _, gams = jax.lax.scan(body, Q.identity(), jnp.arange(int(2.0 / dt)))
    gams = np.asarray(gams)
    assert 1 - gams[-1, 2] < 1e-9
    assert np.all(np.diff(gams[:, 2]) >= -1e-12)          # gamma_3 rises monotonically (derived sign check)


def _attitude_rate(q, gains):
    """omega_e,d of Eq. (39) for attitude q against q_t = identity."""
    info = ftcjax.ControllerInfo.from_scenario(ftcjax.Scenario.case1())
    cs = ftcjax.get_controller("proposed").init(ftcjax.SimConfig(), gains, info,
                                                ftcjax.hover_state(PlantParams.paper()), None)
    x = ftcjax.hover_state(PlantParams.paper()).replace(quat=q)
    _, _, diag = paper_step(ftcjax.SimConfig(), gains, info, cs, x,
                            ftcjax.ref_eval(ftcjax.Reference.step(target=(0.0, 0.0, 0.0)), 0.0), 0.0)
    return diag["omega_d"] - Q.rotate_inv(Q.mul(Q.conj(cs.q_t), q), jnp.zeros(3))


@pytest.mark.parametrize("deg", [170.0, 190.0])
def test_attitude_law_takes_short_way_round(deg):
    # Integrate q' = 1/2 q (x) omega_e,d (Eq. 37 with omega = omega_d, q_t fixed) from a roll
    # error of 170 deg, and from 190 deg (= -170 deg, the same rotation seen from the other
    # hemisphere, q_e,w < 0). The anti-unwinding sign(q_e,w) must turn it back by 170 deg in both,
    # never by 190 deg: the roll rate has the sign that shortens the rotation.
    g = Gains.paper()
    q0 = Q.from_axis_angle(jnp.asarray([1.0, 0, 0]), jnp.deg2rad(deg))
    dt = 1e-3

    def body(carry, _):
        q, travelled = carry
        w = -g.K_q * ftcjax.numerics.sign_pm(q[0]) * ftcjax.numerics.vsig(q[1:], g.alpha1)
        return (Q.normalize(q + dt * Q.kinematics(q, w)), travelled + w[0] * dt), None

    (q, travelled), _ = jax.jit(lambda q: jax.lax.scan(body, (q, jnp.zeros(())), None, length=3000))(q0)
    travelled = float(travelled)
    expect = -np.deg2rad(170.0) if deg == 170.0 else np.deg2rad(170.0)
    assert abs(travelled - expect) < 0.02, travelled
    assert 1 - abs(float(q[0])) < 1e-6       # reached the identity rotation (up to the sign of q)


SHORT = ftcjax.SimConfig(dt=1e-3, duration=1.5, log_every=10)


def test_bs_is_proposed_with_alpha1_one():
    # The same arithmetic in two programs (alpha1 static in one, traced in the other). XLA's CPU
    # multi-output fusion (ftcjax.devices.multi_output_fusion) may group the two differently,
    # which changes round-off by an ulp (first seen at 48 ms); the observers' sliding-mode sign
    # terms then amplify it: measured 5e-7 of the largest position and, where a sign term switches
    # one step apart, 2.5e-4 of the largest command over 1.5 s. Tolerances 1e-5 (positions) and
    # 2e-3 (commands) of the largest value: above that, below any difference of the law (a wrong
    # exponent moves the commands by percent over the whole flight).
    sc = ftcjax.Scenario.case1()
    a = ftcjax.rollout(SHORT.replace(controller="bs"), Gains.paper(), sc)
    b = ftcjax.rollout(SHORT, Gains.paper().replace(alpha1=jnp.asarray(1.0)), sc)
    for x, y, tol in ((a.state.pos_w, b.state.pos_w, 1e-5), (a.u_cmd, b.u_cmd, 2e-3)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=tol * float(np.max(np.abs(y))))


def test_variants_leave_their_states_at_zero():
    # 5 s flights: the programs of the hover test below (no_do, proposed)
    sc, cfg = ftcjax.Scenario.case1(), SHORT.replace(duration=5.0)
    nd = ftcjax.rollout(cfg.replace(controller="no_do"), Gains.paper(), sc)
    assert np.all(np.asarray(nd.ctrl["Delta_F_hat"]) == 0) and np.all(np.asarray(nd.ctrl["Delta_M_hat"]) == 0)
    na = ftcjax.rollout(cfg.replace(controller="no_aux"), Gains.paper(), sc)
    assert np.all(np.asarray(na.ctrl["xi_t"]) == 0) and np.all(np.asarray(na.ctrl["xi_M"]) == 0)
    pr = ftcjax.rollout(cfg, Gains.paper(), sc)
    assert np.abs(np.asarray(pr.ctrl["Delta_F_hat"])).max() > 0.1
    assert np.abs(np.asarray(pr.ctrl["xi_t"])).max() > 0.1   # the anti-windup acts during saturation


def _matched_hover(dtype=None):
    """Hover at the setpoint, no disturbance, nominal coefficients equal to the true plant's."""
    p = PlantParams.paper(dtype)
    c = NominalCoeffs(kt0=p.kf / p.m, kphi0=p.kf * p.l1 / p.J[0], ktheta0=p.kf * p.l2 / p.J[1],
                      kpsi0=p.kq / p.J[2], J0=p.J)
    sc = ftcjax.Scenario.case1(dtype)
    return sc.replace(dist=DisturbanceParams.none(dtype), coeffs=c,
                      ref=ftcjax.Reference.step(target=(0.0, 0.0, -1.0), dtype=dtype),
                      x0=ftcjax.hover_state(p, pos_w=jnp.asarray([0.0, 0.0, -1.0])))


def test_hover_at_setpoint_is_an_equilibrium():
    # With xi(0) = 0 every controller state starts at its equilibrium and the commanded thrust
    # equals the true hover thrust exactly. Without the observers nothing moves but round-off
    # (float64: < 1e-12 m over 5 s).
    g = Gains.paper().replace(xi_t0=jnp.asarray(0.0), xi_M0=jnp.zeros(3))
    log = ftcjax.rollout(SHORT.replace(duration=5.0, controller="no_do"), g, _matched_hover())
    drift = np.abs(np.asarray(log.pos_error)).max()
    assert drift < 1e-12, drift
    # The observers' sign(e) is discontinuous: a round-off e ~ 1e-16 gives |d Delta_hat/dt| = K_2d,
    # so the estimate chatters with amplitude ~K_2d dt = 8e-3 m/s^2 around 0. The position response
    # to such a zero-mean chatter is of order K_2d dt^2 ~ 1e-5 m; measured 1.8e-4 m, bounded at 1 mm.
    log = ftcjax.rollout(SHORT.replace(duration=5.0), g, _matched_hover())
    assert np.abs(np.asarray(log.pos_error)).max() < 1e-3
    # With the default xi(0) = 0.01 and the paper's (mismatched) coefficients the vehicle is
    # disturbed but returns: the error ends below 1 mm.
    sc = _matched_hover().replace(coeffs=NominalCoeffs.paper())
    log2 = ftcjax.rollout(SHORT.replace(duration=5.0), Gains.paper(), sc)
    assert np.abs(np.asarray(log2.pos_error[-1])).max() < 1e-3


def _cost(cfg, g, sc):
    log = ftcjax.rollout(cfg, g, sc)
    return jnp.mean(jnp.sum(log.pos_error ** 2, -1)) + 1e-3 * jnp.mean(log.u_cmd ** 2)


# remat: the tuner's gradient configuration (the step traced once per block: quicker to compile);
# one jitted gradient for both scenarios (same shapes: compiled once)
_GRAD_CFG = ftcjax.SimConfig(dt=1e-3, duration=0.5, log_every=10, remat=True)
_cost_grad = jax.jit(jax.grad(lambda gg, sc: _cost(_GRAD_CFG, gg, sc)))


@pytest.mark.xdist_group("cost_grad")  # one worker, one compile
@pytest.mark.parametrize("at_setpoint", [False, True])
def test_gradients_finite_for_every_gain(at_setpoint):
    sc = _matched_hover() if at_setpoint else ftcjax.Scenario.case1()
    g = Gains.paper()
    grads = _cost_grad(g, sc)
    for name, v in vars(grads).items():
        assert np.all(np.isfinite(np.asarray(v))), name
    if not at_setpoint:
        # the position and velocity gains matter for a 14 m step
        assert abs(float(grads.K_P)) > 0 and abs(float(grads.K_V)) > 0


def test_safe_cbrt():
    x = jnp.asarray([-8.0, 0.0, 27.0])
    np.testing.assert_allclose(safe_cbrt(x), [-2.0, 0.0, 3.0], rtol=1e-15)
    g = jax.grad(lambda v: jnp.sum(safe_cbrt(v)))(x)
    np.testing.assert_allclose(g, [1 / 12, 0.0, 1 / 27], rtol=1e-14)


def _half_open_loop_step(cfg, gains, info, state, x, ref, t):
    u, state, aux = open_loop_step(cfg, gains, info, state, x, ref, t)
    return 0.5 * u, state, aux


def test_a_reused_controller_name_runs_the_new_step():
    """Rollouts are compiled per SimConfig, which names the controller: a name unregistered and
    registered again with another step must run the new step, not the program compiled for the
    old one (open loop at full and at half the commands: different altitudes after 0.2 s)."""
    name = "reused_name_test"
    cfg = ftcjax.SimConfig(dt=2e-3, duration=0.2, log_every=10, controller=name)
    sc = ftcjax.Scenario.case1()
    g = ftcjax.OpenLoopGains.hover(sc.plant)
    z = []
    for step in (open_loop_step, _half_open_loop_step):
        ftcjax.register_controller(ftcjax.ControllerSpec(name, open_loop_init, step, ftcjax.OpenLoopGains, tunable=()))
        try:
            z.append(float(ftcjax.rollout(cfg, g, sc).state.pos_w[-1, 2]))
        finally:
            ftcjax.unregister_controller(name)
    # hover thrust holds altitude (to the motor lag's transient); half of it falls ~0.1 m in 0.2 s
    assert abs(z[1] - z[0]) > 0.05, z
