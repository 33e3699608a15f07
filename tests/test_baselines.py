"""Baseline controllers (APM-style, PX4-style, SE(3)): building blocks against independent
references, closed-loop hover and step recovery, finite gain gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ftcjax
from ftcjax import DisturbanceParams, Reference, Scenario, SimConfig
from ftcjax import quaternion as quat
from ftcjax.controllers import cascade as bc
from ftcjax.controllers.registry import ControllerInfo, ControllerSpec, register_controller, unregister_controller
from ftcjax.references import ref_eval
from ftcjax.sampling import ScenarioRanges, sample_scenarios

BASELINES = {"apm": ftcjax.APMGains, "px4": ftcjax.PX4Gains, "se3": ftcjax.SE3Gains}


# --- building blocks ------------------------------------------------------------------------

def test_sqrt_controller_linear_then_sqrt_and_smooth():
    p, lim, dt = 2.0, 3.0, 1e-3
    lin = lim / p ** 2
    e = jnp.linspace(-3.0, 3.0, 2001)
    c = bc.sqrt_controller(e, p, lim, dt)
    inside = np.abs(np.asarray(e)) <= lin
    np.testing.assert_allclose(np.asarray(c)[inside], p * np.asarray(e)[inside], rtol=1e-12)
    out = ~inside
    # Beyond the linear zone: stopping from speed c at deceleration lim covers c^2/(2 lim), the
    # error less lin/2 (ArduPilot's definition); closed form, so round-off level tolerance.
    np.testing.assert_allclose(np.asarray(c)[out] ** 2 / (2 * lim), np.abs(np.asarray(e)[out]) - lin / 2,
                               rtol=1e-10)
    # C1 at the switch: one-sided derivatives agree (both p) to the FD truncation, 1e-6.
    d = jax.vmap(jax.grad(lambda x: bc.sqrt_controller(x, p, lim, dt)))(jnp.array([lin - 1e-9, lin + 1e-9]))
    np.testing.assert_allclose(np.asarray(d), p, rtol=1e-6)
    # The vector form shapes the norm and keeps the direction; gradient finite at exactly 0.
    v = jnp.array([3.0, -4.0])
    cv = bc.sqrt_controller_vec(v, p, lim, dt)
    np.testing.assert_allclose(np.linalg.norm(cv), bc.sqrt_controller(5.0, p, lim, dt), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(cv) / np.linalg.norm(cv), np.asarray(v) / 5.0, rtol=1e-12)
    J = jax.jacobian(lambda x: bc.sqrt_controller_vec(x, p, lim, dt))(jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(J), p * np.eye(2))


def test_rotation_vector_matches_scipy_and_is_finite_at_identity():
    rng = np.random.default_rng(0)
    for rv in [rng.normal(size=3) * s for s in (1e-7, 1e-3, 0.5, 2.0, 3.0)]:
        r = Rotation.from_rotvec(rv)
        x, y, z, w = r.as_quat()
        for sgn in (1.0, -1.0):                       # q and -q are the same rotation
            got = bc.rotation_vector(sgn * jnp.array([w, x, y, z]))
            # Series branch below 1e-4 is accurate to O(n^4) ~ 1e-16 relative; atan2 branch exact.
            np.testing.assert_allclose(np.asarray(got), r.as_rotvec(), rtol=1e-9, atol=1e-15)
    J = jax.jacobian(bc.rotation_vector)(quat.identity(jnp.float64))
    assert np.all(np.isfinite(np.asarray(J)))
    np.testing.assert_allclose(np.asarray(J)[:, 1:], 2.0 * np.eye(3))   # d(2 q_v)/d q_v


def test_thrust_to_quat_axis_and_heading():
    b3 = jnp.array([0.3, -0.2, 0.9])
    b3 = b3 / jnp.linalg.norm(b3)
    psi = 0.7
    q = bc.thrust_to_quat(b3, jnp.asarray(psi))
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, rtol=1e-12)
    R = Rotation.from_quat(np.roll(np.asarray(q), -1)).as_matrix()
    np.testing.assert_allclose(R[:, 2], np.asarray(b3), atol=1e-12)     # body z is the thrust axis
    # The tilt is applied in the heading frame: a level target returns the pure heading.
    q0 = bc.thrust_to_quat(jnp.array([0.0, 0.0, 1.0]), jnp.asarray(psi))
    np.testing.assert_allclose(Rotation.from_quat(np.roll(np.asarray(q0), -1)).as_euler("ZYX")[0], psi,
                               atol=1e-12)


def test_reduced_attitude_weights_only_the_heading():
    q = quat.from_euler(jnp.array([0.1, -0.2, 0.0]))
    q_des = quat.from_euler(jnp.array([0.3, 0.1, 0.8]))
    e3 = jnp.array([0.0, 0.0, 1.0])
    for w in (0.0, 0.4, 1.0):
        qd = bc.reduced_attitude_target(q, q_des, w)
        # The thrust axis is always the desired one (property of the construction).
        np.testing.assert_allclose(np.asarray(quat.rotate(qd, e3)), np.asarray(quat.rotate(q_des, e3)),
                                   atol=1e-12)
    np.testing.assert_allclose(np.abs(np.dot(np.asarray(bc.reduced_attitude_target(q, q_des, 1.0)),
                                             np.asarray(q_des))), 1.0, atol=1e-12)


def test_thrust_priority_mixer_keeps_collective_and_motor_range():
    u_min = jnp.array([0.1, -1.0, -1.0, -1.0])
    u_max = jnp.array([2.0, 1.0, 1.0, 1.0])
    rng = np.random.default_rng(1)
    for _ in range(50):
        u_t = rng.uniform(0.1, 2.0)
        att = rng.normal(size=3) * 0.8
        u, k_rp, k_y = bc.thrust_priority_mix(jnp.asarray(u_t), jnp.asarray(att), u_min, u_max)
        m = np.asarray(ftcjax.model.channels_to_motors(u))
        assert np.all(m >= -1e-12) and np.all(m <= 0.5 + 1e-12)         # each motor in [0, u_t,max/4]
        np.testing.assert_allclose(float(u[0]), u_t, rtol=1e-12)        # collective kept
        # roll and pitch scaled together (the direction of the tilt demand is kept)
        a = np.clip(att, -1, 1)
        np.testing.assert_allclose(np.asarray(u[1:3]), float(k_rp) * a[:2], rtol=1e-12)
    # No saturation: commands pass through unchanged.
    u, k_rp, k_y = bc.thrust_priority_mix(jnp.asarray(1.0), jnp.array([0.05, -0.05, 0.02]), u_min, u_max)
    assert float(k_rp) == 1.0 and float(k_y) == 1.0


def test_gains_io_roundtrip_and_errors(tmp_path):
    for name, G in BASELINES.items():
        g = G.default()
        path = tmp_path / f"{name}.json"
        g.to_json(path)
        g2 = G.from_json(path)
        for f in g.to_dict():
            np.testing.assert_array_equal(np.asarray(getattr(g, f)), np.asarray(getattr(g2, f)))
        with pytest.raises(ValueError, match="must be > 0"):
            g.replace(**{G.TUNABLE[0]: jnp.asarray(-1.0)}).validate()
        with pytest.raises(ValueError, match="unknown gain"):
            G.from_dict({"nope": 1.0})
    with pytest.raises(ValueError, match="holds APMGains"):
        ftcjax.PX4Gains.from_json(tmp_path / "apm.json")


# --- closed loop ----------------------------------------------------------------------------

def _matched(sc):
    """The scenario with the true plant equal to the nominal model the controllers are told
    (so that a controller without integral action can hold the set-point exactly)."""
    p, c = sc.plant, sc.coeffs
    kf = c.kt0 * p.m
    J = jnp.stack([kf * p.l1, kf * p.l2, p.kq]) / c.K_omega0
    plant = p.replace(kf=kf, J=J)
    x0 = sc.x0.replace(u_a=jnp.full((4,), 0.25) * plant.hover_throttle)   # motors at its hover
    return sc.replace(plant=plant, x0=x0)


@pytest.fixture(scope="module")
def closed_loop_logs():
    """Per baseline, one batched rollout (dt 2 ms, 8 s, float64) of: hover at the set-point on
    the matched plant, a 1 m step on the matched plant, and a 1 m step on the paper's mismatched
    plant (nominal coefficients ~10 % off)."""
    base = Scenario.case1().replace(dist=DisturbanceParams.none(), ref=Reference.step(target=(0.0, 0.0, 0.0)))
    hover = _matched(base)
    step = _matched(base.replace(ref=Reference.step(target=(1.0, 0.0, 0.0))))
    mism = base.replace(ref=Reference.step(target=(1.0, 0.0, 0.0)))
    scs = ftcjax.stack([hover, step, mism])
    out = {}
    for name, G in BASELINES.items():
        cfg = SimConfig(dt=2e-3, duration=8.0, controller=name, log_every=25)
        out[name] = ftcjax.rollout_batch(cfg, G.default(), scs)
    return out


@pytest.mark.xdist_group("closed_loop_logs")  # one worker builds the module fixture
@pytest.mark.parametrize("name", list(BASELINES))
def test_baseline_holds_hover_and_recovers_from_a_step(name, closed_loop_logs):
    log = closed_loop_logs[name]
    assert not np.any(np.asarray(log.diverged))
    e = np.linalg.norm(np.asarray(log.pos_error), axis=-1)          # (3, n_log)
    # Hover at the set-point on the matched plant: the plant starts at the exact hover
    # equilibrium, so any drift is the controller's; 1 mm over 8 s is far above round-off.
    assert e[0].max() < 1e-3, e[0].max()
    # 1 m step: settles below 2 cm by 8 s (a loose bound: the slowest, APM, reaches it at ~5 s)
    # and does not overshoot by more than 30 %.
    assert e[1, -1] < 2e-2, e[1, -1]
    x = np.asarray(log.state.pos_w)[1, :, 0]
    assert x.max() < 1.3
    # On the mismatched plant the error stays bounded (10 cm: SE(3) has no integral action and
    # keeps a steady offset of about Delta kt / k_x ~ 6 cm; the cascades integrate it away).
    assert e[2, -1] < 0.1, e[2, -1]


@pytest.mark.parametrize("name,mode", [("apm", "forward"), ("px4", "forward"), ("se3", "reverse")])
def test_baseline_gain_gradients_are_finite_and_match_fd(name, mode):
    """d loss / d (relative change of each TUNABLE gain), 0.6 s after a 3-D step, float64. The
    tuner's reverse mode is exercised on se3; apm and px4 use forward mode (the same linear map,
    a fifth of the compile time of the reverse pass through the scan, ~28 s each)."""
    G = BASELINES[name]
    g0 = G.default()
    sc = Scenario.case1().replace(ref=Reference.step(target=(1.0, 0.5, -0.5)))
    # remat: the tuner's gradient configuration (the step traced once per block: quicker to compile)
    cfg = SimConfig(dt=2e-3, duration=0.6, controller=name, log_every=5, remat=True)
    names = G.TUNABLE

    def loss(scale):
        g = g0.replace(**{n: getattr(g0, n) * scale[i] for i, n in enumerate(names)})
        log = ftcjax.rollout(cfg, g, sc)
        return jnp.mean(jnp.sum(log.pos_error ** 2, -1))

    one = jnp.ones(len(names), jnp.float64)
    d = jax.jit(jax.grad(loss) if mode == "reverse" else jax.jacfwd(loss))(one)
    d = np.asarray(d)
    assert np.all(np.isfinite(d)), dict(zip(names, d, strict=True))
    assert np.count_nonzero(d) >= len(names) // 2, dict(zip(names, d, strict=True))
    # Central difference on the most sensitive gain (float64; a relative step of 1e-5 gives
    # truncation ~1e-10 and round-off ~1e-11 relative to the loss, so 1e-4 is safe).
    i = int(np.argmax(np.abs(d)))
    fl = jax.jit(loss)
    e = jnp.zeros_like(one).at[i].set(1e-5)
    fd = (float(fl(one + e)) - float(fl(one - e))) / 2e-5
    np.testing.assert_allclose(d[i], fd, rtol=1e-4)


def test_px4_gradient_finite_at_full_vertical_thrust():
    """A 20 m climb demand from hover saturates PX4's vertical thrust (thr_z = -thr_max): the
    horizontal room sqrt(thr_max^2 - thr_z^2) is then exactly 0, where an unguarded
    sqrt(max(., 0)) has the derivative inf * 0 = NaN, and the horizontal thrust (0) limited to a
    norm of 0 was 0/0. The commands (full collective, no moments: nothing asks for a tilt) and
    every gain's derivative of them must be finite."""
    spec = ftcjax.get_controller("px4")
    sc = ftcjax.Scenario.case1().replace(ref=ftcjax.Reference.step((0.0, 0.0, -20.0)))
    cfg = SimConfig(dt=2e-3, duration=0.1, controller="px4")
    info = ControllerInfo.from_scenario(sc)
    ref = ref_eval(sc.ref, 0.0)

    def u(g):
        s0 = spec.init(cfg, g, info, sc.x0, ref)
        return spec.step(cfg, g, info, s0, sc.x0, ref, 0.0)[0]

    g = spec.default_gains()
    u0 = np.asarray(u(g))
    assert np.all(np.isfinite(u0)) and np.allclose(u0[1:], 0.0) and u0[0] > 0, u0
    jac = jax.jacrev(u)(g)
    for name, v in vars(jac).items():
        assert np.all(np.isfinite(np.asarray(v))), name


