"""The tuner as pure functions, in the spirit of an optax transformation.

    state = init(settings, gains0, batch)      # jitted; projects gains0 onto the feasible set
    state, info = step(state, batch)           # jitted; Adam (or ``es_step``, same signature)

``TuneState`` is a pytree (parameters, optimiser state, PRNG key, counters) whose static part is
the ``TuneSettings``, so one compiled step serves every call with the same settings. ``batch`` is a
batched ``Scenario`` (sharded over devices by the caller, or not).

One step:

1. the training loss L(theta) (``tuning.loss.batch_loss`` on the smooth surrogate controller) and
   its gradient (reverse mode, exact for the surrogate, no clip unless asked); a non-finite
   gradient skips the step and is counted (``info["finite"]``, ``state.nonfinite``);
2. the Adam update (after global-norm clipping) gives a candidate theta_c;
3. **projection** onto {c(theta) >= floor} (the controller's constraint, e.g. the stability
   margins of Eq. 52/62): Gauss-Newton steps, each solving the linearised problem
   min ||theta - theta_c||^2 s.t. c(x) + J(x)(theta - x) >= floor + buffer exactly by its dual
   (a non-negative QP in the few constraints, projected Gauss-Seidel); stops as soon as every
   constraint holds. A candidate that is already feasible is kept unchanged;
4. acceptance: if the projected point still violates a constraint (not seen in practice), the
   step is refused and counted (``state.refused``): every iterate is feasible;
5. monotone descent (``descent_steps > 0``): the step is halved (and projected again) until the
   training loss does not rise by more than ``descent_tol``; if no halving does, the step is
   rejected and counted (``state.rejected``) and Adam's moments restart. This keeps the iterate
   out of regions where the closed loop is chaotic and the gradient, though exact, says nothing
   about a finite step (measured: after a gradient spike, an unguarded run climbed from a loss of
   0.53 to 9; docs/tuning.md).

Why a projection rather than a barrier or an augmented Lagrangian: the constraint is a few smooth
functions (each loop's max-min margin, differentiable by Danskin's theorem) of ~16 parameters, so
its linearisation is cheap and accurate, and projecting Adam's step keeps every iterate feasible
(what the tuner promises) while letting it sit on the boundary when the loss pulls there; a
barrier keeps it away from the boundary, and a Lagrangian is feasible only in the limit.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax

import ftcjax
from ftcjax.stability import StabilityBounds
from ftcjax.types import pytree, static_field

from jax.sharding import PartitionSpec

from .loss import LossConfig, batch_loss, sample_cost, sample_weights
from .parametrize import Parametrization
from .settings import TuneSettings

__all__ = ["TuneState", "init", "step", "es_step", "step_fn", "project", "train_config", "parametrization",
           "constraint_fn", "loss_fn", "sample_costs"]

_BUFFER = 1e-3          # the projection aims at floor + _BUFFER (relative margin), so that it lands inside
_DUAL_SWEEPS = 100
_RESTORE_ITERS = 60


@pytree
class TuneState:
    """The tuner's state. theta: (n,) parameters (``parametrization``); base: the starting gains
    (the untuned fields and the dtype); opt: optax state; key: PRNG key (ES); evals: gradient
    evaluations / batch rollouts spent; steps: steps taken; refused (the projection failed),
    rejected (no backtracked step lowered the loss), nonfinite: counters; loss: the training loss
    at theta before the last step (ES: at the new theta); feasible: the current theta keeps the constraint."""

    theta: jax.Array
    base: Any
    opt: Any
    key: jax.Array
    evals: jax.Array
    steps: jax.Array
    refused: jax.Array
    rejected: jax.Array
    nonfinite: jax.Array
    loss: jax.Array
    smallest: jax.Array
    feasible: jax.Array
    settings: TuneSettings = static_field(TuneSettings())


# --------------------------------------------------------------------------------------------
# The static pieces, derived from the settings.

def train_config(s: TuneSettings) -> ftcjax.SimConfig:
    """The training simulation: the surrogate controller, remat for bounded memory."""
    return ftcjax.SimConfig(dt=s.dt, duration=s.duration, log_every=s.log_every, controller=s.controller,
                            remat=s.grad_mode == "reverse", sign_eps=s.sign_eps, aux_eps=s.aux_eps,
                            aux_grad_clip=s.aux_grad_clip)


def parametrization(s: TuneSettings, base) -> Parametrization:
    return Parametrization(base, ftcjax.get_controller(s.controller).tunable)


def _bounds(s: TuneSettings, gains):
    return StabilityBounds.named(s.bounds, gains) if s.bounds != "full_envelope" else None


def constraint_fn(s: TuneSettings, base):
    """theta -> (m,) constraint values (relative margins), or None for a controller without one."""
    spec = ftcjax.get_controller(s.controller)
    if spec.constraint is None:
        return None
    par = parametrization(s, base)

    def cons(theta):
        g = par.to_gains(theta)
        return spec.constraint(g, _bounds(s, g), s.state)
    return cons


def loss_fn(s: TuneSettings, base):
    """(theta, batch) -> (loss, aux) of the surrogate controller."""
    par = parametrization(s, base)
    cfg = train_config(s)
    lc = LossConfig(s.w_sat, s.w_effort, s.cvar)
    return lambda theta, batch: batch_loss(cfg, par.to_gains(theta), batch, lc)


def sample_costs(s: TuneSettings, base, theta, batch, with_grad: bool):
    """Per-sample costs (and gradients) of the surrogate controller: ``vmap`` of one sample's
    rollout (its reverse pass costs about what the batch's does), split over the devices by
    ``shard_map`` when the batch divides evenly. Returns (J (B,), ok (B,), rmse (B,)[, G (B, n)])."""
    par = parametrization(s, base)
    cfg = train_config(s)
    lc = LossConfig(s.w_sat, s.w_effort, s.cvar)

    def one(th, sc):
        J, ok, rmse = sample_cost(cfg, par.to_gains(th), sc, lc)
        return J, (ok, rmse)

    if not with_grad:
        fn = one
    elif s.grad_mode == "reverse":
        fn = jax.value_and_grad(one, has_aux=True)
    else:
        def fn(th, sc):
            val = one(th, sc)
            return val, jax.jacfwd(lambda t: one(t, sc)[0])(th)
    local = jax.vmap(fn, in_axes=(None, 0))
    n_dev = jax.device_count()
    if n_dev > 1 and ftcjax.batch_size(batch) % n_dev == 0:
        spec = PartitionSpec("samples")
        local = jax.shard_map(local, mesh=ftcjax.sample_mesh(), in_specs=(PartitionSpec(), spec), out_specs=spec,
                              check_vma=False)
    out = local(theta, batch)
    if with_grad:
        (J, (ok, rmse)), G = out
        return J, ok, rmse, G
    J, (ok, rmse) = out
    return J, ok, rmse


def _aggregate(s: TuneSettings, J, ok, G=None):
    """The loss w . J (mean or CVaR over the samples that did not diverge) and, with per-sample
    gradients G, the exact gradient w . G and the robust one: each sample's gradient clipped to
    ``sample_clip`` x the median norm of the weighted samples' (0: no clip), so that one sample
    whose closed loop is chaotic (gradient 1e5 where the others' are ~10) cannot steer the step."""
    lc = LossConfig(s.w_sat, s.w_effort, s.cvar)
    J = jnp.where(ok, J, 0.0)
    w = sample_weights(J, ok, lc)
    loss = jnp.sum(w * J)
    if G is None:
        return loss
    G = jnp.where(ok[:, None] & jnp.isfinite(G), G, 0.0)
    exact = w @ G
    norms = jnp.linalg.norm(G, axis=1)
    if s.sample_clip > 0:
        med = jnp.nanmedian(jnp.where(w > 0, norms, jnp.nan))
        scale = jnp.minimum(1.0, s.sample_clip * med / jnp.maximum(norms, 1e-300))
    else:
        scale = jnp.ones_like(norms)
    robust = (w * scale) @ G
    return loss, exact, robust, jnp.sum((w > 0) & (scale < 1.0))


def _optimizer(s: TuneSettings):
    return optax.chain(optax.clip_by_global_norm(s.clip), optax.adam(s.lr))


# --------------------------------------------------------------------------------------------
# The projection onto {c >= floor}.

def _dual_qp(G, r):
    """argmin_{mu >= 0} 1/2 mu^T G mu - r^T mu (G = J J^T + ridge), projected Gauss-Seidel."""
    m = r.shape[0]
    d = jnp.maximum(jnp.diag(G), 1e-30)

    def sweep(_, mu):
        for i in range(m):
            mu = mu.at[i].set(jnp.maximum(0.0, mu[i] + (r[i] - G[i] @ mu) / d[i]))
        return mu

    return jax.lax.fori_loop(0, _DUAL_SWEEPS, sweep, jnp.zeros_like(r))


def _linearize(cons, x, eye):
    """(c(x), J(x)) with one evaluation of the constraint (m reverse passes of its cheap part)."""
    c, vjp = jax.vjp(cons, x)
    return c, jax.vmap(lambda e: vjp(e)[0])(eye)


def project(cons, theta_c, floor, iters):
    """The point nearest ``theta_c`` with every ``cons >= floor`` (Gauss-Newton on the linearised
    problem, at most ``iters`` updates). A feasible ``theta_c`` is returned unchanged; otherwise
    the iteration runs until it is feasible and its step has converged (quadratic convergence: one
    or two steps after feasibility). Returns (theta, constraint values there, updates used).

    One loop body (so the constraint is compiled once): linearise at x, stop if done, else update."""
    target = floor + _BUFFER
    m = jax.eval_shape(cons, theta_c).shape[0]
    eye = jnp.eye(m, dtype=theta_c.dtype)
    tol = 1e-10 if theta_c.dtype == jnp.float64 else 1e-5

    def cond(carry):
        k, x, c, done, dx = carry
        return (~done) & (k <= iters)

    def body(carry):
        k, x, _, _, dx = carry
        c, J = _linearize(cons, x, eye)
        feasible = jnp.min(c) >= floor
        settled = (k == 0) | (dx <= tol * (1.0 + jnp.linalg.norm(x)))
        done = feasible & settled
        r = target - c - J @ (theta_c - x)
        JJ = J @ J.T
        G = JJ + 1e-12 * jnp.maximum(jnp.max(jnp.diag(JJ)), 1e-30) * eye
        x_gn = theta_c + J.T @ _dual_qp(G, r)
        x_new = jnp.where(done | (k == iters), x, x_gn)
        return k + 1, x_new, c, done, jnp.linalg.norm(x_new - x)

    zero = jnp.zeros((), theta_c.dtype)
    c_like = jnp.zeros((m,), theta_c.dtype)
    k, x, c, _, _ = jax.lax.while_loop(cond, body, (jnp.asarray(0, jnp.int32), theta_c, c_like,
                                                    jnp.asarray(False), zero))
    return x, c, jnp.maximum(k - 1, 0)


def _constrain(s, base, theta_old, theta_c, opt_old, opt_new, smallest_old):
    """Project the candidate and accept it if feasible; returns (theta, opt, info)."""
    cons = constraint_fn(s, base)
    if cons is None:
        one = jnp.ones((), theta_c.dtype)
        return theta_c, opt_new, dict(smallest=one, smallest_old=one, projected=jnp.asarray(False),
                                      proj_dist=0.0 * one, proj_iters=jnp.asarray(0, jnp.int32),
                                      refused=jnp.asarray(False))
    x, c, k = project(cons, theta_c, s.margin_floor, s.projection_iters)
    ok = jnp.all(jnp.isfinite(x)) & (jnp.min(c) >= s.margin_floor)
    theta = jnp.where(ok, x, theta_old)
    opt = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), opt_new, opt_old)
    smallest = jnp.where(ok, jnp.min(c), smallest_old)
    return theta, opt, dict(smallest=smallest, smallest_old=smallest_old, projected=k > 0,
                            proj_dist=jnp.linalg.norm(x - theta_c), proj_iters=k, refused=~ok)


