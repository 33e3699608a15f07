"""The plant against a peer simulator: RotorPy's multirotor (PyPI ``rotorpy``, the optional
``.[peers]`` extra), driven open loop by the same commands from the same state.

Mapped between the two:
* frames: ftcjax's earth frame is z down and its body frame FRD; RotorPy's world and body frames
  are z up (x forward, y left). With T = diag(1, -1, -1): p, v, omega map by T, R by T R T.
* quaternions: ftcjax (w, x, y, z), RotorPy (x, y, z, w), both body to world.
* rotors: ftcjax's motor 1 front-right, 2 front-left, 3 rear-left, 4 rear-right at (+-l2, +-l1)
  map to RotorPy positions T r; thrust k_eta w^2 = k_f u_i; yaw torque k_m w^2 = k_q u_i with the
  spin directions negated (z down against z up), so k_m / k_eta = k_q / k_f.
* the motor law: Eq. 68 lags each motor's throttle (so its thrust) by T_r; RotorPy lags the rotor
  speed by tau_m, so thrust, quadratic in speed, responds differently. The peer here is RotorPy
  with that one line replaced by Eq. 68's thrust lag, d(w^2)/dt = (w_c^2 - w^2)/T_r. RotorPy's
  native law is measured beside it (docs/readings.md, The motor law against a rotor-speed lag).
* aerodynamics off (RotorPy ``aero=False``; ftcjax without disturbances), gravity 9.81 in both.

The commands are held over each step in both (RotorPy's ``step`` integrates a constant command).
"""

import jax.numpy as jnp
import numpy as np
import pytest

rotorpy = pytest.importorskip("rotorpy", reason="rotorpy is not installed (pip install -e '.[peers]')")
from rotorpy.vehicles.multirotor import Multirotor  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import ftcjax  # noqa: E402
from ftcjax.controllers.registry import ControllerSpec, register_controller, unregister_controller  # noqa: E402

T = np.diag([1.0, -1.0, -1.0])
DT, DURATION = 2e-3, 3.0
K_ETA = 1e-5                               # RotorPy's thrust per (rad/s)^2: any value, it cancels


def commands(t, hover, amp):
    """Channel commands at time t: collective +-5 % around hover, roll/pitch/yaw differential
    thrust of relative amplitude ``amp`` (sines of different frequencies)."""
    t = np.asarray(t)
    return np.stack([hover * (1.0 + 0.05 * np.sin(2.1 * t)), amp * hover * np.sin(3.0 * t + 0.3),
                     amp * hover * np.sin(1.7 * t + 1.1), 0.5 * amp * hover * np.sin(2.6 * t)], -1)


def _schedule_spec(hover, amp):
    def init(cfg, g, info, x0, ref0):
        return jnp.zeros((), x0.vel_w.dtype)

    def step(cfg, g, info, s, x, ref, t):
        t = t + 0.0 * x.vel_w[0]
        return jnp.stack([hover * (1.0 + 0.05 * jnp.sin(2.1 * t)), amp * hover * jnp.sin(3.0 * t + 0.3),
                          amp * hover * jnp.sin(1.7 * t + 1.1), 0.5 * amp * hover * jnp.sin(2.6 * t)]), s, {}

    return ControllerSpec(f"peer_schedule_{amp:g}", init, step, ftcjax.OpenLoopGains, tunable=())


def ftcjax_flight(amp):
    plant = ftcjax.PlantParams.paper()
    sc = ftcjax.Scenario.case1().replace(dist=ftcjax.DisturbanceParams.none(),
                                         x0=ftcjax.hover_state(plant, pos_w=jnp.asarray([0.0, 0.0, -1.0])))
    spec = register_controller(_schedule_spec(float(plant.hover_throttle), amp))
    try:
        cfg = ftcjax.SimConfig(dt=DT, duration=DURATION, controller=spec.name, log_every=50, com_model="none")
        log = ftcjax.rollout(cfg, ftcjax.OpenLoopGains.default(), sc)
    finally:
        unregister_controller(spec.name)
    return sc, log


class ThrustLagMultirotor(Multirotor):
    """RotorPy's multirotor with Eq. 68's thrust lag in place of its rotor-speed lag."""

    def _s_dot_fn(self, t, s, cmd_rotor_speeds):
        sd = super()._s_dot_fn(t, s, cmd_rotor_speeds)
        w = s[16:]
        sd[16:] = (cmd_rotor_speeds ** 2 - w ** 2) / (2.0 * w * self.tau_m)
        return sd


