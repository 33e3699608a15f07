"""The tuner as composable pieces with one update path.

    tuner = Tuner(controller="proposed", objective=Objective(cvar=0.9),
                  optimizer=optax.lion(3e-3), constraint=Constraint(bounds="full_envelope"))
    state = init(tuner, gains0, batch)         # restores an infeasible start, then jits
    state, info = step(state, batch)           # compiled pieces; info is a StepInfo (NamedTuple)

``Tuner`` is static (hashable): the controller, the training ``SimConfig`` and ``surrogate`` (the
controller's own training options, applied through ``ControllerSpec.configure``), the ``Objective``
(``tuning.objective``: mean or CVaR, crashes counted), the gradient ``estimator``
(``tuning.estimators``: per-sample reverse or forward mode with the robust clip, or antithetic
ES), any optax ``optimizer``, the stability ``Constraint`` (the controller's declared constraint
at a bound set, kept >= floor by ``tuning.projection.projected`` around the optimizer) and the
monotone-descent check. ``TuneState`` is a pytree whose static part is the ``Tuner``.

One step, the same for every estimator, run as a host loop over compiled programs (``step``): the
estimate, the projected proposal, the descent check's trials and the bookkeeping. The descent
check's rollout is ``train_loss``, the very program ``init`` compiles for the starting loss, so
the forward program is compiled once per run, and a step whose estimate was unusable or whose
candidate was refused spends no rollout on checking an unchanged theta. Pass ``profile={}`` to
``step`` to have the seconds of each piece.

1. the estimate (loss at theta on the batch, gradient); a non-finite estimate leaves theta and
   the optimizer's state unchanged (counted, ``state.nonfinite``);
2. the optimizer's update, projected onto {constraint >= floor} (a candidate the projection cannot
   make feasible is refused: theta and the optimizer's state unchanged, counted);
3. monotone descent (``Descent.steps > 0``): the step, times the state's trust ``scale``, is
   halved (and projected again) until the training loss does not rise by more than
   ``Descent.tol`` (relative); if no halving does, the step is rejected (counted), the optimizer
   restarts from its initial state and ``scale`` continues below the last halving (else the same
   batch would give the same rejected step again); an accepted step at alpha sets ``scale`` to
   min(1, 2 alpha). The loss counts crashed flights, so a step that crashes one more training
   flight is refused here.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

import ftcjax
from ftcjax import trace_cache, warming
from ftcjax.types import pytree, static_field

from .costs import (  # noqa: F401  (the costs the step runs; public names re-exported)
    Bound,
    _bound,
    _programs_tuner,
    _projection,
    _smallest_constraint,
    _soft_smallest,
    loss_fn,
    parametrization,
    sample_costs,
    stability_constraint,
    train_loss,
)
from .estimators import Estimate
from .mixture import Mixture
from .projection import accept, initial_state, restore, unprojected
from .tuner import TRAIN_SIM, TRAIN_SURROGATE, Constraint, Descent, Tuner, adam  # noqa: F401  (the static description)

__all__ = [
    "Tuner",
    "Constraint",
    "Descent",
    "TuneState",
    "StepInfo",
    "adam",
    "init",
    "step",
    "gains_of",
    "parametrization",
    "stability_constraint",
    "sample_costs",
    "loss_fn",
    "train_loss",
    "state_template",
    "Bound",
    "TRAIN_SIM",
    "TRAIN_SURROGATE",
]

@pytree
class TuneState:
    """theta: (n,) parameters (``parametrization``); base: the starting gains (the untuned fields
    and the dtype); opt: the projected optimizer's state (``ProjectedState``); key: PRNG key;
    evals: batch rollouts spent; steps; rejected (no halving kept the loss down), nonfinite
    (unusable estimates): counters; loss: the training loss at theta (on the last batch);
    smallest: the least constraint value at theta (+inf without one); scale: the descent check's
    trust factor (module docstring). Refused steps are counted in ``opt.refused``."""

    theta: jax.Array
    base: Any
    opt: Any
    key: jax.Array
    evals: jax.Array
    steps: jax.Array
    rejected: jax.Array
    nonfinite: jax.Array
    loss: jax.Array
    smallest: jax.Array
    scale: jax.Array
    tuner: Tuner = static_field(Tuner())

    @property
    def refused(self):
        return self.opt.refused

    @property
    def feasible(self):
        c = self.tuner.active_constraint
        return jnp.asarray(True) if c is None else self.smallest >= c.floor


class StepInfo(NamedTuple):
    """What one step did. loss: training loss at the old theta; new_loss: at the new theta; rmse,
    n_diverged: mean RMSE of the non-crashed training samples and the crashed count at the old
    theta; grad_norm, robust_grad_norm: the exact and the used gradient; clipped_samples; finite;
    smallest: least constraint at the new theta; projected, proj_dist, proj_iters: the
    projection of the optimizer's candidate; refused; rejected; backtracks (halvings); scale: the
    trust factor after the step."""

    loss: jax.Array
    new_loss: jax.Array
    rmse: jax.Array
    n_diverged: jax.Array
    grad_norm: jax.Array
    robust_grad_norm: jax.Array
    clipped_samples: jax.Array
    finite: jax.Array
    smallest: jax.Array
    projected: jax.Array
    proj_dist: jax.Array
    proj_iters: jax.Array
    refused: jax.Array
    rejected: jax.Array
    backtracks: jax.Array
    scale: jax.Array


@functools.partial(jax.jit, static_argnums=0)
def _init_state(tuner: Tuner, gains0, theta, loss, seed, smallest):
    """The starting state; ``smallest`` is theta's least constraint (from ``restore``; +inf without
    a constraint), so the constraint is not compiled again here."""
    opt = initial_state(tuner.optimizer.init(theta), smallest, theta.dtype)
    i0 = jnp.asarray(0, jnp.int32)
    return TuneState(theta=theta, base=gains0, opt=opt, key=jax.random.PRNGKey(seed + 7), evals=i0, steps=i0,
                     rejected=i0, nonfinite=i0, loss=loss, smallest=opt.smallest, scale=jnp.ones((), theta.dtype),
                     tuner=tuner)


def _check_gains(tuner, gains0):
    spec = tuner.spec
    if not isinstance(gains0, spec.gains_cls):
        raise TypeError(f"gains0 must be {spec.gains_cls.__name__} for controller {tuner.controller!r}, "
                        f"got {type(gains0).__name__}")
    gains0.validate()
    return parametrization(tuner, gains0)           # the checks of the tuned values, eagerly


def _check_batch(batch):
    """The batch's checks of ``rollout_batch`` (shapes, finite plant parameters named by field),
    eagerly, before anything is traced."""
    if not isinstance(batch, (ftcjax.Scenario, Mixture)):
        raise TypeError(f"batch must be a Scenario batch (ftcjax.sampling.sample_scenarios) or a tuning.Mixture, "
                        f"got {type(batch).__name__}")
    batch.validate(1)


def _placed_like(x, batch):
    """x (a pytree) replicated over the mesh the batch is sharded on (as every later theta is, being an output
    of programs that read the state), so that ``train_loss`` compiles once, not once for the
    single-device theta of ``init`` and again for the steps'."""
    sh = getattr(jax.tree_util.tree_leaves(batch)[0], "sharding", None)
    if isinstance(sh, NamedSharding):
        return jax.device_put(x, NamedSharding(sh.mesh, PartitionSpec()))
    return x