def _descend(s, base, f, batch, theta_old, opt_old, theta, opt, cinfo, loss_old):
    """Monotone acceptance: the first alpha in 1, 1/2, ..., 2^-(descent_steps - 1) whose point
    theta_old + alpha (theta - theta_old), projected again, has a training loss at most
    loss_old (1 + descent_tol). None found: the step is rejected, theta stays and Adam's moments
    restart (so the next step is a fresh, gradient-aligned one). Returns (theta, opt, info)."""
    cons = constraint_fn(s, base)
    bound = loss_old + s.descent_tol * jnp.abs(loss_old)

    def trial(alpha):
        x = theta_old + alpha * (theta - theta_old)
        if cons is not None:
            x, c, _ = project(cons, x, s.margin_floor, s.projection_iters)
            ok = jnp.min(c) >= s.margin_floor
            smallest = jnp.min(c)
        else:
            ok, smallest = jnp.asarray(True), jnp.ones((), x.dtype)
        lx = f(x, batch)[0]
        return x, lx, ok & jnp.isfinite(lx) & (lx <= bound), smallest

    def cond(c):
        k, _, _, done, _ = c
        return (~done) & (k < s.descent_steps)

    def body(c):
        k, _, _, _, _ = c
        x, lx, ok, sm = trial(jnp.asarray(0.5, theta.dtype) ** k)
        return k + 1, x, lx, ok, sm

    zero = jnp.zeros((), theta.dtype)
    k, x, lx, ok, sm = jax.lax.while_loop(cond, body, (jnp.asarray(0, jnp.int32), theta_old, zero,
                                                       jnp.asarray(False), cinfo["smallest"]))
    moved = ~cinfo["refused"]
    accepted = ok & moved
    theta_out = jnp.where(accepted, x, theta_old)
    fresh = _optimizer(s).init(theta_old)
    opt_out = jax.tree_util.tree_map(lambda a, b, r: jnp.where(accepted, a, jnp.where(moved, r, b)),
                                     opt, opt_old, fresh)
    smallest = jnp.where(accepted, sm, cinfo["smallest_old"])     # not moved: theta_old's margin
    info = dict(cinfo, smallest=smallest, rejected=moved & ~ok, backtracks=jnp.maximum(k - 1, 0),
                new_loss=jnp.where(accepted, lx, loss_old))
    return theta_out, opt_out, info