# --- SE(3): desired rate from the flat outputs ---------------------------------------------

from ftcjax.controllers import se3 as se3mod  # noqa: E402


def test_se3_desired_rate_and_its_derivative_are_those_of_R_d():
    """W_d and dW_d of ``desired_attitude`` (nested jvp) against central differences of R_d along
    the path A(s) = A + dA s + d2A s^2/2, psi(s) = psi + r s: vee(R^T dR) and the skew part of
    R^T d2R. Central differences at h = 1e-4 err by O(h^2) ~ 1e-8 of the scale plus round-off
    1e-16/h^2 ~ 1e-8: tolerance 1e-6 (W_d, dW_d are O(1-10) here)."""
    A = jnp.array([1.2, -0.8, -9.0])
    dA = jnp.array([3.0, 2.0, -1.5])
    d2A = jnp.array([-4.0, 6.0, 2.0])
    psi, r, b3_min, g = 0.4, 0.7, 0.1, 9.81
    R_d, W_d, dW_d = se3mod.desired_attitude(A, dA, d2A, jnp.asarray(psi), jnp.asarray(r), b3_min, g)
    rot = lambda s: np.asarray(se3mod.desired_rotation(A + s * dA + 0.5 * s * s * d2A, jnp.asarray(psi + r * s),  # noqa: E731
                                                       b3_min, g)[0])
    h = 1e-4
    R0, Rp, Rm = rot(0.0), rot(h), rot(-h)
    np.testing.assert_allclose(np.asarray(R_d), R0, atol=1e-15)
    np.testing.assert_allclose(R0.T @ R0, np.eye(3), atol=1e-12)              # a rotation
    dR = (Rp - Rm) / (2 * h)
    d2R = (Rp - 2 * R0 + Rm) / h ** 2
    vee = lambda S: np.array([S[2, 1], S[0, 2], S[1, 0]])  # noqa: E731
    np.testing.assert_allclose(np.asarray(W_d), vee(R0.T @ dR), atol=1e-6)
    M = R0.T @ d2R
    np.testing.assert_allclose(np.asarray(dW_d), vee(0.5 * (M - M.T)), atol=1e-6)
    assert np.linalg.norm(np.asarray(W_d)) > 0.1 and np.linalg.norm(np.asarray(dW_d)) > 0.1   # not trivially 0


