"""The closed loop of one sample: one step, and the rollout over time (``lax.scan``).

One closed-loop step:

    reference(t) -> controller(measured state, controller state, gains, nominal coeffs)
                 -> saturation (Eq. 10) -> motor commands (Eq. 11) -> motor lag (Eq. 68)
                 -> plant dynamics + disturbances (Eq. 1, 8, 64-67), integrated over dt

The controller is sampled every ``dt`` and its output held (zero-order hold) while the plant is
integrated over the same dt by the configured ``Integrator`` (RK4 by default); quaternions are
renormalised after each step. A sample whose state leaves the valid region
(``SimConfig.diverge_*``) or stops being finite, or whose controller receives or commands a
non-finite value, is flagged and frozen from then on, so it can never turn a batch statistic
into NaN.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from . import remat
from .controllers import ControllerInfo
from .disturbances import steady_gust_wind, turbulence_wind
from .integrators import get_integrator
from .model import plant_derivative, saturate
from .numerics import dot_last, sum_last
from .references import ref_eval
from .scenarios import Scenario
from .sensors import sensor_init, sensor_update
from .tracing import fewer_collections
from .types import Log, PlantState, SimConfig, pytree
from .validation import canonical, controller_spec, resolved, validate_config, validate_gains

__all__ = ["rollout", "rollout_impl", "rollout_vjp", "closed_loop_step", "step_record", "initial_carry", "LoopCarry",
           "stage_winds", "exogenous", "all_finite"]


def stage_winds(t, dist, dt, method: str = "rk4"):
    """The earth-frame wind at the step's distinct integrator stage times (``Integrator.stage_times``:
    RK4 t, t + dt/2, t + dt; Heun t, t + dt; Euler t), each evaluated once (not once per stage).
    Dryden turbulence is held over
    the step at its value at t: its band ends near 20 V/L ~ 20 rad/s << 1/dt, and one n-cosine
    sum per step instead of one per stage is most of its cost."""
    turb = turbulence_wind(t, dist) if dist.turb_amp.shape[-2] > 0 else 0.0   # static: shape
    return tuple(steady_gust_wind(tt, dist) + turb for tt in get_integrator(method).stage_times(t, dt))


def exogenous(cfg: SimConfig, sc: Scenario, k, after=None):
    """What step k needs from outside the loop: (t = k dt, the reference sample at t, the winds
    at the step's stage times). Independent of the state, so the rollout computes it one step
    ahead and carries it: XLA's CPU fusion otherwise copies each sine of the gust and the
    reference into every fusion that reads it (docs/performance.md, "Why the engine is shaped so").

    after: a boolean the previous step computed last (its divergence flag), or None. t is then
    ``t + 0 * after``, the same value, computed after it: every read of the carried inputs of step
    k - 1 then precedes the computation of step k's, and XLA writes them into the loop state in
    place instead of copying both (docs/performance.md, "The carried inputs written in place")."""
    dtype = sc.x0.vel_w.dtype
    t = jnp.asarray(k, dtype) * jnp.asarray(cfg.dt, dtype)
    if after is not None:                   # t >= 0, so t + 0 is t bit for bit
        t = t + jnp.asarray(after, dtype) * jnp.asarray(0, dtype)
    return t, ref_eval(sc.ref, t), stage_winds(t, sc.dist, jnp.asarray(cfg.dt, dtype), cfg.integrator)


def _tree_select(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def all_finite(tree):
    """True iff every floating element of ``tree`` is finite, as one scalar test: x * 0 is 0 for
    every finite x (however large) and NaN for inf or NaN, so the sum of all of them is finite
    iff every element is. Elementwise adds over short axes fuse into the step's neighbouring
    kernels, where one ``all(isfinite)`` reduction per leaf was a kernel each."""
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


def _observe_and_command(cfg: SimConfig, gains, sc: Scenario, carry: LoopCarry, k, exo):
    """The part of step k that reads the carry and no plant integration: the exogenous inputs,
    the measurement, the controller's command and next state, and the step's record."""
    spec = controller_spec(cfg)
    x, cs, div = carry.plant, carry.ctrl, carry.diverged
    t, ref, winds = exogenous(cfg, sc, k) if exo is None else exo
    if sc.sensors is None:
        x_meas, buf = x, None
    else:                                                              # what the controller sees
        buf, x_meas = sensor_update(sc.sensors, carry.sensor, x, k)
    u_c, cs_next, diag = spec.step(cfg, gains, ControllerInfo.from_scenario(sc), cs, x_meas, ref, t)
    u = saturate(u_c, sc.plant.u_min, sc.plant.u_max)                  # Eq. (10)
    inv = jnp.asarray(False) if carry.invalid is None else carry.invalid
    finite_or_0 = lambda v: jnp.where(jnp.isfinite(v), v, jnp.zeros_like(v))  # noqa: E731  (the log stays finite)
    rec = Log(t=t, state=x, ref_pos=finite_or_0(ref.pos), ref_vel=finite_or_0(ref.vel), u_cmd=finite_or_0(u_c),
              u_sat=finite_or_0(u), ctrl=diag, diverged=div, diverged_t=div, invalid=inv)
    return (t, ref, winds), x_meas, buf, u_c, u, cs_next, rec


def step_record(cfg: SimConfig, gains, sc: Scenario, carry: LoopCarry, k, exo=None) -> Log:
    """The record ``closed_loop_step`` returns for step k, without the step: what it holds (the
    values at t, before the step) depends on the carry and the controller only, not on the plant's
    integration, so a rollout computes it at a logged step's carry and runs the steps unrecorded."""
    return _observe_and_command(cfg, gains, sc, carry, k, exo)[-1]


def closed_loop_step(cfg: SimConfig, gains, sc: Scenario, carry: LoopCarry, k, exo=None):
    """One closed-loop step at t = k dt for one sample.

    exo: ``exogenous(cfg, sc, k)`` if the caller has it (computed here otherwise). Returns
    (next ``LoopCarry``, the step's record: a one-row ``Log`` of the values at time t, before the
    step, whose ``diverged`` and ``diverged_t`` are both the flag at t; ``step_record`` alone). The
    controller is given ``ControllerInfo.from_scenario(sc)``, never the true plant.
    """
    x, cs, div = carry.plant, carry.ctrl, carry.diverged
    dtype = x.vel_w.dtype
    (t, ref, winds), x_meas, buf, u_c, u, cs_next, rec = _observe_and_command(cfg, gains, sc, carry, k, exo)

    def f(tt, xx, wind):
        return plant_derivative(tt, xx, u, sc.plant, sc.dist, cfg.com_model, cfg.motor_clip, wind, sc.faults)

    x_next = get_integrator(cfg.integrator).step(f, t, x, jnp.asarray(cfg.dt, dtype), winds)
    # A non-finite reference, measurement or command (a user's reference that turns NaN) flags
    # the sample like a divergence: some laws map NaN inputs to finite commands and fly on.
    bad_in = ~all_finite((ref.pos, ref.vel, ref.acc, ref.yaw_rate, x_meas, u_c))
    bad = bad_in | ~(all_finite(x_next) & all_finite(cs_next))
    sq = lambda v: dot_last(v, v)  # noqa: E731   (squared norms against squared limits)
    bad |= sq(jnp.where(bad, 0.0, x_next.pos_w - ref.pos)) > cfg.diverge_pos_error ** 2
    bad |= sq(jnp.where(bad, 0.0, x_next.vel_w)) > cfg.diverge_speed ** 2
    bad |= sq(jnp.where(bad, 0.0, x_next.omega_b)) > cfg.diverge_rate ** 2
    div_next = div | bad
    x_next = _tree_select(div_next, x, x_next)
    cs_next = _tree_select(div_next, cs, cs_next)
    inv_next = rec.invalid | (bad_in & ~div)
    if buf is not None:
        buf = _tree_select(div_next, carry.sensor, buf)
    return LoopCarry(plant=x_next, ctrl=cs_next, diverged=div_next, sensor=buf, invalid=inv_next), rec


def initial_carry(cfg: SimConfig, gains, sc: Scenario):
    """(the ``LoopCarry`` at t = 0, ``exogenous(cfg, sc, 0)``) for one sample: the plant at
    ``sc.x0``, the sensor buffer filled with its first measurement, the controller initialised on
    that measurement and the reference at t = 0, no flag set."""
    exo0 = exogenous(cfg, sc, jnp.asarray(0, jnp.int32))
    if sc.sensors is None:
        buf0, x0_meas = None, sc.x0
    else:
        buf0 = sensor_init(sc.sensors, sc.x0)
        x0_meas = jax.tree_util.tree_map(lambda b: b[0], buf0)
    cs0 = controller_spec(cfg).init(cfg, gains, ControllerInfo.from_scenario(sc), x0_meas, exo0[1])
    return LoopCarry(plant=sc.x0, ctrl=cs0, diverged=jnp.asarray(False), sensor=buf0,
                     invalid=jnp.asarray(False)), exo0


def rollout_impl(cfg: SimConfig, gains, sc: Scenario) -> Log:
    """The rollout of one sample, unjitted and unchecked (``rollout`` checks, resolves and jits
    it; the batching vmaps it; ``memory`` traces it for the log's size)."""
    L = cfg.log_every
    n_blocks = cfg.n_steps // L
    carry0 = initial_carry(cfg, gains, sc)

    def step(carry_exo, k):
        carry, exo = carry_exo
        carry, rec = closed_loop_step(cfg, gains, sc, carry, k, exo)
        return (carry, exogenous(cfg, sc, k + 1, after=carry.diverged)), rec

    def steps(carry_exo, k0, n):                    # n unrecorded steps from step k0
        return jax.lax.fori_loop(0, n, lambda i, c: step(c, k0 + i)[0], carry_exo)

    if not cfg.remat and L > 1:
        # Forward runs: n_blocks + 1 blocks, each the record of its first step from the carry
        # (step_record: the controller, no plant), then a loop over the block's L steps whose
        # records XLA removes with everything only they need (the diagnostics). The step is traced
        # and compiled once (docs/performance.md, "The record from the carry"). The last block is
        # the final row at t = duration, its steps skipped.
        def block(carry_exo, kb):
            rec = step_record(cfg, gains, sc, carry_exo[0], kb * L, carry_exo[1])
            new = jax.lax.cond(kb == n_blocks, lambda c: c, lambda c: steps(c, kb * L, L), carry_exo)
            return new, rec

        carry, r = jax.lax.scan(block, carry0, jnp.arange(n_blocks + 1, dtype=jnp.int32))
        return r.replace(diverged=carry[0].diverged, invalid=carry[0].invalid)

    def block(carry, kb):
        k0 = kb * L
        if L == 1:
            return step(carry, k0)
        # Gradients (remat): one loop over the L steps that keeps the first step's record. Its
        # record from the carry instead (as the forward runs) made the fused gradient 1.19x slower.
        rec0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype),
                                      jax.eval_shape(lambda c: step_record(cfg, gains, sc, c[0], k0, c[1]), carry))

        def body(i, c):
            carry, rec = c
            carry, r = step(carry, k0 + i)
            return carry, jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, a, b), r, rec)

        return jax.lax.fori_loop(0, L, body, (carry, rec0))

    carry, recs = jax.lax.scan(jax.checkpoint(block) if cfg.remat else block, carry0,
                               jnp.arange(n_blocks, dtype=jnp.int32))
    # The final row, at t = duration: the controller's output there, no further step.
    last = step_record(cfg, gains, sc, carry[0], jnp.asarray(cfg.n_steps, jnp.int32), carry[1])
    r = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]], 0), recs, last)
    return r.replace(diverged=carry[0].diverged, invalid=carry[0].invalid)


