"""Scenario sampling for Monte Carlo sweeps and gain tuning (one sampler, shared by both).

``sample_scenarios(seed, n, base, ranges)`` draws n scenarios around a base scenario (e.g.
``Scenario.case2()``): wind speed, direction and onset; a sinusoidal gust; Dryden turbulence;
the centre-of-mass offset; the true plant away from the nominal coefficients (mass, inertia,
k_f, k_q, motor time constant multipliers); and initial position, velocity and attitude errors.
Sample i is drawn from ``fold_in(PRNGKey(seed), i)``, so it depends only on (seed, i, base,
ranges): the same on any device count, in any chunking, and a sample can be regenerated alone
(``start``, ``n``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import quaternion as quat
from .faults import FaultParams
from .scenarios import Scenario, first_rows
from .sensors import SensorParams
from .turbulence import dryden_components, low_altitude

__all__ = ["ScenarioRanges", "sample_scenarios", "PARAM_NAMES"]

PARAM_NAMES = ("wind_speed", "wind_dir", "wind_onset", "gust_amp", "gust_freq", "W20",
               "com_x", "com_y", "com_z", "mass", "Jxx", "Jyy", "Jzz", "kf", "kq", "Tr",
               "dpx", "dpy", "dpz", "dvx", "dvy", "dvz", "roll0", "pitch0", "yaw0",
               "pos_noise", "vel_noise", "att_noise", "rate_noise", "delay", "fault_motor", "fault_eff", "fault_onset")


def _pair(name, v, lo_ok=None):
    v = tuple(float(x) for x in v)
    if len(v) != 2 or not (v[0] <= v[1]) or not all(math.isfinite(x) for x in v):
        raise ValueError(f"ScenarioRanges.{name} must be a finite (low, high) pair with low <= high, got {v}")
    if lo_ok is not None and v[0] < lo_ok:
        raise ValueError(f"ScenarioRanges.{name} must be >= {lo_ok}, got {v}")
    return v


@dataclasses.dataclass(frozen=True)
class ScenarioRanges:
    """Uniform ranges (low, high) of every sampled quantity; static (hashable) configuration.

    wind_speed (m/s), wind_dir (rad, azimuth from north/x toward east/y), wind_onset (s): the
    step of Eq. (65) with sampled magnitude, direction and time. gust_amp (m/s), gust_freq
    (rad/s): a horizontal sinusoidal gust along the wind direction, random phase.
    W20 (m/s): Dryden turbulence, MIL-F-8785C low altitude at the reference altitude (``h``, m),
    advected at the mean wind speed (at least 1 m/s); ``n_turb`` cosines per axis (0: off).
    com (m): each CoM offset component uniform in [-com_i, com_i].
    mass, inertia (each axis independently), kf, kq, Tr: multipliers of the base plant's values.
    pos0 (m), vel0 (m/s): each component uniform in [-x_i, x_i]; att0 (rad): roll, pitch, yaw.
    Sensors (``sensors.SensorParams``; all zero: none, the controller sees the true state):
    pos_noise (m), vel_noise (m/s), att_noise (rad), rate_noise (rad/s): the standard deviation,
    uniform in the range, the same on the three axes; pos_bias, vel_bias, att_bias, rate_bias:
    each component uniform in [-b_i, b_i]; delay: whole steps, uniform over the integers of the
    range (the buffer is its upper end). Faults (``faults.FaultParams``): with probability
    fault_prob one motor (uniformly chosen) keeps an effectiveness uniform in fault_eff from an
    onset uniform in fault_onset (s); fault_prob = 0: healthy plants.
    """

    wind_speed: tuple = (0.0, 8.0)
    wind_dir: tuple = (0.0, 2 * math.pi)
    wind_onset: tuple = (2.0, 12.0)
    gust_amp: tuple = (0.0, 1.0)
    gust_freq: tuple = (0.5, 3.0)
    W20: tuple = (0.0, 7.7)
    h: float = 5.0
    n_turb: int = 16
    com: tuple = (0.04, 0.04, 0.01)
    mass: tuple = (0.85, 1.15)
    inertia: tuple = (0.8, 1.2)
    kf: tuple = (0.9, 1.1)
    kq: tuple = (0.8, 1.2)
    Tr: tuple = (0.6, 1.6)
    pos0: tuple = (0.5, 0.5, 0.5)
    vel0: tuple = (0.5, 0.5, 0.5)
    att0: tuple = (0.2, 0.2, 0.5)
    pos_noise: tuple = (0.0, 0.0)
    vel_noise: tuple = (0.0, 0.0)
    att_noise: tuple = (0.0, 0.0)
    rate_noise: tuple = (0.0, 0.0)
    pos_bias: tuple = (0.0, 0.0, 0.0)
    vel_bias: tuple = (0.0, 0.0, 0.0)
    att_bias: tuple = (0.0, 0.0, 0.0)
    rate_bias: tuple = (0.0, 0.0, 0.0)
    delay: tuple = (0, 0)
    fault_prob: float = 0.0
    fault_eff: tuple = (0.5, 1.0)
    fault_onset: tuple = (5.0, 15.0)

    @property
    def has_sensors(self):
        """Whether the sampled scenarios carry a sensor model (any range not zero)."""
        return any(max(abs(x) for x in getattr(self, n)) > 0 for n in _SENSOR_FIELDS)

    @classmethod
    def sensing(cls, noise=1.0, delay=(0, 0), **kw):
        """``paper()`` with sensor imperfections at ``noise`` times a typical motion-capture + IMU
        level (position 5 mm, velocity 2 cm/s, attitude 0.2 deg, rate 0.01 rad/s standard
        deviations, uniform between zero and that), biases up to a fifth of it, and ``delay``
        whole steps."""
        f = float(noise)
        return dataclasses.replace(cls(), pos_noise=(0.0, 5e-3 * f), vel_noise=(0.0, 0.02 * f),
                                   att_noise=(0.0, 3.5e-3 * f), rate_noise=(0.0, 0.01 * f),
                                   pos_bias=(1e-3 * f,) * 3, vel_bias=(4e-3 * f,) * 3, att_bias=(7e-4 * f,) * 3,
                                   rate_bias=(2e-3 * f,) * 3, delay=tuple(int(d) for d in delay), **kw)

    @classmethod
    def paper(cls):
        """The default ranges, around the paper's Section V settings: wind up to 8 m/s (the paper:
        7.1 m/s) from any direction with onset in [2, 12] s (the paper: 8 s); gusts up to 1 m/s;
        Dryden turbulence up to 'light' (W20 = 15 kt = 7.7 m/s) at 5 m; CoM offsets up to 4 cm
        (the paper: 3 cm); mass +-15 %, inertia +-20 %, k_f +-10 %, k_q +-20 %, motor time
        constant x0.6-1.6 (these stack on the plant's own ~10 % mismatch with the nominal
        coefficients); initial errors up to 0.5 m, 0.5 m/s, 0.2 rad roll/pitch, 0.5 rad yaw."""
        return cls()

    @classmethod
    def none(cls):
        """Every range collapsed to the base scenario (no randomness): wind, gusts, turbulence,
        CoM offset and initial errors zero; multipliers one."""
        z, o = (0.0, 0.0), (1.0, 1.0)
        return cls(wind_speed=z, wind_dir=z, wind_onset=z, gust_amp=z, gust_freq=z, W20=z, n_turb=0,
                   com=(0.0, 0.0, 0.0), mass=o, inertia=o, kf=o, kq=o, Tr=o, pos0=(0.0, 0.0, 0.0),
                   vel0=(0.0, 0.0, 0.0), att0=(0.0, 0.0, 0.0))

    def validate(self):
        for name in ("wind_dir", "wind_onset", "gust_freq"):
            _pair(name, getattr(self, name))
        for name in ("wind_speed", "gust_amp", "W20"):
            _pair(name, getattr(self, name), 0.0)
        for name in ("mass", "inertia", "kf", "kq", "Tr"):
            v = _pair(name, getattr(self, name))
            if v[0] <= 0:
                raise ValueError(f"ScenarioRanges.{name} multipliers must be > 0, got {v}")
        for name in ("com", "pos0", "vel0", "att0"):
            v = tuple(getattr(self, name))
            if len(v) != 3 or any((not math.isfinite(x)) or x < 0 for x in v):
                raise ValueError(f"ScenarioRanges.{name} must be three finite values >= 0, got {v}")
        if max(self.att0[:2]) >= math.pi / 2:
            raise ValueError(f"ScenarioRanges.att0 roll/pitch must be < pi/2, got {self.att0}")
        if not (isinstance(self.n_turb, int) and 0 <= self.n_turb <= 512):
            raise ValueError(f"ScenarioRanges.n_turb must be an int in [0, 512], got {self.n_turb!r}")
        if not self.h > 0:
            raise ValueError(f"ScenarioRanges.h must be > 0 m, got {self.h}")
        for name in ("pos_noise", "vel_noise", "att_noise", "rate_noise"):
            _pair(name, getattr(self, name), 0.0)
        for name in ("pos_bias", "vel_bias", "att_bias", "rate_bias"):
            v = tuple(getattr(self, name))
            if len(v) != 3 or any((not math.isfinite(x)) or x < 0 for x in v):
                raise ValueError(f"ScenarioRanges.{name} must be three finite values >= 0, got {v}")
        d = tuple(self.delay)
        if len(d) != 2 or not all(isinstance(x, int) for x in d) or not 0 <= d[0] <= d[1] <= 1000:
            raise ValueError(f"ScenarioRanges.delay must be two ints 0 <= low <= high <= 1000 (steps), got {d}")
        if not 0.0 <= self.fault_prob <= 1.0:
            raise ValueError(f"ScenarioRanges.fault_prob must be in [0, 1], got {self.fault_prob}")
        e = _pair("fault_eff", self.fault_eff, 0.0)
        if e[1] > 1.0:
            raise ValueError(f"ScenarioRanges.fault_eff must lie in [0, 1], got {e}")
        _pair("fault_onset", self.fault_onset)
        return self


_SENSOR_FIELDS = ("pos_noise", "vel_noise", "att_noise", "rate_noise", "pos_bias", "vel_bias", "att_bias",
                  "rate_bias", "delay")


def _u(key, lohi, shape=()):
    lo, hi = lohi
    return jax.random.uniform(key, shape, minval=lo, maxval=hi) if hi > lo else jnp.full(shape, lo)


def _sample_one(key, base: Scenario, r: ScenarioRanges):
    dtype = base.dtype
    ks = jax.random.split(key, 16)
    speed, wdir = _u(ks[0], r.wind_speed), _u(ks[1], r.wind_dir)
    onset = _u(ks[2], r.wind_onset)
    gamp, gfreq = _u(ks[3], r.gust_amp), _u(ks[4], r.gust_freq)
    gphase = jax.random.uniform(ks[5], (), minval=0.0, maxval=2 * math.pi)
    W20 = _u(ks[6], r.W20)
    com = jnp.asarray(r.com) * jax.random.uniform(ks[7], (3,), minval=-1.0, maxval=1.0)
    mass = _u(ks[8], r.mass)
    inert = _u(ks[9], r.inertia, (3,))
    kf, kq, Tr = (_u(k, v) for k, v in zip(jax.random.split(ks[10], 3), (r.kf, r.kq, r.Tr), strict=True))
    dp = jnp.asarray(r.pos0) * jax.random.uniform(ks[11], (3,), minval=-1.0, maxval=1.0)
    dv = jnp.asarray(r.vel0) * jax.random.uniform(ks[12], (3,), minval=-1.0, maxval=1.0)
    att = jnp.asarray(r.att0) * jax.random.uniform(ks[13], (3,), minval=-1.0, maxval=1.0)

    c, s = jnp.cos(wdir), jnp.sin(wdir)
    along = jnp.stack([c, s, jnp.zeros_like(c)])
    d0 = base.dist
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    dist = d0.replace(wind_w=cast(speed * along), t_wind=cast(onset), gust_amp=cast(gamp * along),
                      gust_freq=cast(jnp.full(3, gfreq)), gust_phase=cast(jnp.full(3, gphase)),
                      P_C=cast(com))
    if r.n_turb > 0:
        sig, L = low_altitude(r.h, W20)
        amp, freq, ph = dryden_components(ks[14], sig, L, jnp.maximum(speed, 1.0), n=r.n_turb)
        D = jnp.stack([along, jnp.stack([-s, c, jnp.zeros_like(c)]), jnp.asarray([0.0, 0.0, 1.0])], axis=1)
        dist = dist.replace(turb_amp=cast(amp), turb_freq=cast(freq), turb_phase=cast(ph), turb_dir=cast(D))
    p0 = base.plant
    plant = p0.replace(m=cast(p0.m * mass), J=cast(p0.J * inert), kf=cast(p0.kf * kf),
                       kq=cast(p0.kq * kq), Tr=cast(p0.Tr * Tr))
    q0 = quat.mul(base.x0.quat, quat.from_euler(cast(att)))
    x0 = base.x0.replace(pos_w=cast(base.x0.pos_w + dp), vel_w=cast(base.x0.vel_w + dv), quat=cast(q0),
                         u_a=cast(jnp.full((4,), 0.25) * plant.hover_throttle))
    sc = base.replace(plant=plant, dist=dist, x0=x0)
    # sensors and faults draw from the last of the 16 keys, so that the draws above are unchanged
    kk = jax.random.split(ks[15], 10)
    z = jnp.zeros(())
    sens = (z, z, z, z, z)
    if r.has_sensors:
        stds = [
            _u(k, getattr(r, n))
            for k, n in zip(kk[:4], ("pos_noise", "vel_noise", "att_noise", "rate_noise"), strict=True)
        ]
        biases = [jnp.asarray(getattr(r, n)) * jax.random.uniform(k, (3,), minval=-1.0, maxval=1.0)
                  for k, n in zip(kk[4:8], ("pos_bias", "vel_bias", "att_bias", "rate_bias"), strict=True)]
        lo, hi = r.delay
        delay = jax.random.randint(kk[8], (), lo, hi + 1) if hi > lo else jnp.asarray(lo, jnp.int32)
        sc = sc.replace(sensors=SensorParams(
            pos_std=cast(jnp.full(3, stds[0])), vel_std=cast(jnp.full(3, stds[1])), att_std=cast(jnp.full(3, stds[2])),
            rate_std=cast(jnp.full(3, stds[3])), pos_bias=cast(biases[0]), vel_bias=cast(biases[1]),
            att_bias=cast(biases[2]), rate_bias=cast(biases[3]), delay=jnp.asarray(delay, jnp.int32),
            key=jax.random.fold_in(kk[9], 1), buffer=int(hi)))
        sens = (stds[0], stds[1], stds[2], stds[3], delay.astype(dtype))
    fault = (jnp.asarray(-1.0), jnp.asarray(1.0), jnp.asarray(0.0))
    if r.fault_prob > 0:
        kf1, kf2, kf3, kf4 = jax.random.split(jax.random.fold_in(kk[9], 2), 4)
        has = jax.random.uniform(kf1) < r.fault_prob
        motor = jax.random.randint(kf2, (), 0, 4)
        eff = _u(kf3, r.fault_eff)
        t_on = _u(kf4, r.fault_onset)
        e4 = jnp.where(has & (jnp.arange(4) == motor), eff, 1.0)
        sc = sc.replace(faults=FaultParams(effectiveness=cast(e4), onset=cast(t_on)))
        fault = (jnp.where(has, motor, -1).astype(dtype), jnp.where(has, eff, 1.0), jnp.where(has, t_on, 0.0))
    params = jnp.concatenate([jnp.stack([speed, wdir, onset, gamp, gfreq, W20]), com,
                              jnp.stack([mass]), inert, jnp.stack([kf, kq, Tr]), dp, dv, att,
                              jnp.stack([jnp.asarray(x, dtype) for x in sens + fault])]).astype(dtype)
    return sc, params


@jax.jit
def _indices_keys(seed, idx):
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(idx)


def _sample_impl(keys, base, r):
    return jax.vmap(lambda k: _sample_one(k, base, r))(keys)


_sample_jit = jax.jit(_sample_impl, static_argnums=2)


def draw_size(n: int) -> int:
    """How many samples one draw of ``n`` computes: the next power of two from 8 to 4,096, above
    that the next multiple of 4,096. Sample i depends only on (seed, base, ranges, i), so drawing
    a few more and keeping the first n changes nothing; it lets every n of a bucket share one
    compiled program (each batch size would otherwise compile its own, ~2 s on a CPU)."""
    if n <= 8:
        return 8
    if n <= 4096:
        return 1 << (n - 1).bit_length()
    return -(-n // 4096) * 4096


def sample_scenarios(seed: int, n: int, base: Scenario | None = None, ranges: ScenarioRanges | None = None,
                     start: int = 0):
    """Samples ``start .. start+n-1`` of the stream (seed, base, ranges).

    Returns (scenarios, params): a batched ``Scenario`` (leading axis n) and an (n, len(PARAM_NAMES)) array of
    the sampled quantities, columns ``PARAM_NAMES`` (multipliers for the plant, absolute values
    otherwise). ``base`` defaults to ``Scenario.case2()`` (its dtype is kept), ``ranges`` to
    ``ScenarioRanges.paper()``."""
    if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2 ** 31):
        raise ValueError(f"seed must be an int in [0, 2**31), got {seed!r}")
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if not (isinstance(start, (int, np.integer)) and start >= 0):
        raise ValueError(f"start must be an int >= 0, got {start!r}")
    base = Scenario.case2() if base is None else base
    ranges = ScenarioRanges.paper() if ranges is None else ranges
    if not isinstance(ranges, ScenarioRanges):
        raise TypeError(f"ranges must be ScenarioRanges, got {type(ranges).__name__}")
    ranges.validate()
    base.validate()
    m = draw_size(int(n))
    keys = _indices_keys(int(seed), jnp.arange(start, start + m, dtype=jnp.uint32))
    out = _sample_jit(keys, base, ranges)
    return out if m == n else first_rows(out, int(n))
