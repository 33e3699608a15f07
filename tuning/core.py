"""The tuner as composable pieces with one update path.

    tuner = Tuner(controller="proposed", objective=Objective(cvar=0.9),
                  optimizer=optax.lion(3e-3), constraint=Constraint(bounds="full_envelope"))
    state = init(tuner, gains0, batch)         # restores an infeasible start, then jits
    state, info = step(state, batch)           # jitted; info is a StepInfo (NamedTuple)

``Tuner`` is static (hashable): the controller, the training ``SimConfig`` and ``surrogate`` (the
controller's own training options, applied through ``ControllerSpec.configure``), the ``Objective``
(``tuning.objective``: mean or CVaR, crashes counted), the gradient ``estimator``
(``tuning.estimators``: per-sample reverse or forward mode with the robust clip, or antithetic
ES), any optax ``optimizer``, the stability ``Constraint`` (the controller's declared constraint
at a bound set, kept >= floor by ``tuning.projection.projected`` around the optimizer) and the
monotone-descent check. ``TuneState`` is a pytree whose static part is the ``Tuner``.

One step, the same for every estimator:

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
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

import ftcjax
from ftcjax.stability import StabilityBounds
from ftcjax.types import pytree, static_field

from jax.sharding import PartitionSpec

from .estimators import Estimate
from .objective import batch_loss, sample_cost
from .parametrize import Parametrization
from .projection import project, projected, restore
from .tuner import TRAIN_SIM, TRAIN_SURROGATE, Constraint, Descent, Tuner, adam  # noqa: F401  (the static description)

__all__ = ["Tuner", "Constraint", "Descent", "TuneState", "StepInfo", "adam", "init", "step", "gains_of",
           "parametrization", "stability_constraint", "sample_costs", "loss_fn", "state_template", "Bound",
           "TRAIN_SIM", "TRAIN_SURROGATE"]

class Bound(NamedTuple):
    """A constraint bound to the base gains: values theta -> (m,), floor, iters."""

    values: Any
    floor: float
    iters: int


def parametrization(tuner: Tuner, base) -> Parametrization:
    return Parametrization(base, tuner.spec.tunable)


def stability_constraint(tuner: Tuner, base):
    """theta -> (m,) values of the controller's constraint (relative margins) at the tuner's bound
    set, with the untuned fields from ``base``; None when no constraint applies. This is the
    ``constraint`` to give ``tuning.projected`` in a loop of your own."""
    c = tuner.active_constraint
    if c is None:
        return None
    par = parametrization(tuner, base)
    spec = tuner.spec

    def values(theta):
        g = par.to_gains(theta)
        b = StabilityBounds.named(c.bounds, g) if c.bounds != "full_envelope" else None
        return spec.constraint(g, b, c.state)
    return values


def _bound(tuner, base):
    v = stability_constraint(tuner, base)
    return None if v is None else Bound(v, tuner.constraint.floor, tuner.constraint.iters)


def sample_costs(tuner: Tuner, base, theta, batch, mode: Optional[str] = None):
    """Per-sample costs (``SampleCosts``) at theta, and with ``mode`` "reverse"/"forward" their
    gradients G (B, n): ``vmap`` of one sample's rollout, split over the devices by ``shard_map``
    when the batch divides evenly."""
    par = parametrization(tuner, base)
    cfg = tuner.train_config

    def one(th, sc):
        out = sample_cost(cfg, par.to_gains(th), sc, tuner.objective)
        return out.J, out

    if mode is None:
        fn = lambda th, sc: one(th, sc)[1]  # noqa: E731
    elif mode == "reverse":
        def fn(th, sc):
            (_, out), g = jax.value_and_grad(one, has_aux=True)(th, sc)
            return out, g
    else:
        def fn(th, sc):
            return one(th, sc)[1], jax.jacfwd(lambda t: one(t, sc)[0])(th)
    local = jax.vmap(fn, in_axes=(None, 0))
    n_dev = jax.device_count()
    if n_dev > 1 and ftcjax.batch_size(batch) % n_dev == 0:
        spec = PartitionSpec("samples")
        local = jax.shard_map(local, mesh=ftcjax.sample_mesh(), in_specs=(PartitionSpec(), spec), out_specs=spec,
                              check_vma=False)
    return local(theta, batch)


def loss_fn(tuner: Tuner, base):
    """(theta, batch) -> (loss, aux): one batch rollout of the training controller
    (``tuning.objective.batch_loss``), for gradient checks and your own loops."""
    par = parametrization(tuner, base)
    cfg = tuner.train_config
    return lambda theta, batch: batch_loss(cfg, par.to_gains(theta), batch, tuner.objective)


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


def _optimizer(tuner, bound):
    return projected(tuner.optimizer, None if bound is None else bound.values,
                     0.0 if bound is None else bound.floor, 1 if bound is None else bound.iters)


@functools.partial(jax.jit, static_argnums=0)
def _init(tuner: Tuner, gains0, theta, batch, seed):
    bound = _bound(tuner, gains0)
    costs = sample_costs(tuner, gains0, theta, batch)
    loss = tuner.objective.aggregate(costs.J)
    opt = _optimizer(tuner, bound).init(theta)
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


def init(tuner: Tuner, gains0, batch, seed: int = 0) -> TuneState:
    """The starting state at ``gains0``, restored onto the feasible set when it violates the
    constraint (``tuning.projection.restore``: the projection, else the ascent of
    ``ftcjax.stability.nearest_feasible``; ``RestoreError`` names what to change if neither
    reaches it), the optimizer's state, the PRNG key (seed + 7), and the training loss there on
    ``batch``."""
    if not isinstance(tuner, Tuner):
        raise TypeError(f"tuner must be a Tuner, got {type(tuner).__name__}")
    if not (isinstance(seed, int) and 0 <= seed < 2 ** 31 - 8):
        raise ValueError(f"seed must be an int in [0, 2**31 - 8), got {seed!r}")
    par = _check_gains(tuner, gains0)
    theta = par.to_theta(gains0)
    bound = _bound(tuner, gains0)
    if bound is not None:
        theta, _, _ = restore(bound.values, theta, bound.floor)
    return _init(tuner, gains0, theta, batch, jnp.asarray(seed, jnp.uint32))


def state_template(tuner: Tuner, gains0, batch):
    """The TuneState's shapes and dtypes (for loading a checkpoint), without running anything."""
    par = _check_gains(tuner, gains0)
    theta = jax.ShapeDtypeStruct((len(par.names),), jnp.asarray(par.to_theta(gains0)).dtype)
    return jax.eval_shape(lambda th, b: _init(tuner, gains0, th, b, jnp.asarray(0, jnp.uint32)), theta, batch)