def init(tuner: Tuner, gains0, batch, seed: int = 0) -> TuneState:
    """The starting state at ``gains0``, restored onto the feasible set when it violates the
    constraint (``tuning.projection.restore``: the projection, else the ascent of
    ``ftcjax.stability.nearest_feasible``; ``RestoreError`` names what to change if neither
    reaches it), the optimizer's state, the PRNG key (seed + 7), and the training loss there on
    ``batch`` (``train_loss``, the program the descent check reuses)."""
    if not isinstance(tuner, Tuner):
        raise TypeError(f"tuner must be a Tuner, got {type(tuner).__name__}")
    if not (isinstance(seed, int) and 0 <= seed < 2 ** 31 - 8):
        raise ValueError(f"seed must be an int in [0, 2**31 - 8), got {seed!r}")
    par = _check_gains(tuner, gains0)
    _check_batch(batch)
    theta = par.to_theta(gains0)            # its shape and placement: known before the restore moves it
    _warm_first_step(tuner, *_placed_like((jnp.asarray(theta), gains0), batch), jnp.asarray(seed, jnp.uint32), batch)
    try:
        bound, smallest = _bound(tuner, gains0), float("inf")
        if bound is not None:
            spec, c = tuner.spec, tuner.active_constraint
            theta, smallest, _ = restore(
                bound.values, theta, bound.floor, cmin=functools.partial(_smallest_constraint, spec, c, gains0),
                proj=lambda x, n: _projection(spec, c, gains0, x, jnp.asarray(n, jnp.int32))[:2],
                ascent=functools.partial(_soft_smallest, spec, c, gains0))
        theta, gains0 = _placed_like((jnp.asarray(theta), gains0), batch)
        loss = train_loss(tuner, gains0, theta, batch)
    except BaseException:           # no step will follow (RestoreError, an interrupt): stop what was warmed
        for p in (_estimate, _projection):
            p.drop_warming()
        raise
    return _init_state(tuner, gains0, theta, loss, jnp.asarray(seed, jnp.uint32), jnp.asarray(smallest, theta.dtype))


