"""The stability projection as an optax transformation, and the restore of an infeasible start.

    opt = tuning.projected(optax.adam(0.08), constraint, floor=0.01)
    state = opt.init(theta)                     # theta must be feasible (see ``restore``)
    updates, state = opt.update(grads, state, theta)
    theta = optax.apply_updates(theta, updates)   # every constraint(theta) >= floor

``constraint`` is any function theta (n,) -> (m,) of smooth values that must stay >= ``floor``
(for the paper's law: the relative margins of Eq. 17, 52 and 62, ``tuning.stability_constraint``).
The wrapped optimizer proposes theta_c = theta + inner update; ``project`` moves theta_c to the
nearest point with every constraint >= floor + ``BUFFER``: Gauss-Newton steps, each solving the
linearised problem min ||x - theta_c||^2 s.t. c(x_k) + J(x_k)(x - x_k) >= floor + BUFFER exactly by
its dual (a non-negative QP in the m constraints, projected Gauss-Seidel), until feasible and
settled. A feasible candidate is returned unchanged. If the projection cannot reach the set, the
update is zero and the inner state is kept (the step is refused, ``ProjectedState.refused``).

Why a projection rather than a barrier or an augmented Lagrangian: the constraint is a few smooth
functions (each loop's max-min margin, differentiable by Danskin's theorem) of ~16 parameters, so
its linearisation is cheap and accurate, and projecting each step keeps every iterate feasible
while letting it sit on the boundary where the loss pulls; a barrier keeps it off the boundary,
and a Lagrangian is feasible only in the limit.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ftcjax.stability import ascend_then_pull_back
from ftcjax.stability.solver import softmin

__all__ = [
    "BUFFER",
    "project",
    "projected",
    "accept",
    "initial_state",
    "unprojected",
    "ProjectedState",
    "restore",
    "RestoreError",
]

BUFFER = 1e-3           # the projection aims at floor + BUFFER (relative margin), so that it lands inside
_DUAL_SWEEPS = 100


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
    problem, at most ``iters`` updates: an int, or a traced integer scalar, so that one compiled
    program serves several counts). A feasible ``theta_c`` is returned unchanged; otherwise
    the iteration runs until it is feasible and its step has converged (quadratic convergence: one
    or two steps after feasibility). Returns (theta, constraint values there, updates used).

    One loop body (so the constraint is compiled once): linearise at x, stop if done, else update."""
    target = floor + BUFFER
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


class ProjectedState(NamedTuple):
    """inner: the wrapped optimizer's state. smallest: the least constraint value at the last
    accepted parameters. projected: the last candidate had to be moved; distance: how far
    (theta units); iters: Gauss-Newton updates used; refused: total steps the projection could not
    make feasible (each left the parameters and the inner state unchanged)."""

    inner: optax.OptState
    smallest: jax.Array
    projected: jax.Array
    distance: jax.Array
    iters: jax.Array
    refused: jax.Array


def projected(inner: optax.GradientTransformation, constraint: Optional[Callable], floor: float = 0.01,
              iters: int = 8) -> optax.GradientTransformation:
    """``inner`` (any optax optimizer) followed by the projection of theta + update onto
    {constraint(theta) >= floor} (module docstring). ``update`` needs ``params``. ``constraint``
    None: ``inner`` with the bookkeeping state (smallest = +inf), so that one code path serves a
    controller without a constraint. floor in [0, 1) for relative margins; iters >= 1."""
    if not isinstance(inner, optax.GradientTransformation):
        raise TypeError(f"inner must be an optax GradientTransformation, got {type(inner).__name__}")
    if constraint is not None and not callable(constraint):
        raise TypeError(f"constraint must be None or a function theta -> (m,) values, got {type(constraint).__name__}")
    if not (isinstance(floor, (int, float)) and np.isfinite(floor)):
        raise ValueError(f"floor must be a finite number, got {floor!r}")
    if not (isinstance(iters, int) and iters >= 1):
        raise ValueError(f"iters must be an int >= 1, got {iters!r}")

    def smallest_at(params):
        if constraint is None:
            return jnp.asarray(jnp.inf, params.dtype)
        return jnp.min(constraint(params))

    def init_fn(params):
        return initial_state(inner.init(params), smallest_at(params), params.dtype)

    def update_fn(updates, state, params=None):
        if params is None:
            raise ValueError("projected(...).update needs params (the current theta)")
        u, inner_new = inner.update(updates, state.inner, params)
        if constraint is None:
            return unprojected(u, inner_new, state)
        cand = params + u
        return accept(state, inner_new, params, cand, project(constraint, cand, floor, iters), floor)

    return optax.GradientTransformation(init_fn, update_fn)