# --------------------------------------------------------------------------------------------
# init, step, es_step.

@functools.partial(jax.jit, static_argnums=0)
def _init(s: TuneSettings, gains0, batch, seed):
    par = parametrization(s, gains0)
    theta = par.to_theta(gains0)
    cons = constraint_fn(s, gains0)
    if cons is not None:        # restore: the nearest feasible point to the starting gains
        theta, c, _ = project(cons, theta, s.margin_floor, _RESTORE_ITERS)
        smallest = jnp.min(c)
        feasible = smallest >= s.margin_floor
    else:
        smallest, feasible = jnp.ones((), theta.dtype), jnp.asarray(True)
    loss, _ = loss_fn(s, gains0)(theta, batch)
    i0 = jnp.asarray(0, jnp.int32)
    return TuneState(theta=theta, base=gains0, opt=_optimizer(s).init(theta), key=jax.random.PRNGKey(seed + 7),
                     evals=i0, steps=i0, refused=i0, rejected=i0, nonfinite=i0, loss=loss, smallest=smallest,
                     feasible=feasible, settings=s)


def init(settings: TuneSettings, gains0, batch) -> TuneState:
    """The starting state: theta of ``gains0`` projected onto the feasible set (a restore, when
    ``gains0`` violates the constraint; ``state.feasible`` False if even that failed), Adam's
    state, the PRNG key (seed + 7), and the training loss there on ``batch``."""
    settings.validate()
    spec = ftcjax.get_controller(settings.controller)
    if not isinstance(gains0, spec.gains_cls):
        raise TypeError(f"gains0 must be {spec.gains_cls.__name__} for controller {settings.controller!r}, "
                        f"got {type(gains0).__name__}")
    gains0.validate()
    parametrization(settings, gains0)              # the checks of the tuned values, eagerly
    return _init(settings.compute_key(), gains0, batch, jnp.asarray(settings.seed, jnp.uint32))