def _warm_first_step(tuner, theta, gains0, seed, batch):
    """Start compiling the first step's gradient and projection in the background (``ftcjax.warming``)
    while ``init`` restores theta and computes the training loss, with the arguments ``step`` will
    pass (the starting state placed as ``step`` places it; theta stands for the candidate)."""
    if not warming.enabled():
        return
    zero = jnp.zeros((), theta.dtype)
    st = _placed_like(_init_state(tuner, gains0, theta, zero, seed, zero), batch)
    _estimate.warm(tuner, st.base, st.theta, st.key, batch)
    c = tuner.active_constraint
    if c is not None:
        _projection.warm(tuner.spec, c, st.base, st.theta, jnp.asarray(c.iters, jnp.int32))


def state_template(tuner: Tuner, gains0, batch):
    """The TuneState's shapes and dtypes (for loading a checkpoint), without running anything."""
    par = _check_gains(tuner, gains0)
    dtype = jnp.asarray(par.to_theta(gains0)).dtype
    theta = jax.ShapeDtypeStruct((len(par.names),), dtype)
    scalar = jax.ShapeDtypeStruct((), dtype)
    return jax.eval_shape(lambda th, l, sm: _init_state(tuner, gains0, th, l, jnp.asarray(0, jnp.uint32), sm),
                          theta, scalar, scalar)


# -- one step, as a host loop over compiled pieces (module docstring)

@functools.partial(trace_cache.program, static_argnums=0, canonical=_programs_tuner)
def _estimate(tuner: Tuner, base, theta, key, batch):
    """The estimator's (loss, gradient) at theta, and the next PRNG key."""
    key, sub = jax.random.split(key)
    costs = functools.partial(sample_costs, tuner, base)
    return key, tuner.estimator(costs, theta, batch, sub, tuner.objective, _bound(tuner, base))


def _keep(new, old, c):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), new, old)


@functools.partial(jax.jit, static_argnums=0)
def _inner_update(tuner: Tuner, state: TuneState, est: Estimate):
    """The wrapped optimizer's update from the usable gradient (zero for an unusable estimate)."""
    grad = jnp.where(est.finite, est.grad, jnp.zeros_like(est.grad))
    u, inner_new = tuner.optimizer.update(grad, state.opt.inner, state.theta)
    return grad, u, inner_new, state.theta + u


