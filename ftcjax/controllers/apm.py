"""ArduPilot-style cascade (AC_PosControl + AC_AttitudeControl + AP_MotorsMatrix), the
"quaternion-based nested saturation control" the paper's experiment flies against.

    position error --sqrt_controller--> velocity target (+ reference velocity, speed limits)
    velocity PID (integrator limit)    --> acceleration target (+ reference acceleration)
    tilt limit (ANGLE_MAX), thrust vector, angle boost --> u_t and the attitude target
    quaternion attitude error (rotation vector) --sqrt_controller per axis--> body-rate target
    rate limits; rate PID (P, I with IMAX, D on the filtered derivative of the measured rate)
    mixer with thrust priority (``cascade.thrust_priority_mix``)

Default gains are ArduCopter 4.x's defaults. The outer loops are in SI units (PSC_POSXY_P 1/s,
PSC_VELXY_P/I/D, PSC_VELZ_P, ATC_ANG_*_P, ATC_ACCEL_*_MAX) and are used as they are. ArduPilot's
rate PIDs output a normalised actuator demand in [-1, 1]; here that demand is the channel command
relative to its limit, u_phi = u_phi,max x out (the plant's channels are normalised the same
way), so ATC_RAT_* are used unchanged too. Two changes forced by the harness, which gives the
controller the state but no accelerometer and no learned hover throttle: ArduPilot's vertical
acceleration PID (PSC_ACCZ_P/I on measured acceleration) becomes a velocity-z PI whose thrust
is the nominal model's u_t = t_z / (k_t0 cos tilt) (MOT_THST_HOVER is the nominal g/k_t0), and
the feed-forward body rates of ArduPilot's input shaping are not modelled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import quaternion as quat
from ..params import as_float
from ..types import pytree
from .cascade import (
    GainsIO,
    initial_yaw,
    limit_norm,
    lowpass,
    pid_integrate,
    rotation_vector,
    sqrt_controller,
    sqrt_controller_vec,
    thrust_priority_mix,
    thrust_to_quat,
)
from .registry import ControllerSpec, register_controller

__all__ = ["APMGains", "APMState", "apm_init", "apm_step"]


@pytree
class APMGains(GainsIO):
    """ArduCopter parameters (name in brackets; cm and centidegrees converted to m and rad).

    pos_xy_p, pos_z_p [PSC_POSXY_P, PSC_POSZ_P], 1/s.  acc_xy_max, acc_z_max [WPNAV_ACCEL,
    PILOT_ACCEL_Z], m/s^2: the sqrt_controller limits of the position loop.
    vel_xy_max, vel_up_max, vel_dn_max [WPNAV_SPEED, _UP, _DN], m/s.
    vel_xy_p, vel_xy_i, vel_xy_d [PSC_VELXY_P/I/D], vel_xy_imax [PSC_VELXY_IMAX], m/s^2.
    vel_z_p [PSC_VELZ_P]; vel_z_i, vel_z_imax: the vertical integrator (see the module note).
    angle_max [ANGLE_MAX], rad.  ang_rp_p, ang_y_p [ATC_ANG_RLL/PIT/YAW_P], 1/s.
    accel_rp_max, accel_y_max [ATC_ACCEL_R/P/Y_MAX], rad/s^2.  rate_rp_max, rate_y_max
    [ATC_RATE_R/P/Y_MAX], rad/s (ArduPilot's 0 = off; here 360 and 180 deg/s).
    rat_rp_p/i/d, rat_rp_imax, rat_y_p/i/d, rat_y_imax [ATC_RAT_RLL/PIT/YAW_P/I/D/IMAX]: normalised
    demand per rad/s.  rat_fltd [ATC_RAT_*_FLTD], Hz: the derivative filter.
    """

    pos_xy_p: jax.Array
    pos_z_p: jax.Array
    acc_xy_max: jax.Array
    acc_z_max: jax.Array
    vel_xy_max: jax.Array
    vel_up_max: jax.Array
    vel_dn_max: jax.Array
    vel_xy_p: jax.Array
    vel_xy_i: jax.Array
    vel_xy_d: jax.Array
    vel_xy_imax: jax.Array
    vel_z_p: jax.Array
    vel_z_i: jax.Array
    vel_z_imax: jax.Array
    angle_max: jax.Array
    ang_rp_p: jax.Array
    ang_y_p: jax.Array
    accel_rp_max: jax.Array
    accel_y_max: jax.Array
    rate_rp_max: jax.Array
    rate_y_max: jax.Array
    rat_rp_p: jax.Array
    rat_rp_i: jax.Array
    rat_rp_d: jax.Array
    rat_rp_imax: jax.Array
    rat_y_p: jax.Array
    rat_y_i: jax.Array
    rat_y_d: jax.Array
    rat_y_imax: jax.Array
    rat_fltd: jax.Array

    TUNABLE = ("pos_xy_p", "pos_z_p", "vel_xy_p", "vel_xy_i", "vel_xy_d", "vel_z_p", "vel_z_i",
               "ang_rp_p", "ang_y_p", "rat_rp_p", "rat_rp_i", "rat_rp_d", "rat_y_p", "rat_y_i")

    @classmethod
    def default(cls, dtype=None):
        f = lambda v: as_float(v, dtype)  # noqa: E731
        d2r = jnp.pi / 180.0
        return cls(pos_xy_p=f(1.0), pos_z_p=f(1.0), acc_xy_max=f(2.5), acc_z_max=f(2.5),
                   vel_xy_max=f(5.0), vel_up_max=f(2.5), vel_dn_max=f(1.5),
                   vel_xy_p=f(2.0), vel_xy_i=f(1.0), vel_xy_d=f(0.5), vel_xy_imax=f(10.0),
                   vel_z_p=f(5.0), vel_z_i=f(2.0), vel_z_imax=f(8.0),
                   angle_max=f(30.0 * d2r), ang_rp_p=f(4.5), ang_y_p=f(4.5),
                   accel_rp_max=f(1100.0 * d2r), accel_y_max=f(270.0 * d2r),
                   rate_rp_max=f(360.0 * d2r), rate_y_max=f(180.0 * d2r),
                   rat_rp_p=f(0.135), rat_rp_i=f(0.135), rat_rp_d=f(0.0036), rat_rp_imax=f(0.5),
                   rat_y_p=f(0.18), rat_y_i=f(0.018), rat_y_d=f(0.0), rat_y_imax=f(0.5),
                   rat_fltd=f(20.0))


@pytree
class APMState:
    """Heading target, velocity and rate integrators, the last measured body rate and velocity
    and their filtered derivatives (the D terms act on the measurement: no derivative kick when
    a target jumps)."""

    psi_d: jax.Array
    i_vel: jax.Array
    i_rate: jax.Array
    w_prev: jax.Array
    d_rate: jax.Array
    v_prev: jax.Array
    d_vel: jax.Array


def apm_init(cfg, gains: APMGains, info, x0, ref0) -> APMState:
    z3 = jnp.zeros_like(x0.vel_w)
    return APMState(psi_d=initial_yaw(x0.quat), i_vel=z3, i_rate=z3, w_prev=x0.omega_b, d_rate=z3,
                    v_prev=x0.vel_w, d_vel=z3)


def apm_step(cfg, g: APMGains, info, s: APMState, x, ref, t):
    dt = cfg.dt
    dtype = x.vel_w.dtype
    e3 = jnp.array([0.0, 0.0, 1.0], dtype)
    grav = info.g

    # AC_PosControl: position -> velocity target (sqrt_controller, xy as a vector, z apart).
    pe = ref.pos - x.pos_w
    v_xy = sqrt_controller_vec(pe[:2], g.pos_xy_p, g.acc_xy_max, dt) + ref.vel[:2]
    v_xy = limit_norm(v_xy, g.vel_xy_max)
    v_z = jnp.clip(sqrt_controller(pe[2], g.pos_z_p, g.acc_z_max, dt) + ref.vel[2],
                   -g.vel_up_max, g.vel_dn_max)                 # NED: up is -z
    ve = jnp.concatenate([v_xy, v_z[None]]) - x.vel_w

    # Velocity PID -> acceleration target.
    d_vel = lowpass(s.d_vel, (s.v_prev - x.vel_w) / dt, dt, g.rat_fltd)
    kp = jnp.stack([g.vel_xy_p, g.vel_xy_p, g.vel_z_p])
    kd = jnp.stack([g.vel_xy_d, g.vel_xy_d, 0.0 * g.vel_z_p])
    a_cmd = ref.acc + kp * ve + s.i_vel + kd * d_vel

    # Thrust vector with the lean-angle limit (accel_to_lean_angles, ANGLE_MAX).
    t_vec = grav * e3 - a_cmd
    t_z = jnp.maximum(t_vec[2], 0.1 * grav)                    # never ask for downward thrust
    t_xy = limit_norm(t_vec[:2], t_z * jnp.tan(g.angle_max))
    t_vec = jnp.concatenate([t_xy, t_z[None]])
    b3_des = t_vec / jnp.linalg.norm(t_vec)                     # |t| >= t_z > 0
    cos_tilt = jnp.maximum(jnp.dot(quat.rotate(x.quat, e3), e3), 0.5)
    u_t = t_z / cos_tilt / info.kt0                           # angle boost

    # Heading target follows the reference yaw rate.
    psi_next = s.psi_d + dt * ref.yaw_rate
    q_des = thrust_to_quat(b3_des, s.psi_d)

    # AC_AttitudeControl: attitude error -> body-rate target -> rate PID.
    err = rotation_vector(quat.mul(quat.conj(x.quat), q_des))  # body frame
    p_ang = jnp.stack([g.ang_rp_p, g.ang_rp_p, g.ang_y_p])
    a_max = jnp.stack([g.accel_rp_max, g.accel_rp_max, g.accel_y_max])
    w_max = jnp.stack([g.rate_rp_max, g.rate_rp_max, g.rate_y_max])
    w_tgt = jnp.clip(sqrt_controller(err, p_ang, a_max, dt), -w_max, w_max)
    e_w = w_tgt - x.omega_b
    d_rate = lowpass(s.d_rate, (s.w_prev - x.omega_b) / dt, dt, g.rat_fltd)
    rp = jnp.stack([g.rat_rp_p, g.rat_rp_p, g.rat_y_p])
    rd = jnp.stack([g.rat_rp_d, g.rat_rp_d, g.rat_y_d])
    out = rp * e_w + s.i_rate + rd * d_rate
    u_att = out * info.u_max[1:]

    u, k_rp, k_y = thrust_priority_mix(u_t, u_att, info.u_min, info.u_max)
    sat_att = jnp.stack([k_rp < 1, k_rp < 1, k_y < 1])
    sat_thr = (u_t > info.u_max[0]) | (u_t < info.u_min[0])

    ri = jnp.stack([g.rat_rp_i, g.rat_rp_i, g.rat_y_i])
    rimax = jnp.stack([g.rat_rp_imax, g.rat_rp_imax, g.rat_y_imax])
    i_rate = pid_integrate(s.i_rate, e_w, ri, dt, rimax, freeze=sat_att)
    vi = jnp.stack([g.vel_xy_i, g.vel_xy_i, g.vel_z_i])
    vimax = jnp.stack([g.vel_xy_imax, g.vel_xy_imax, g.vel_z_imax])
    i_vel = pid_integrate(s.i_vel, ve, vi, dt, vimax, freeze=sat_thr | sat_att[0])

    nxt = APMState(psi_d=psi_next, i_vel=i_vel, i_rate=i_rate, w_prev=x.omega_b, d_rate=d_rate,
                   v_prev=x.vel_w, d_vel=d_vel)
    diag = {"q_d": q_des, "omega_d": w_tgt, "a_cmd": a_cmd, "mix_scale": jnp.stack([k_rp, k_y])}
    return u, nxt, diag


register_controller(
    ControllerSpec(
        "apm",
        apm_init,
        apm_step,
        APMGains,
        tunable=APMGains.TUNABLE,
        description="ArduPilot-style cascade: sqrt_controller, PIDs, tilt limit, thrust-priority mixer",
    )
)