def _advance(state, theta, opt, loss, finite, cinfo, key=None, evals=1):
    s = state.settings
    rejected = cinfo.get("rejected", jnp.asarray(False))
    return state.replace(theta=theta, opt=opt, key=state.key if key is None else key, evals=state.evals + evals,
                         steps=state.steps + 1, refused=state.refused + cinfo["refused"].astype(jnp.int32),
                         rejected=state.rejected + rejected.astype(jnp.int32),
                         nonfinite=state.nonfinite + (~finite).astype(jnp.int32), loss=loss,
                         smallest=cinfo["smallest"], feasible=cinfo["smallest"] >= s.margin_floor)


@jax.jit
def step(state: TuneState, batch):
    """One Adam step with the projection and the descent check; returns (state, info). info: loss
    (at the old theta), rmse, n_diverged, grad_norm (of the exact gradient), robust_grad_norm and
    clipped_samples (the per-sample clip), finite (a non-finite gradient skips the step),
    smallest (the least constraint at the new theta), projected, proj_dist, proj_iters, refused,
    rejected, backtracks, new_loss."""
    s = state.settings
    J, ok, rmse, G = sample_costs(s, state.base, state.theta, batch, True)
    loss, exact, grad, n_clipped = _aggregate(s, J, ok, G)
    # any non-finite gradient of a sample that counts makes the step non-finite (skipped, counted)
    finite = jnp.all(jnp.isfinite(G) | ~ok[:, None]) & jnp.isfinite(loss)
    safe = jnp.where(finite, grad, jnp.zeros_like(grad))
    updates, opt_new = _optimizer(s).update(safe, state.opt, state.theta)
    cand = jnp.where(finite, state.theta + updates, state.theta)
    opt_new = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), opt_new, state.opt)
    theta, opt, cinfo = _constrain(s, state.base, state.theta, cand, state.opt, opt_new, state.smallest)
    if s.descent_steps > 0:
        f = lambda th, b: (_aggregate(s, *sample_costs(s, state.base, th, b, False)[:2]), None)  # noqa: E731
        theta, opt, cinfo = _descend(s, state.base, f, batch, state.theta, state.opt, theta, opt, cinfo, loss)
    new = _advance(state, theta, opt, loss, finite, cinfo)
    cinfo.pop("smallest_old")
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    info = dict(loss=loss, rmse=jnp.sum(jnp.where(ok, rmse, 0.0)) / n_ok, n_diverged=jnp.sum(~ok),
                grad_norm=jnp.linalg.norm(exact), robust_grad_norm=jnp.linalg.norm(grad), clipped_samples=n_clipped,
                finite=finite, **cinfo)
    return new, info