def _project_point(tuner: Tuner, base, x):
    """``projection.project`` of x onto {constraint >= floor} (``costs._projection``, the one
    program of the proposal, every descent trial and ``restore``). (point, values, updates used)."""
    c = tuner.active_constraint
    return _projection(tuner.spec, c, base, x, jnp.asarray(c.iters, jnp.int32))


@functools.partial(jax.jit, static_argnums=0)
def _accept(tuner: Tuner, state: TuneState, est: Estimate, inner, projection):
    """The projected optimizer's new state (``projection.accept``; a non-finite estimate leaves
    both states unchanged) and the proposal: (grad used, optimizer state, refused, moved,
    candidate, least constraint there)."""
    grad, u, inner_new, cand = inner
    bound = _bound(tuner, state.base)
    if bound is None:
        updates, opt_new = unprojected(u, inner_new, state.opt)
    else:
        updates, opt_new = accept(state.opt, inner_new, state.theta, cand, projection, bound.floor)
    opt_new = _keep(opt_new, state.opt, est.finite)
    refused = est.finite & (opt_new.refused > state.opt.refused)
    moved = est.finite & ~refused
    cand = jnp.where(moved, state.theta + updates, state.theta)
    smallest = jnp.where(moved, opt_new.smallest, state.smallest)
    return grad, opt_new, refused, moved, cand, smallest


def _propose(state: TuneState, est: Estimate, timer):
    t = state.tuner
    inner = timer("propose", _inner_update, t, state, est)
    projection = None
    if t.active_constraint is not None:
        projection = timer("projection", _project_point, t, state.base, inner[3])
    return timer("propose", _accept, t, state, est, inner, projection)


@functools.partial(jax.jit, static_argnums=0)
def _trial_point(tuner: Tuner, theta_old, cand, scale, k):
    """The descent check's k-th trial point theta_old + scale 2^-k (cand - theta_old)."""
    return theta_old + scale * jnp.asarray(0.5, theta_old.dtype) ** k * (cand - theta_old)


def _trial(state, cand, k, smallest, timer):
    """The k-th trial point, projected again: (point, constraint met, least constraint there)."""
    t = state.tuner
    x = timer("descent_point", _trial_point, t, state.theta, cand, state.scale, jnp.asarray(k, jnp.int32))
    if t.active_constraint is None:
        return x, jnp.asarray(True), smallest
    x, c, _ = timer("descent_projection", _project_point, t, state.base, x)
    return x, jnp.min(c) >= t.active_constraint.floor, jnp.min(c)


def _descend(state, batch, cand, est_loss, smallest, timer):
    """The first alpha in scale (1, 1/2, ...) whose point, projected again, has a finite training
    loss at most loss (1 + tol). Returns (x, loss there, found, halvings, smallest there)."""
    t = state.tuner
    bound_loss = est_loss + t.descent.tol * jnp.abs(est_loss)
    for k in range(t.descent.steps):
        x, ok, sm = _trial(state, cand, k, smallest, timer)
        lx = timer("descent_rollout", train_loss, t, state.base, x, batch)
        if bool(ok & jnp.isfinite(lx) & (lx <= bound_loss)):
            return x, lx, jnp.asarray(True), jnp.asarray(k, jnp.int32), sm
    return x, lx, jnp.asarray(False), jnp.asarray(t.descent.steps - 1, jnp.int32), sm