def rotorpy_flight(sc, amp, motor_law="thrust"):
    p = sc.plant
    m, kf, kq, l1, l2, Tr = (float(np.asarray(getattr(p, k))) for k in ("m", "kf", "kq", "l1", "l2", "Tr"))
    J = np.asarray(p.J, float)
    rotors = {f"r{i + 1}": T @ np.array([x, y, 0.0]) for i, (x, y) in
              enumerate([(l2, l1), (l2, -l1), (-l2, -l1), (-l2, l1)])}
    params = dict(mass=m, Ixx=J[0], Iyy=J[1], Izz=J[2], Ixy=0.0, Ixz=0.0, Iyz=0.0, num_rotors=4,
                  rotor_pos=rotors, rotor_directions=-np.array([1.0, -1.0, 1.0, -1.0]),
                  rotor_speed_min=0.0, rotor_speed_max=1e6, k_eta=K_ETA, k_m=K_ETA * kq / kf, tau_m=Tr)
    hover = float(p.hover_throttle)
    u_a0 = np.asarray(sc.x0.u_a, float)
    x0 = sc.x0
    q0 = Rotation.from_matrix(T @ Rotation.from_quat(np.roll(np.asarray(x0.quat), -1)).as_matrix() @ T).as_quat()
    state = {"x": T @ np.asarray(x0.pos_w), "v": T @ np.asarray(x0.vel_w), "q": q0,
             "w": T @ np.asarray(x0.omega_b), "wind": np.zeros(3), "rotor_speeds": np.sqrt(kf * u_a0 / K_ETA)}
    cls = ThrustLagMultirotor if motor_law == "thrust" else Multirotor
    vehicle = cls(params, initial_state=state, control_abstraction="cmd_motor_speeds", aero=False,
                  integrator_kwargs=dict(method="DOP853", rtol=1e-12, atol=1e-12))
    rows = [state]
    n = int(round(DURATION / DT))
    for k in range(n):
        u_m = np.asarray(ftcjax.model.channels_to_motors(jnp.asarray(commands(k * DT, hover, amp))))
        state = vehicle.step(state, {"cmd_motor_speeds": np.sqrt(kf * u_m / K_ETA)}, DT)
        if (k + 1) % 50 == 0:
            rows.append(state)
    R = np.stack([T @ Rotation.from_quat(r["q"]).as_matrix() @ T for r in rows])
    return dict(pos=np.stack([T @ r["x"] for r in rows]), vel=np.stack([T @ r["v"] for r in rows]), R=R,
                omega=np.stack([T @ r["w"] for r in rows]))


def _compare(log, peer):
    ours = dict(pos=np.asarray(log.state.pos_w), vel=np.asarray(log.state.vel_w), omega=np.asarray(log.state.omega_b),
                R=Rotation.from_quat(np.roll(np.asarray(log.state.quat), -1, axis=-1)).as_matrix())
    return {k: float(np.max(np.abs(ours[k] - peer[k])) / max(1.0, float(np.max(np.abs(peer[k]))))) for k in ours}


@pytest.fixture(scope="module")
def flights():
    sc, log = ftcjax_flight(0.02)
    return sc, log, rotorpy_flight(sc, 0.02)


@pytest.mark.xdist_group("rotorpy")
def test_plant_equals_rotorpy_with_the_thrust_lag(flights):
    """3 s open loop (collective +-5 %, +-2 % differential thrust on every axis), from hover at
    1 m (the vehicle tumbles, rates up to 7.6 rad/s, and travels 36 m: every term of the rigid
    body is exercised): position, velocity, attitude and body rate agree to 1e-8 relative to each
    signal's scale (at least 1); measured 8e-11 to 6e-10 at dt 2 ms. RotorPy integrates each step
    with DOP853 at 1e-12 tolerances; ftcjax's RK4 at dt 2 ms is accurate to ~1e-9 here, so 1e-8
    leaves room and still catches any modelling
    difference (a sign, an arm length or an inertia swap moves these signals by 1e-2 or more)."""
    sc, log, peer = flights
    err = _compare(log, peer)
    assert np.max(np.abs(peer["omega"])) > 0.1 and np.max(np.abs(peer["pos"][:, :2])) > 0.01   # it moved
    assert max(err.values()) < 1e-8, err


@pytest.mark.xdist_group("rotorpy")
def test_rotorpy_native_motor_law_differs_as_documented(flights):
    """RotorPy's own rotor-speed lag (thrust ~ speed^2 lagged through speed) against Eq. 68's
    thrust lag: the same flight differs by 1.1 cm in position within 3 s (4.6 mm at +-1 %, 7.3 cm
    at +-4 %; docs/readings.md), nine orders above the thrust-lag agreement: the test above is
    the one that isolates the rigid body."""
    sc, log, _ = flights
    native = rotorpy_flight(sc, 0.02, motor_law="speed")
    d = float(np.max(np.abs(np.asarray(log.state.pos_w) - native["pos"])))
    assert 3e-3 < d < 0.05, d