def _record_used(recs, log_used):
    """The indices of the records' floating leaves whose Log leaves ``log_used`` marks (the
    records have the Log's structure); None for all."""
    if log_used is None:
        return None
    leaves = jax.tree_util.tree_leaves(recs)
    if len(leaves) != len(log_used):
        raise ValueError(f"log_used has {len(log_used)} entries for a Log of {len(leaves)} leaves")
    return [i for i, (x, u) in enumerate(zip(leaves, log_used, strict=True))
            if u and jnp.issubdtype(x.dtype, jnp.inexact)]


def rollout_vjp(cfg: SimConfig, gains, sc: Scenario):
    """(the Log of ``rollout_impl(cfg, gains, sc)``, pullback): reverse mode with respect to the
    gains by checkpointed blocks of ``cfg.log_every`` steps (``ftcjax.remat.blocks_vjp``; the
    schedule of ``SimConfig.remat``), the scenario held fixed. ``pullback(ct_log)`` takes the
    Log's cotangent (float0 at its integer and boolean leaves, as ``jax.vjp`` gives) and returns
    the gains' cotangent; ``pullback(ct_log, log_used)`` with, for each leaf of the Log
    (``jax.tree_util.tree_leaves`` order), whether its cotangent may be nonzero: the per-step
    derivatives of the others are then not computed. Unjitted and unchecked, like
    ``rollout_impl``; the tuner's gradient."""
    L = cfg.log_every
    n_blocks = cfg.n_steps // L

    def step(g, carry_exo, k):
        carry, exo = carry_exo
        carry, rec = closed_loop_step(cfg, g, sc, carry, k, exo)
        return (carry, exogenous(cfg, sc, k + 1, after=carry.diverged)), rec

    def assemble(recs, carry, g):
        # The final row, at t = duration, as rollout_impl adds it.
        last = step_record(cfg, g, sc, carry[0], jnp.asarray(cfg.n_steps, jnp.int32), carry[1])
        r = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]], 0), recs, last)
        return r.replace(diverged=carry[0].diverged, invalid=carry[0].invalid)

    carry0, init_vjp = jax.vjp(lambda g: initial_carry(cfg, g, sc), gains)
    (carry, recs), blocks_pullback = remat.blocks_vjp(step, gains, carry0, n_blocks, L)
    log, assemble_vjp = jax.vjp(assemble, recs, carry, gains)

    def pullback(ct_log, log_used=None):
        ct_recs, ct_carry, ct_g = assemble_vjp(ct_log)
        ct_g_steps, ct_carry0 = blocks_pullback(ct_carry, ct_recs, _record_used(recs, log_used))
        (ct_g_init,) = init_vjp(ct_carry0)
        return jax.tree_util.tree_map(lambda a, b, c: a if a.dtype == jax.dtypes.float0 else a + b + c,
                                      ct_g, ct_g_steps, ct_g_init)

    return log, pullback


rollout_jit = jax.jit(rollout_impl, static_argnums=0)   # compiled per (cfg, shapes); rollout calls it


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
    validate_gains(cfg, gains, 0)
    scenario.validate(0)
    gains, scenario = canonical(gains, scenario)
    with fewer_collections():           # a first call traces (ftcjax.tracing)
        return rollout_jit(resolved(cfg), gains, scenario)