def initial_state(inner_state, smallest, dtype, refused=None) -> ProjectedState:
    """``projected``'s state before any update: the inner optimizer's initial state, the least
    constraint value at the parameters (given: ``tuning.core`` knows it from ``restore`` or from
    the last accepted step), nothing projected, ``refused`` steps so far (default 0)."""
    return ProjectedState(inner=inner_state, smallest=smallest, projected=jnp.asarray(False),
                          distance=jnp.zeros((), dtype), iters=jnp.asarray(0, jnp.int32),
                          refused=jnp.asarray(0, jnp.int32) if refused is None else refused)


def unprojected(u, inner_new, state: ProjectedState):
    """``projected``'s update without a constraint: the inner update and the bookkeeping."""
    return u, state._replace(inner=inner_new, projected=jnp.asarray(False), distance=0.0 * state.distance,
                             iters=jnp.asarray(0, jnp.int32))


def accept(state: ProjectedState, inner_new, params, cand, projection, floor):
    """``projected``'s update once the candidate ``cand`` = params + inner update has been projected
    (``projection`` = ``project(constraint, cand, floor, iters)``): the update to the projected
    point and the new state, or, if the projection did not reach the set, a zero update with the
    inner state kept (refused, counted). ``tuning.core`` runs ``project`` as its own compiled
    program, shared with the descent check, and calls this for the rest."""
    x, c, k = projection
    ok = jnp.all(jnp.isfinite(x)) & (jnp.min(c) >= floor)
    out = jnp.where(ok, x - params, jnp.zeros_like(params))
    keep = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
    return out, ProjectedState(inner=jax.tree_util.tree_map(keep, inner_new, state.inner),
                               smallest=jnp.where(ok, jnp.min(c), state.smallest), projected=k > 0,
                               distance=jnp.linalg.norm(x - cand), iters=k,
                               refused=state.refused + (~ok).astype(jnp.int32))


class RestoreError(ValueError):
    """A start that could not be made feasible; the message names what to change."""


def restore(constraint: Callable, theta, floor: float = 0.01, iters: int = 400, step: float = 0.05,
            projection_iters: int = 60, cmin: Optional[Callable] = None, proj: Optional[Callable] = None,
            ascent: Optional[Callable] = None):
    """A feasible start near ``theta``: (theta', smallest constraint there, how: "unchanged",
    "projected" or "ascent"). Runs eagerly (it loops on the host).

    1. ``theta`` itself if every constraint >= floor;
    2. the projection (``project``, ``projection_iters`` Gauss-Newton updates), if it lands inside;
    3. else the search of ``ftcjax.stability.nearest_feasible`` (``ascend_then_pull_back``, the
       one implementation of both), in theta: normalised ascent (``step`` per iteration, at most
       ``iters``) of a soft minimum of the constraints until all are >= floor + 2 BUFFER, then 30
       bisections back toward ``theta`` along the segment to the least fraction that stays
       >= floor + 2 BUFFER.
    ``cmin``: a compiled theta -> min(constraint(theta)) to use for the tests of steps 1 and 3
    (default: ``constraint``'s minimum, jitted here), so that a caller that restores often can
    compile it once (``tuning.init`` does); likewise ``proj``, a compiled (theta, iterations) ->
    ``project(constraint, theta, floor, iterations)[:2]``, and ``ascent``, a compiled theta ->
    value and gradient of ``softmin(constraint(theta), 0.01)``.
    Raises RestoreError if none reaches the set."""
    theta = jnp.asarray(theta)
    if cmin is None:
        cmin = jax.jit(lambda x: jnp.min(constraint(x)))
    c0 = float(cmin(theta))
    if c0 >= floor:
        return theta, c0, "unchanged"
    if proj is None:
        proj = jax.jit(lambda x, n: project(constraint, x, floor, n)[:2])
    x, c = proj(theta, projection_iters)
    if bool(jnp.all(jnp.isfinite(x))) and float(jnp.min(c)) >= floor:
        return x, float(jnp.min(c)), "projected"
    vg = ascent or jax.jit(jax.value_and_grad(lambda x: softmin(constraint(x), 0.01)))
    x, history = ascend_then_pull_back(vg, cmin, theta, floor + 2 * BUFFER, iters, step, bisections=30)
    if history[-1] < floor:
        raise RestoreError(
            f"the starting gains violate the stability constraint (smallest margin {history[0]:+.4f}) "
            f"and no feasible point was found near them (best {history[-1]:+.4f} after {iters} ascent steps); "
            "start from other gains, a lower margin floor or another bound set"
        )
    return x, float(cmin(x)), "ascent"