def test_se3_gyroscopic_term_cancels_the_plants():
    """With J0 equal to the plant's inertia, gyroscopic(J0, W) is exactly minus the plant's
    angular acceleration with zero moments (Eq. 8: J dW = -W x J W): round-off, 1e-12."""
    plant = ftcjax.PlantParams.paper()
    W = jnp.array([3.0, -2.0, 5.0])
    x = ftcjax.hover_state(plant).replace(omega_b=W, u_a=jnp.zeros(4))
    d = ftcjax.model.plant_derivative(0.0, x, jnp.zeros(4), plant, DisturbanceParams.none())
    np.testing.assert_allclose(np.asarray(se3mod.gyroscopic(plant.J, W)), -np.asarray(d.omega_b), rtol=1e-12)
    assert np.abs(np.asarray(d.omega_b)).max() > 1.0


def _circle_from_rest():
    def circ(p, t):
        w = 2 * jnp.pi / p["T"]
        return jnp.stack([p["r"] * (1 - jnp.cos(w * t)), p["r"] * jnp.sin(w * t), -1.0 + 0 * t])
    plant = ftcjax.PlantParams.paper()
    return Scenario.case1().replace(dist=DisturbanceParams.none(), ref=Reference.from_fn(circ, dict(r=0.75, T=5.0)),
                                    x0=ftcjax.hover_state(plant, pos_w=jnp.asarray([0.0, 0.0, -1.0])))