def _descend(tuner, bound, f, theta_old, theta, loss_old, smallest, scale):
    """The first alpha in scale (1, 1/2, ...) whose point theta_old + alpha (theta - theta_old),
    projected again, has a finite training loss at most loss_old (1 + tol). Returns (x, loss there,
    found, halvings, smallest constraint there)."""
    d = tuner.descent
    bound_loss = loss_old + d.tol * jnp.abs(loss_old)

    def trial(alpha):
        x = theta_old + alpha * (theta - theta_old)
        if bound is not None:
            x, c, _ = project(bound.values, x, bound.floor, bound.iters)
            ok, sm = jnp.min(c) >= bound.floor, jnp.min(c)
        else:
            ok, sm = jnp.asarray(True), smallest
        lx = f(x)
        return x, lx, ok & jnp.isfinite(lx) & (lx <= bound_loss), sm

    def body(c):
        k = c[0]
        x, lx, ok, sm = trial(scale * jnp.asarray(0.5, theta.dtype) ** k)
        return k + 1, x, lx, ok, sm

    zero = jnp.zeros((), theta.dtype)
    k, x, lx, ok, sm = jax.lax.while_loop(lambda c: (~c[3]) & (c[0] < d.steps), body,
                                          (jnp.asarray(0, jnp.int32), theta_old, zero, jnp.asarray(False), smallest))
    return x, lx, ok, jnp.maximum(k - 1, 0), sm


@jax.jit
def step(state: TuneState, batch):
    """One step of the state's tuner on ``batch`` (module docstring); returns (state, StepInfo)."""
    t = state.tuner
    bound = _bound(t, state.base)
    opt = _optimizer(t, bound)
    key, sub = jax.random.split(state.key)
    costs = functools.partial(sample_costs, t, state.base)
    est: Estimate = t.estimator(costs, state.theta, batch, sub, t.objective, bound)
    keep = lambda new, old, c: jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), new, old)  # noqa: E731
    grad = jnp.where(est.finite, est.grad, jnp.zeros_like(est.grad))
    updates, opt_new = opt.update(grad, state.opt, state.theta)
    opt_new = keep(opt_new, state.opt, est.finite)          # a non-finite estimate: both states unchanged
    refused = est.finite & (opt_new.refused > state.opt.refused)
    moved = est.finite & ~refused
    cand = jnp.where(moved, state.theta + updates, state.theta)
    smallest = jnp.where(moved, opt_new.smallest, state.smallest)
    new_loss, backtracks, rejected, evals = est.loss, jnp.asarray(0, jnp.int32), jnp.asarray(False), est.evals
    scale = state.scale
    theta = cand
    if t.descent.steps > 0:
        f = lambda th: t.objective.aggregate(costs(th, batch).J)  # noqa: E731
        x, lx, found, backtracks, sm = _descend(t, bound, f, state.theta, cand, est.loss, smallest, state.scale)
        half = jnp.asarray(0.5, cand.dtype)
        scale = jnp.where(found, jnp.minimum(1.0, 2 * state.scale * half ** backtracks),
                          jnp.maximum(state.scale * half ** t.descent.steps, 2.0 ** -30))
        scale = jnp.where(moved, scale, state.scale)
        accepted = moved & found
        rejected = moved & ~found
        theta = jnp.where(accepted, x, state.theta)
        smallest = jnp.where(accepted, sm, state.smallest)
        new_loss = jnp.where(accepted, lx, est.loss)
        fresh = opt.init(state.theta)._replace(refused=opt_new.refused)
        opt_new = keep(fresh, opt_new, rejected)             # rejected: the optimizer restarts
    new = state.replace(theta=theta, opt=opt_new, key=key, evals=state.evals + evals, steps=state.steps + 1,
                        rejected=state.rejected + rejected.astype(jnp.int32),
                        nonfinite=state.nonfinite + (~est.finite).astype(jnp.int32),
                        loss=jnp.where(moved, new_loss, est.loss), smallest=smallest, scale=scale)
    info = StepInfo(loss=est.loss, new_loss=new.loss, rmse=est.rmse, n_diverged=est.n_crashed,
                    grad_norm=est.grad_norm, robust_grad_norm=jnp.linalg.norm(grad), clipped_samples=est.clipped,
                    finite=est.finite, smallest=smallest, projected=opt_new.projected & moved,
                    proj_dist=jnp.where(moved, opt_new.distance, 0.0), proj_iters=jnp.where(moved, opt_new.iters, 0),
                    refused=refused, rejected=rejected, backtracks=backtracks, scale=scale)
    return new, info


def gains_of(state: TuneState):
    """The gains at the state's theta."""
    return parametrization(state.tuner, state.base).to_gains(state.theta)