@functools.partial(jax.jit, static_argnums=0)
def _finish(tuner: Tuner, state: TuneState, est: Estimate, key, proposal, descent):
    grad, opt_new, refused, moved, cand, smallest = proposal
    new_loss, backtracks, rejected, scale, theta = est.loss, jnp.asarray(0, jnp.int32), jnp.asarray(False), \
        state.scale, cand
    if descent is not None:
        x, lx, found, backtracks, sm = descent
        half = jnp.asarray(0.5, cand.dtype)
        scale = jnp.where(found, jnp.minimum(1.0, 2 * state.scale * half ** backtracks),
                          jnp.maximum(state.scale * half ** tuner.descent.steps, 2.0 ** -30))
        scale = jnp.where(moved, scale, state.scale)
        accepted = moved & found
        rejected = moved & ~found
        theta = jnp.where(accepted, x, state.theta)
        smallest = jnp.where(accepted, sm, state.smallest)
        new_loss = jnp.where(accepted, lx, est.loss)
        # the optimizer's initial state at theta; theta's least constraint is already known
        fresh = initial_state(tuner.optimizer.init(state.theta), state.opt.smallest, cand.dtype, opt_new.refused)
        opt_new = _keep(fresh, opt_new, rejected)             # rejected: the optimizer restarts
        backtracks = jnp.where(moved, backtracks, 0)
    new = state.replace(theta=theta, opt=opt_new, key=key, evals=state.evals + est.evals, steps=state.steps + 1,
                        rejected=state.rejected + rejected.astype(jnp.int32),
                        nonfinite=state.nonfinite + (~est.finite).astype(jnp.int32),
                        loss=jnp.where(moved, new_loss, est.loss), smallest=smallest, scale=scale)
    info = StepInfo(loss=est.loss, new_loss=new.loss, rmse=est.rmse, n_diverged=est.n_crashed,
                    grad_norm=est.grad_norm, robust_grad_norm=jnp.linalg.norm(grad), clipped_samples=est.clipped,
                    finite=est.finite, smallest=smallest, projected=opt_new.projected & moved,
                    proj_dist=jnp.where(moved, opt_new.distance, 0.0), proj_iters=jnp.where(moved, opt_new.iters, 0),
                    refused=refused, rejected=rejected, backtracks=backtracks, scale=scale)
    return new, info


def _timer(profile):
    """Runs a compiled piece; with a ``profile`` dict, waits for it and adds its seconds there."""
    if profile is None:
        return lambda name, f, *a: f(*a)

    def run(name, f, *a):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*a))
        profile.setdefault(name, []).append(time.perf_counter() - t0)
        return out
    return run


def step(state: TuneState, batch, profile: Optional[dict] = None):
    """One step of the state's tuner on ``batch`` (module docstring); returns (state, StepInfo).

    A host loop over compiled pieces: the estimate (``_estimate``: the gradient), the projected
    proposal, the descent check's trials (each a projection and one ``train_loss`` rollout, run
    only when the optimizer moved: an unchanged theta needs no check), and the bookkeeping.
    ``profile``: a dict that receives the seconds of each piece (lists under "estimate",
    "propose", "projection", "descent_point", "descent_projection", "descent_rollout", "finish");
    timing waits for each piece, so leave it None when not profiling."""
    if not isinstance(state, TuneState):
        raise TypeError(f"state must be a TuneState (tuning.init), got {type(state).__name__}")
    t = state.tuner
    state = _placed_like(state, batch)          # a loaded checkpoint's arrays: placed as the steps' are
    timer = _timer(profile)
    key, est = timer("estimate", _estimate, t, state.base, state.theta, state.key, batch)
    proposal = _propose(state, est, timer)
    descent = None
    if t.descent.steps > 0:
        moved, cand, smallest = proposal[3], proposal[4], proposal[5]
        if bool(moved):
            descent = _descend(state, batch, cand, est.loss, smallest, timer)
        else:                       # nothing to check: the step keeps theta (``_finish`` reads moved)
            descent = (state.theta, est.loss, jnp.asarray(False), jnp.asarray(0, jnp.int32), state.smallest)
    return timer("finish", _finish, t, state, est, key, proposal, descent)


def gains_of(state: TuneState):
    """The gains at the state's theta."""
    return parametrization(state.tuner, state.base).to_gains(state.theta)