def test_se3_first_steps_have_no_command_spike():
    """A flight at rest whose reference starts on a circle (velocity and acceleration nonzero at
    t = 0): the moment commands stay inside their limits and change by less than 0.01 per 1 ms
    step over the first 50 ms. (A one-step difference of R_d from W_d = 0 put a roll command of
    2.9, three times the limit, at the first step.)"""
    cfg = SimConfig(dt=1e-3, duration=0.05, controller="se3", log_every=1)
    sc = _circle_from_rest()
    log = ftcjax.rollout(cfg, ftcjax.SE3Gains.default(), sc)
    u = np.asarray(log.u_cmd)
    assert np.all(np.abs(u[:, 1:]) <= np.asarray(sc.plant.u_max)[1:]), u[:3]
    assert np.abs(np.diff(u[:, 1:], axis=0)).max() < 1e-2


def test_se3_under_sensor_noise_succeeds_on_most_disturbed_flights():
    """Case 2 drawn with ScenarioRanges.sensing(noise=1) (motion-capture and IMU noise, biases),
    16 flights of 12 s, float64, dt 2 ms, default gains: at least 14 of 16 (>= 85 %) end within
    0.5 m of the reference without diverging. Measured on 256 flights of 20 s: 100 %; the
    finite-difference law it replaced succeeded on 10 %."""
    scs, _ = sample_scenarios(3, 16, Scenario.case2(), ScenarioRanges.sensing(noise=1.0))
    cfg = SimConfig(dt=2e-3, duration=12.0, controller="se3", log_every=50)
    log = ftcjax.rollout_batch(cfg, ftcjax.SE3Gains.default(), scs)
    ok = ~np.asarray(log.diverged) & (np.asarray(ftcjax.metrics.final_error(log)) < 0.5)
    assert ok.sum() >= 14, ok


