"""PX4-style cascade (mc_pos_control PositionControl + mc_att_control + mc_rate_control).

    position P (+ reference velocity, speed limits)          -> velocity set-point
    velocity PID, D on the measured acceleration, anti-windup -> acceleration set-point
    normalised thrust vector (hover thrust), vertical thrust priority, tilt limit
    reduced attitude + yaw weight (AttitudeControl::update)  -> body-rate set-point, rate limits
    rate PID (integrator limit, frozen while the mixer saturates), normalised torque

Default gains are PX4 v1.14's defaults (MPC_*, MC_*). As for ``apm``, PX4's normalised thrust
and torque set-points map to the channels relative to their limits: u_t = u_t,max x |thrust|,
u_phi = u_phi,max x torque_x, and so on; the hover thrust MPC_THR_HOVER is the nominal model's
g / (k_t0 u_t,max). The allocation uses the same thrust-priority mixer as ``apm``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import quaternion as quat
from ..numerics import safe_norm, sqrt_pos
from ..params import as_float
from ..types import pytree
from .cascade import (
    GainsIO,
    initial_yaw,
    limit_norm,
    lowpass,
    pid_integrate,
    reduced_attitude_target,
    thrust_priority_mix,
    thrust_to_quat,
)
from .registry import ControllerSpec, register_controller

__all__ = ["PX4Gains", "PX4State", "px4_init", "px4_step"]


@pytree
class PX4Gains(GainsIO):
    """PX4 parameters (name in brackets).

    xy_p, z_p [MPC_XY_P, MPC_Z_P], 1/s.  vel_xy_max, vel_up_max, vel_dn_max [MPC_XY_VEL_MAX,
    MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN], m/s.
    vxy_p, vxy_i, vxy_d, vz_p, vz_i, vz_d [MPC_XY_VEL_P/I/D_ACC, MPC_Z_VEL_P/I/D_ACC] (acceleration
    units).  thr_min, thr_max [MPC_THR_MIN, MPC_THR_MAX], normalised.  tilt_max [MPC_TILTMAX_AIR],
    rad.  att_rp_p, att_y_p [MC_ROLL_P/MC_PITCH_P, MC_YAW_P], 1/s.  yaw_weight [MC_YAW_WEIGHT].
    rate_rp_max, rate_y_max [MC_ROLLRATE_MAX, MC_YAWRATE_MAX], rad/s.
    rr_p, rr_i, rr_d, rr_imax [MC_ROLLRATE_P/I/D, MC_RR_INT_LIM] (pitch the same), yr_p, yr_i,
    yr_imax [MC_YAWRATE_P/I, MC_YR_INT_LIM]: normalised torque per rad/s.  dterm_hz
    [IMU_DGYRO_CUTOFF], Hz.
    """

    xy_p: jax.Array
    z_p: jax.Array
    vel_xy_max: jax.Array
    vel_up_max: jax.Array
    vel_dn_max: jax.Array
    vxy_p: jax.Array
    vxy_i: jax.Array
    vxy_d: jax.Array
    vz_p: jax.Array
    vz_i: jax.Array
    vz_d: jax.Array
    thr_min: jax.Array
    thr_max: jax.Array
    tilt_max: jax.Array
    att_rp_p: jax.Array
    att_y_p: jax.Array
    yaw_weight: jax.Array
    rate_rp_max: jax.Array
    rate_y_max: jax.Array
    rr_p: jax.Array
    rr_i: jax.Array
    rr_d: jax.Array
    rr_imax: jax.Array
    yr_p: jax.Array
    yr_i: jax.Array
    yr_imax: jax.Array
    dterm_hz: jax.Array

    TUNABLE = ("xy_p", "z_p", "vxy_p", "vxy_i", "vxy_d", "vz_p", "vz_i", "att_rp_p", "att_y_p",
               "rr_p", "rr_i", "rr_d", "yr_p", "yr_i")

    @classmethod
    def default(cls, dtype=None):
        f = lambda v: as_float(v, dtype)  # noqa: E731
        d2r = jnp.pi / 180.0
        return cls(xy_p=f(0.95), z_p=f(1.0), vel_xy_max=f(12.0), vel_up_max=f(3.0), vel_dn_max=f(1.5),
                   vxy_p=f(1.8), vxy_i=f(0.4), vxy_d=f(0.2), vz_p=f(4.0), vz_i=f(2.0), vz_d=f(0.0),
                   thr_min=f(0.12), thr_max=f(1.0), tilt_max=f(45.0 * d2r),
                   att_rp_p=f(6.5), att_y_p=f(2.8), yaw_weight=f(0.4),
                   rate_rp_max=f(220.0 * d2r), rate_y_max=f(200.0 * d2r),
                   rr_p=f(0.15), rr_i=f(0.2), rr_d=f(0.003), rr_imax=f(0.3),
                   yr_p=f(0.2), yr_i=f(0.1), yr_imax=f(0.3), dterm_hz=f(30.0))


@pytree
class PX4State:
    """Heading set-point, velocity and rate integrators, last measured velocity and rate and
    their filtered derivatives (PX4 differentiates the measurement, not the error)."""

    psi_d: jax.Array
    i_vel: jax.Array
    i_rate: jax.Array
    v_prev: jax.Array
    a_filt: jax.Array
    w_prev: jax.Array
    dw_filt: jax.Array


def px4_init(cfg, gains: PX4Gains, info, x0, ref0) -> PX4State:
    z3 = jnp.zeros_like(x0.vel_w)
    return PX4State(psi_d=initial_yaw(x0.quat), i_vel=z3, i_rate=z3, v_prev=x0.vel_w, a_filt=z3,
                    w_prev=x0.omega_b, dw_filt=z3)


def px4_step(cfg, g: PX4Gains, info, s: PX4State, x, ref, t):
    dt = cfg.dt
    dtype = x.vel_w.dtype
    e3 = jnp.array([0.0, 0.0, 1.0], dtype)
    grav = info.g

    # PositionControl::_positionControl: P on position, feed-forward velocity, limits.
    pe = ref.pos - x.pos_w
    v_sp = jnp.stack([g.xy_p, g.xy_p, g.z_p]) * pe + ref.vel
    v_sp = jnp.concatenate([limit_norm(v_sp[:2], g.vel_xy_max),
                            jnp.clip(v_sp[2], -g.vel_up_max, g.vel_dn_max)[None]])

    # _velocityControl: PID in acceleration units, D on the measured acceleration.
    ve = v_sp - x.vel_w
    a_filt = lowpass(s.a_filt, (x.vel_w - s.v_prev) / dt, dt, g.dterm_hz)
    kp = jnp.stack([g.vxy_p, g.vxy_p, g.vz_p])
    ki = jnp.stack([g.vxy_i, g.vxy_i, g.vz_i])
    kd = jnp.stack([g.vxy_d, g.vxy_d, g.vz_d])
    a_sp = ref.acc + kp * ve + s.i_vel - kd * a_filt

    # Normalised thrust vector (NED, up is -z): thr = (a_sp - g e3) hover / g.
    hover = grav / (info.kt0 * info.u_max[0])
    thr = (a_sp - grav * e3) * (hover / grav)
    # Vertical thrust priority, then the tilt and the total-thrust limits on the horizontal part.
    thr_z = jnp.clip(thr[2], -g.thr_max, -g.thr_min)
    xy_room = sqrt_pos(g.thr_max ** 2 - thr_z ** 2)               # 0 at full vertical thrust, finite gradient
    xy_max = jnp.minimum(xy_room, -thr_z * jnp.tan(g.tilt_max))
    thr_xy = limit_norm(thr[:2], xy_max)
    thr_l = jnp.concatenate([thr_xy, thr_z[None]])

    # Anti-windup: vertical integrator frozen while the thrust saturates in the error's direction;
    # horizontal by tracking the limited acceleration (PX4's arw on the velocity error).
    a_lim_xy = thr_xy * (grav / hover)
    arw = jnp.where(g.vxy_p > 0, (a_sp[:2] - a_lim_xy) / g.vxy_p, 0.0)
    e_int = jnp.concatenate([ve[:2] - arw, ve[2:]])
    sat_z = ((thr[2] <= -g.thr_max) & (ve[2] < 0)) | ((thr[2] >= -g.thr_min) & (ve[2] > 0))
    i_vel = s.i_vel + dt * ki * e_int
    i_vel = i_vel.at[2].set(jnp.where(sat_z, s.i_vel[2], i_vel[2]))

    # Attitude set-point from the thrust vector and the heading (bodyzToAttitude).
    n_thr = safe_norm(thr_l)                                   # >= thr_min > 0
    b3_des = -thr_l / n_thr
    q_des = thrust_to_quat(b3_des, s.psi_d)
    psi_next = s.psi_d + dt * ref.yaw_rate
    u_t = n_thr * info.u_max[0]

    # AttitudeControl::update: reduced attitude, yaw weight, P on 2 sign(q_w) q_v.
    qd = reduced_attitude_target(x.quat, q_des, g.yaw_weight)
    qe = quat.mul(quat.conj(x.quat), qd)
    sgn = jnp.where(qe[0] >= 0, 1.0, -1.0)
    eq = 2.0 * sgn * qe[1:]
    w_sp = jnp.stack([g.att_rp_p, g.att_rp_p, g.att_y_p]) * eq
    # Yaw-rate feed-forward about the earth z axis, expressed in the body frame.
    w_sp = w_sp + quat.rotate_inv(x.quat, ref.yaw_rate * e3)
    w_max = jnp.stack([g.rate_rp_max, g.rate_rp_max, g.rate_y_max])
    w_sp = jnp.clip(w_sp, -w_max, w_max)

    # RateControl::update: PID, D on the filtered measured angular acceleration.
    ew = w_sp - x.omega_b
    dw = lowpass(s.dw_filt, (x.omega_b - s.w_prev) / dt, dt, g.dterm_hz)
    rp = jnp.stack([g.rr_p, g.rr_p, g.yr_p])
    rd = jnp.stack([g.rr_d, g.rr_d, 0.0 * g.yr_p])
    torque = rp * ew + s.i_rate - rd * dw
    u, k_rp, k_y = thrust_priority_mix(u_t, torque * info.u_max[1:], info.u_min, info.u_max)
    sat = jnp.stack([k_rp < 1, k_rp < 1, k_y < 1])
    ri = jnp.stack([g.rr_i, g.rr_i, g.yr_i])
    rimax = jnp.stack([g.rr_imax, g.rr_imax, g.yr_imax])
    i_rate = pid_integrate(s.i_rate, ew, ri, dt, rimax, freeze=sat)

    nxt = PX4State(psi_d=psi_next, i_vel=i_vel, i_rate=i_rate, v_prev=x.vel_w, a_filt=a_filt,
                   w_prev=x.omega_b, dw_filt=dw)
    diag = {"q_d": qd, "omega_d": w_sp, "a_cmd": a_sp, "mix_scale": jnp.stack([k_rp, k_y])}
    return u, nxt, diag


register_controller(
    ControllerSpec(
        "px4",
        px4_init,
        px4_step,
        PX4Gains,
        tunable=PX4Gains.TUNABLE,
        description="PX4-style cascade: P-PID position/velocity, reduced attitude, rate PID",
    )
)