@jax.jit
def es_step(state: TuneState, batch):
    """One antithetic evolution-strategy step with the same update and projection as ``step``:
    ``population`` perturbations theta + sigma eps (eps, -eps pairs), rank-based utilities (an
    infeasible or non-finite candidate ranks last), the gradient estimate fed to Adam. Costs
    ``population`` batch rollouts (``state.evals``). info as ``step``'s, loss = the best
    candidate's."""
    s = state.settings
    f = loss_fn(s, state.base)
    cons = constraint_fn(s, state.base)
    key, sub = jax.random.split(state.key)
    n = state.theta.shape[0]
    eps = jax.random.normal(sub, (s.population // 2, n), state.theta.dtype)
    eps = jnp.concatenate([eps, -eps])
    cands = state.theta[None, :] + s.es_sigma * eps
    losses = jax.lax.map(lambda th: f(th, batch)[0], cands)
    ok = jnp.isfinite(losses)
    if cons is not None:
        ok &= jax.vmap(lambda th: jnp.min(cons(th)))(cands) >= s.margin_floor
    fits = jnp.where(ok, losses, jnp.inf)
    ranks = jnp.argsort(jnp.argsort(fits)).astype(state.theta.dtype)
    util = -(ranks - jnp.mean(ranks)) / jnp.maximum(jnp.std(ranks), 1e-12)       # low loss -> high utility
    grad = -(util @ eps) / (s.population * s.es_sigma)
    finite = jnp.any(ok)
    updates, opt_new = _optimizer(s).update(jnp.where(finite, grad, 0.0 * grad), state.opt, state.theta)
    cand = jnp.where(finite, state.theta + updates, state.theta)
    theta, opt, cinfo = _constrain(s, state.base, state.theta, cand, state.opt, opt_new, state.smallest)
    if s.descent_steps > 0:
        loss_here = jnp.where(jnp.isfinite(state.loss), state.loss, jnp.inf)
        theta, opt, cinfo = _descend(s, state.base, f, batch, state.theta, state.opt, theta, opt, cinfo, loss_here)
    cinfo.pop("smallest_old")
    best = jnp.min(fits)
    new = _advance(state, theta, opt, cinfo.get("new_loss", best), finite, cinfo, key=key, evals=s.population)
    info = dict(loss=best, rmse=jnp.nan * best, n_diverged=jnp.sum(~jnp.isfinite(losses)), grad_norm=jnp.linalg.norm(grad),
                finite=finite, infeasible=jnp.sum(~ok), **cinfo)
    return new, info


def step_fn(settings: TuneSettings):
    """The step function of the settings' method: ``step`` (adam) or ``es_step``."""
    return es_step if settings.method == "es" else step


def gains_of(state: TuneState):
    """The gains at the state's theta."""
    return parametrization(state.settings, state.base).to_gains(state.theta)


__all__ += ["gains_of"]
