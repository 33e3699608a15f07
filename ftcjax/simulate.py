"""The closed-loop engine: one step, the rollout over time (``lax.scan``), batched (``vmap``)
and sharded over devices (``jax.sharding``) along the sample axis.

One closed-loop step, for one sample (design.md, "The data flow"):

    reference(t) -> controller(measured state, controller state, gains, nominal coeffs)
                 -> saturation (Eq. 10) -> motor commands (Eq. 11) -> motor lag (Eq. 68)
                 -> plant dynamics + disturbances (Eq. 1, 8, 64-67), integrated over dt

The controller is sampled every ``dt`` and its output held (zero-order hold) while the plant is
integrated with RK4 (default) or forward Euler over the same dt; quaternions are renormalised
after each step. A sample whose state leaves the valid region (``SimConfig.diverge_*``) or stops
being finite is flagged and frozen from then on, so it can never turn a batch statistic into NaN.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import quaternion as quat
from .controllers import CONTROLLERS, ControllerInfo, get_controller
from .disturbances import COM_MODELS, steady_gust_wind, turbulence_wind
from .model import plant_derivative, saturate
from .numerics import dot_last, sum_last
from .references import ref_eval
from .scenarios import Scenario, batch_size
from .sensors import sensor_init, sensor_update
from .types import Log, PlantState, SimConfig, is_concrete, pytree, tree_cast

__all__ = ["rollout", "rollout_batch", "validate_config", "integrate", "closed_loop_step", "LoopCarry",
           "stage_winds", "exogenous",
           "sample_mesh", "shard_samples", "INTEGRATORS", "resolve_micro_batch", "MICRO_BATCH_SIZES"]

INTEGRATORS = ("rk4", "heun", "euler")


# --------------------------------------------------------------------------------------------
# Validation at the API boundary (before anything is traced).

def validate_config(cfg: SimConfig) -> SimConfig:
    """Raise ValueError naming the offending field and its valid range."""
    if not isinstance(cfg, SimConfig):
        raise ValueError(f"cfg must be a SimConfig, got {type(cfg).__name__}")
    if not (isinstance(cfg.dt, (int, float)) and not isinstance(cfg.dt, bool) and math.isfinite(cfg.dt) and cfg.dt > 0):
        raise ValueError(f"SimConfig.dt must be a finite number > 0 (seconds), got {cfg.dt!r}")
    if not (isinstance(cfg.duration, (int, float)) and math.isfinite(cfg.duration) and cfg.duration > 0):
        raise ValueError(f"SimConfig.duration must be a finite number > 0 (seconds), got {cfg.duration!r}")
    n = cfg.duration / cfg.dt
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ValueError(f"SimConfig.duration must be a whole multiple of dt; got duration={cfg.duration}, "
                         f"dt={cfg.dt} (ratio {n})")
    if not (isinstance(cfg.log_every, int) and cfg.log_every >= 1):
        raise ValueError(f"SimConfig.log_every must be an int >= 1, got {cfg.log_every!r}")
    if cfg.n_steps % cfg.log_every:
        raise ValueError(f"SimConfig.log_every must divide the number of steps {cfg.n_steps}, "
                         f"got {cfg.log_every}")
    if cfg.integrator not in INTEGRATORS:
        raise ValueError(f"SimConfig.integrator must be one of {INTEGRATORS}, got {cfg.integrator!r}")
    if cfg.controller not in CONTROLLERS:
        raise ValueError(f"SimConfig.controller must be one of {sorted(CONTROLLERS)}, got {cfg.controller!r}")
    if cfg.com_model not in COM_MODELS:
        raise ValueError(f"SimConfig.com_model must be one of {COM_MODELS}, got {cfg.com_model!r}")
    if cfg.f_chi_t_sign not in (1, -1):
        raise ValueError(f"SimConfig.f_chi_t_sign must be +1 or -1, got {cfg.f_chi_t_sign!r}")
    for name in ("sign_eps", "aux_eps"):
        v = getattr(cfg, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"SimConfig.{name} must be a finite number >= 0 (0 = exact), got {v!r}")
    if not (isinstance(cfg.aux_grad_clip, (int, float)) and cfg.aux_grad_clip >= 0):
        raise ValueError(f"SimConfig.aux_grad_clip must be a number >= 0 (0 = off), got {cfg.aux_grad_clip!r}")
    for name in ("diverge_pos_error", "diverge_speed", "diverge_rate"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(cfg, name)!r}")
    return cfg


def _validate_gains(cfg, gains, nb):
    spec = get_controller(cfg.controller)
    if not isinstance(gains, spec.gains_cls):
        raise ValueError(f"gains must be a {spec.gains_cls.__name__} for controller {cfg.controller!r}, "
                         f"got {type(gains).__name__}")
    gains.validate(nb)


def _check_dtypes(gains, scenario):
    dts = {jnp.asarray(l).dtype for l in jax.tree_util.tree_leaves((gains, scenario))
           if jnp.issubdtype(jnp.asarray(l).dtype, jnp.floating)}
    if len(dts) > 1:
        raise ValueError(f"gains and scenario must share one floating dtype, got {sorted(map(str, dts))}; "
                         "use ftcjax.tree_cast")


def _canonical(gains, scenario):
    """Check that gains and scenario share one float dtype, and drop weak types (a Python-float
    leaf such as ``jnp.asarray(5.0)`` would otherwise make jit compile again)."""
    _check_dtypes(gains, scenario)
    dtype = jnp.asarray(scenario.x0.pos_w).dtype
    return tree_cast((gains, scenario), dtype)


# --------------------------------------------------------------------------------------------
# Integration.

def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def integrate(f, t, x: PlantState, dt, method: str = "rk4", stage_inputs=None) -> PlantState:
    """One fixed step of ``dx/dt = f(t, x)`` (classical RK4, Heun's second-order trapezoid, or
    forward Euler: 4, 2 and 1 evaluations), quaternion renormalised.

    stage_inputs: optional values precomputed at the step's distinct stage times (Euler: ``(at
    t,)``; Heun: ``(at t, at t + dt)``; RK4: ``(at t, at t + dt/2, at t + dt)``), passed as
    ``f(t, x, value)``.
    """
    if stage_inputs is None:
        g = lambda tt, xx, i: f(tt, xx)  # noqa: E731
    else:
        g = lambda tt, xx, i: f(tt, xx, stage_inputs[i])  # noqa: E731
    if method == "euler":
        x1 = _axpy(dt, g(t, x, 0), x)
    elif method == "heun":
        k1 = g(t, x, 0)
        k2 = g(t + dt, _axpy(dt, k1, x), 1)
        x1 = _axpy(dt, jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), k1, k2), x)
    elif method == "rk4":
        k1 = g(t, x, 0)
        k2 = g(t + 0.5 * dt, _axpy(0.5 * dt, k1, x), 1)
        k3 = g(t + 0.5 * dt, _axpy(0.5 * dt, k2, x), 1)
        k4 = g(t + dt, _axpy(dt, k3, x), 2)
        incr = jax.tree_util.tree_map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) / 6.0, k1, k2, k3, k4)
        x1 = _axpy(dt, incr, x)
    else:
        raise ValueError(f"method must be one of {INTEGRATORS}, got {method!r}")
    return x1.replace(quat=quat.normalize(x1.quat))


# --------------------------------------------------------------------------------------------
# The closed loop.

def stage_winds(t, dist, dt, method: str = "rk4"):
    """The earth-frame wind at the step's distinct integrator stage times (RK4: t, t + dt/2,
    t + dt; Heun: t, t + dt; Euler: t), each evaluated once (not once per stage). Dryden turbulence is held over
    the step at its value at t: its band ends near 20 V/L ~ 20 rad/s << 1/dt, and one n-cosine
    sum per step instead of one per stage is most of its cost."""
    turb = turbulence_wind(t, dist) if dist.turb_amp.shape[-2] > 0 else 0.0   # static: shape
    times = {"euler": (t,), "heun": (t, t + dt)}.get(method, (t, t + 0.5 * dt, t + dt))
    return tuple(steady_gust_wind(tt, dist) + turb for tt in times)


def exogenous(cfg: SimConfig, sc: Scenario, k):
    """What step k needs from outside the loop: (t = k dt, the reference sample at t, the winds
    at the step's stage times). Independent of the state, so the rollout computes it one step
    ahead and carries it: XLA's CPU fusion otherwise copies each sine of the gust and the
    reference into every fusion that reads it (measured: 65 sines per sample-step instead of 11)."""
    dtype = sc.x0.vel_w.dtype
    t = jnp.asarray(k, dtype) * jnp.asarray(cfg.dt, dtype)
    return t, ref_eval(sc.ref, t), stage_winds(t, sc.dist, jnp.asarray(cfg.dt, dtype), cfg.integrator)


def _tree_select(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _all_finite(tree):
    """True iff every floating element of ``tree`` is finite, as one scalar test: x * 0 is 0 for
    every finite x (however large) and NaN for inf or NaN, so the sum of all of them is finite
    iff every element is. Elementwise adds over short axes fuse into the step's neighbouring
    kernels, where one ``all(isfinite)`` reduction per leaf was a kernel each (13 per step)."""
    zs = [_sum_all(l * 0) for l in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(l.dtype, jnp.floating)]
    if not zs:
        return jnp.asarray(True)
    return jnp.isfinite(functools.reduce(jnp.add, zs))


def _sum_all(x):
    while x.ndim:
        x = sum_last(x)
    return x


@pytree
class LoopCarry:
    """What the closed loop carries from step to step, for one sample: the true plant state,
    the controller's state, the divergence flag, the sensor model's buffer of past
    measurements (None without a sensor model), and whether the divergence came from a
    non-finite input (None is read as False)."""

    plant: PlantState
    ctrl: Any
    diverged: jax.Array
    sensor: Any = None
    invalid: Any = None


def closed_loop_step(cfg: SimConfig, gains, sc: Scenario, carry: LoopCarry, k, exo=None):
    """One closed-loop step at t = k dt for one sample.

    exo: ``exogenous(cfg, sc, k)`` if the caller has it (computed here otherwise). Returns
    (next ``LoopCarry``, the step's record: a one-row ``Log`` of the values at time t, before the
    step, whose ``diverged`` and ``diverged_t`` are both the flag at t). The controller is given
    ``ControllerInfo.from_scenario(sc)``, never the true plant.
    """
    spec = get_controller(cfg.controller)
    x, cs, div = carry.plant, carry.ctrl, carry.diverged
    dtype = x.vel_w.dtype
    t, ref, winds = exogenous(cfg, sc, k) if exo is None else exo
    if sc.sensors is None:
        x_meas, buf = x, None
    else:                                                              # what the controller sees
        buf, x_meas = sensor_update(sc.sensors, carry.sensor, x, k)
    u_c, cs_next, diag = spec.step(cfg, gains, ControllerInfo.from_scenario(sc), cs, x_meas, ref, t)
    u = saturate(u_c, sc.plant.u_min, sc.plant.u_max)                  # Eq. (10)

    def f(tt, xx, wind):
        return plant_derivative(tt, xx, u, sc.plant, sc.dist, cfg.com_model, cfg.motor_clip, wind, sc.faults)

    x_next = integrate(f, t, x, jnp.asarray(cfg.dt, dtype), cfg.integrator, winds)
    # A non-finite reference, measurement or command (a user's reference that turns NaN) flags
    # the sample like a divergence: some laws map NaN inputs to finite commands and fly on.
    bad_in = ~_all_finite((ref.pos, ref.vel, ref.acc, ref.yaw_rate, x_meas, u_c))
    bad = bad_in | ~(_all_finite(x_next) & _all_finite(cs_next))
    sq = lambda v: dot_last(v, v)  # noqa: E731   (squared norms against squared limits)
    bad |= sq(jnp.where(bad, 0.0, x_next.pos_w - ref.pos)) > cfg.diverge_pos_error ** 2
    bad |= sq(jnp.where(bad, 0.0, x_next.vel_w)) > cfg.diverge_speed ** 2
    bad |= sq(jnp.where(bad, 0.0, x_next.omega_b)) > cfg.diverge_rate ** 2
    div_next = div | bad
    x_next = _tree_select(div_next, x, x_next)
    cs_next = _tree_select(div_next, cs, cs_next)
    inv = jnp.asarray(False) if carry.invalid is None else carry.invalid
    inv_next = inv | (bad_in & ~div)
    finite_or_0 = lambda v: jnp.where(jnp.isfinite(v), v, jnp.zeros_like(v))  # noqa: E731  (the log stays finite)
    rec = Log(t=t, state=x, ref_pos=finite_or_0(ref.pos), ref_vel=finite_or_0(ref.vel), u_cmd=finite_or_0(u_c),
              u_sat=finite_or_0(u), ctrl=diag, diverged=div, diverged_t=div, invalid=inv)
    if buf is not None:
        buf = _tree_select(div_next, carry.sensor, buf)
    return LoopCarry(plant=x_next, ctrl=cs_next, diverged=div_next, sensor=buf, invalid=inv_next), rec


def _rollout_impl(cfg: SimConfig, gains, sc: Scenario) -> Log:
    spec = get_controller(cfg.controller)
    L = cfg.log_every
    n_blocks = cfg.n_steps // L
    exo0 = exogenous(cfg, sc, jnp.asarray(0, jnp.int32))
    if sc.sensors is None:
        buf0, x0_meas = None, sc.x0
    else:
        buf0 = sensor_init(sc.sensors, sc.x0)
        x0_meas = jax.tree_util.tree_map(lambda b: b[0], buf0)
    cs0 = spec.init(cfg, gains, ControllerInfo.from_scenario(sc), x0_meas, exo0[1])
    carry0 = (LoopCarry(plant=sc.x0, ctrl=cs0, diverged=jnp.asarray(False), sensor=buf0,
                        invalid=jnp.asarray(False)), exo0)

    def step(carry_exo, k):
        carry, exo = carry_exo
        carry, rec = closed_loop_step(cfg, gains, sc, carry, k, exo)
        return (carry, exogenous(cfg, sc, k + 1)), rec

    def block(carry, kb):
        k0 = kb * L
        if L == 1:
            return step(carry, k0)
        if not cfg.remat:
            # Forward runs: the first step (recorded) peeled off the loop over the others, whose
            # records XLA then removes with everything only they need (diagnostics).
            carry, rec = step(carry, k0)
            return jax.lax.fori_loop(1, L, lambda i, c: step(c, k0 + i)[0], carry), rec
        # Gradients (remat): one loop over the L steps that keeps the first step's record, so the
        # step is traced, compiled and differentiated once, not twice (gradient compile 76 s ->
        # 50 s, the same run time; in a forward run the kept records would cost ~10-15 %).
        rec0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype),
                                      jax.eval_shape(lambda c: step(c, k0)[1], carry))

        def body(i, c):
            carry, rec = c
            carry, r = step(carry, k0 + i)
            return carry, jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, a, b), r, rec)

        return jax.lax.fori_loop(0, L, body, (carry, rec0))

    if cfg.remat:
        block = jax.checkpoint(block)
    carry, recs = jax.lax.scan(block, carry0, jnp.arange(n_blocks, dtype=jnp.int32))
    # The final row, at t = duration: the controller's output there, no further step.
    _, last = closed_loop_step(cfg, gains, sc, carry[0], jnp.asarray(cfg.n_steps, jnp.int32), carry[1])
    r = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]], 0), recs, last)
    return r.replace(diverged=carry[0].diverged, invalid=carry[0].invalid)


_rollout_jit = jax.jit(_rollout_impl, static_argnums=0)


def _batch_local(cfg, gains, scenarios, gains_batched, micro_batch):
    """vmap over samples, in groups of ``micro_batch`` (``lax.map`` over groups)."""
    in_axes = (0 if gains_batched else None, 0)
    f = jax.vmap(functools.partial(_rollout_impl, cfg), in_axes=in_axes)
    if not micro_batch:
        return f(gains, scenarios)
    B = batch_size(scenarios)
    split = lambda x: x.reshape((B // micro_batch, micro_batch) + x.shape[1:])  # noqa: E731
    s2 = jax.tree_util.tree_map(split, scenarios)
    if gains_batched:
        out = jax.lax.map(lambda gs: f(*gs), (jax.tree_util.tree_map(split, gains), s2))
    else:
        out = jax.lax.map(lambda ss: f(gains, ss), s2)
    return jax.tree_util.tree_map(lambda x: x.reshape((B,) + x.shape[2:]), out)


@functools.partial(jax.jit, static_argnums=(0, 3, 4, 5))
def _rollout_batch_jit(cfg, gains, scenarios, gains_batched, micro_batch, mesh):
    local = functools.partial(_batch_local, cfg, gains_batched=gains_batched, micro_batch=micro_batch)
    if mesh is None:
        return local(gains, scenarios)
    spec = PartitionSpec("samples")
    sharded = jax.shard_map(local, mesh=mesh, in_specs=(spec if gains_batched else PartitionSpec(), spec),
                            out_specs=spec, check_vma=False)
    return sharded(gains, scenarios)


def rollout(cfg: SimConfig, gains, scenario: Scenario) -> Log:
    """Simulate one sample. Jitted (``cfg`` static); differentiable w.r.t. gains and scenario.

    Args:
      cfg: static SimConfig.
      gains: the controller's gains pytree (``Gains`` for the paper's variants).
      scenario: one Scenario (no sample axis).
    Returns:
      Log with time on axis 0, ``cfg.n_log`` rows.
    """
    validate_config(cfg)
    _validate_gains(cfg, gains, 0)
    scenario.validate(0)
    gains, scenario = _canonical(gains, scenario)
    return _rollout_jit(cfg, gains, scenario)


# --------------------------------------------------------------------------------------------
# Devices.

def sample_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"samples"`` over all (or the given) devices, every host included."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs, ("samples",))


def shard_samples(tree, mesh: Mesh | None = None):
    """Place a batched pytree with its leading axis split over the mesh.

    Works on one host and on many (``jax.distributed.initialize()``): every process passes the
    same full batch (e.g. drawn from the same seed) and keeps only its devices' slices. The
    leading axis must be a multiple of the device count.
    """
    mesh = sample_mesh() if mesh is None else mesh

    def put(x):
        x = np.asarray(x)
        sh = NamedSharding(mesh, PartitionSpec("samples", *([None] * (x.ndim - 1))))
        return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _pad(tree, n_to):
    def pad(x):
        x = jnp.asarray(x)
        extra = n_to - x.shape[0]
        return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, 0)], 0)

    return jax.tree_util.tree_map(pad, tree)


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return multihost_utils.process_allgather(tree, tiled=True)
    return tree


DEFAULT_MICRO_BATCH = "auto"
MICRO_BATCH_SIZES = (512, 256, 128, 64)   # "auto" on a CPU: the largest that pads by <= 1/8
_AUTO_MAX_PADDING = 0.125


def resolve_micro_batch(micro_batch, batch: int, devices: int, platform: str | None = None) -> int:
    """The vectorised group size ``rollout_batch`` uses for ``batch`` samples on ``devices``
    devices (0 = one vmap over each device's whole share).

    An int is returned as given (checked); ``None`` means 0. ``"auto"``: 0 on an accelerator
    (one vmap keeps a GPU busy; groups run one after another); on a CPU the largest of
    ``MICRO_BATCH_SIZES`` whose padding of the batch (to a multiple of size x devices) adds at
    most 1/8 of it, else 64. Larger groups amortise XLA's per-kernel cost (~170 kernels per step):
    on 2 CPU devices, B = 4096, groups of 512 ran ~1.4x faster than groups of 64
    (docs/performance.md)."""
    if micro_batch is None:
        return 0
    if isinstance(micro_batch, str):
        if micro_batch != "auto":
            raise ValueError(f"micro_batch must be an int >= 0, None or 'auto', got {micro_batch!r}")
        platform = jax.devices()[0].platform if platform is None else platform
        if platform != "cpu":
            return 0
        for size in MICRO_BATCH_SIZES:
            unit = size * devices
            padded = -(-batch // unit) * unit
            if padded - batch <= _AUTO_MAX_PADDING * batch:
                return size
        return MICRO_BATCH_SIZES[-1]
    if isinstance(micro_batch, bool) or not (isinstance(micro_batch, int) and micro_batch >= 0):
        raise ValueError(f"micro_batch must be an int >= 0, None or 'auto', got {micro_batch!r}")
    return int(micro_batch)


def rollout_batch(cfg: SimConfig, gains, scenarios: Scenario, *, gains_batched: bool = False,
                  shard: bool = True, micro_batch: int | str | None = DEFAULT_MICRO_BATCH) -> Log:
    """Simulate a batch of scenarios (leading sample axis on every leaf), ``vmap`` over samples.

    Args:
      cfg: static SimConfig.
      gains: one gain set shared by every sample, or (``gains_batched=True``) one per sample.
      scenarios: a batched Scenario (``ftcjax.stack``).
      shard: split the sample axis over all devices when there are several.
      micro_batch: samples are simulated in vectorised groups of this size (``lax.map`` over
        groups on each device). With an int, a sample's result depends only on its own inputs
        and its position modulo ``micro_batch``, never on the batch size or the device count:
        the same inputs give bitwise-identical results sharded or not, in one chunk or many.
        (XLA's CPU vectorisation otherwise changes round-off with the batch layout, and the
        paper's sliding-mode observers amplify round-off.) ``0`` or ``None``: one vmap over the
        whole per-device batch (reproducible only to round-off). ``"auto"`` (default): the
        size ``resolve_micro_batch`` picks from the batch size, device count and platform
        (groups of up to 512 on a CPU, one vmap on an accelerator); results are then bitwise
        reproducible for the same batch size and devices; pass an int to make them independent
        of those too.
      The batch is padded (with copies of its last sample) to a multiple of
      ``micro_batch x devices`` and trimmed afterwards.
    Returns:
      Log with every field of shape (B, n_log, ...).
    """
    validate_config(cfg)
    if gains_batched:
        try:
            batch_size(gains)
        except ValueError:
            raise ValueError("gains_batched=True needs one gain set per sample: a leading sample axis on every "
                             "gains leaf (ftcjax.stack([gains, ...])); for one gain set shared by every "
                             "sample, pass gains_batched=False") from None
    _validate_gains(cfg, gains, 1 if gains_batched else 0)
    scenarios.validate(1)
    gains, scenarios = _canonical(gains, scenarios)
    B = batch_size(scenarios)
    if gains_batched and batch_size(gains) != B:
        raise ValueError(f"gains has {batch_size(gains)} samples but scenarios has {B}")
    n_dev = jax.device_count() if shard else 1
    micro_batch = resolve_micro_batch(micro_batch, B, n_dev)
    unit = n_dev * (micro_batch or 1)
    Bp = -(-B // unit) * unit
    if Bp != B:
        scenarios = _pad(scenarios, Bp)
        gains = _pad(gains, Bp) if gains_batched else gains
    # The same per-device program runs on one device or many (shard_map over a 1-device mesh
    # too), so that results do not depend on the device count.
    # Without micro-batching on one device: a plain vmap, which also lets jit partition the batch
    # by the sharding its inputs already carry (e.g. inside a user's jitted gradient).
    mesh = sample_mesh(jax.devices()[:n_dev]) if (micro_batch or n_dev > 1) else None
    # Inside a user's jit or grad (traced inputs) the shard_map alone splits the batch; the
    # placement of concrete inputs and the gather of the outputs happen only outside.
    traced = any(not is_concrete(l) for l in jax.tree_util.tree_leaves((gains, scenarios)))
    if not traced:                  # refuse a log that cannot fit before anything is allocated
        from .memory import check_log_memory
        check_log_memory(cfg, gains, scenarios, Bp, gains_batched)
    if n_dev > 1 and not traced:
        scenarios = shard_samples(scenarios, mesh)
        gains = shard_samples(gains, mesh) if gains_batched else gains
    out = _rollout_batch_jit(cfg, gains, scenarios, gains_batched, micro_batch or 0, mesh)
    if n_dev > 1 and not traced:
        out = _to_host(out)
        if Bp != B:
            # Trim the padding on the host, shard by shard: slicing the sharded arrays would be a
            # second multi-device program (an all-gather), and XLA's CPU collectives can deadlock
            # when the host's threads are oversubscribed (seen: a sweep hung at 0 % CPU).
            return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[:B]), out)
    return jax.tree_util.tree_map(lambda a: a[:B], out) if Bp != B else out