def _se3_finite_difference_law():
    """The formulation this module replaced, kept here as the comparison: W_d and dW_d as one-step
    differences of R_d (from W_d = 0), no gyroscopic term."""

    def init(cfg, g, info, x0, ref0):
        psi = bc.initial_yaw(x0.quat)
        R_d, _ = se3mod.desired_rotation(se3mod._force(g, info, x0, ref0), psi, g.b3_min, info.g)
        return (psi, R_d, jnp.zeros(3, x0.vel_w.dtype))

    def step(cfg, g, info, s, x, ref, t):
        psi, R_prev, W_prev = s
        R_d, A = se3mod.desired_rotation(se3mod._force(g, info, x, ref), psi, g.b3_min, info.g)
        R = quat.to_rotmat(x.quat)
        D = R_prev.T @ R_d
        W_d = se3mod.vee(D - D.T) / (2.0 * cfg.dt)
        dW_d = (W_d - W_prev) / cfg.dt
        RtRd = R.T @ R_d
        e_R = 0.5 * se3mod.vee(R_d.T @ R - R.T @ R_d)
        W = x.omega_b
        kR = jnp.stack([g.k_R, g.k_R, g.k_R_yaw])
        kW = jnp.stack([g.k_W, g.k_W, g.k_W_yaw])
        dW = -kR * e_R - kW * (W - RtRd @ W_d) - (jnp.cross(W, RtRd @ W_d) - RtRd @ dW_d)
        u = jnp.concatenate([(-jnp.dot(A, R[:, 2]) / info.kt0)[None], dW / info.K_omega0])
        return u, (psi + cfg.dt * ref.yaw_rate, R_d, W_d), {}

    return ControllerSpec("se3_finite_difference", init, step, ftcjax.SE3Gains,
                          tunable=ftcjax.SE3Gains.TUNABLE)


def test_se3_tracks_the_nominal_circle_at_least_as_well_as_finite_differences():
    """The experiment's circle without disturbances, 20 s, dt 1 ms, float64: the flat-output law's
    position RMSE is no larger than that of the finite-difference law it replaced, flown in the
    same harness (measured: 0.0449 against 0.0484 m)."""
    sc = Scenario.circle().replace(dist=DisturbanceParams.none())
    cfg = SimConfig(dt=1e-3, duration=20.0, controller="se3", log_every=10)
    new = float(ftcjax.metrics.rmse_norm(ftcjax.rollout(cfg, ftcjax.SE3Gains.default(), sc)))
    spec = register_controller(_se3_finite_difference_law())
    try:
        old = float(ftcjax.metrics.rmse_norm(ftcjax.rollout(cfg.replace(controller=spec.name),
                                                            ftcjax.SE3Gains.default(), sc)))
    finally:
        unregister_controller(spec.name)
    assert new <= old, (new, old)
    assert new < 0.06
