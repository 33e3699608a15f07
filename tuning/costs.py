"""The tuner's costs, the one path that ``step``, ``loss_fn`` and ``tuning.gradcheck`` run: the
per-sample costs and gradients of one batch or a mixture (``sample_costs``), their aggregate
(``loss_fn``, and ``train_loss``, the compiled program of ``init`` and the descent check), the
parametrization and the stability constraint bound to the base gains. ``tuning.core`` re-exports
the public names."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec

import ftcjax
from ftcjax import trace_cache
from ftcjax.batching import in_groups
from ftcjax.soa import soa_vmap
from ftcjax.stability import margin_bounds
from ftcjax.stability.solver import softmin

from .estimators import _mean_ok
from .mixture import Mixture
from .objective import SampleCosts, sample_cost, sample_cost_grad
from .parametrize import Parametrization
from .projection import project
from .tuner import Tuner

__all__ = ["Bound", "parametrization", "stability_constraint", "sample_costs", "gradient_group", "loss_fn",
           "train_loss"]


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
    return functools.partial(_constraint_values, tuner.spec, c, base)


def _constraint_values(spec, constraint, base, theta):
    g = Parametrization(base, spec.tunable).to_gains(theta)
    return spec.constraint(g, margin_bounds(constraint.bounds, g), constraint.state)


@functools.partial(trace_cache.program, static_argnums=(0, 1))
def _smallest_constraint(spec, constraint, base, theta):
    """min over the constraint's values at theta, for ``restore``'s first test: one program per
    (controller, constraint) and process, whatever the base gains and the rest of the tuner (a
    closure jitted afresh in each run traced and compiled it again every time)."""
    return jnp.min(_constraint_values(spec, constraint, base, theta))


@functools.partial(trace_cache.program, static_argnums=(0, 1))
def _projection(spec, constraint, base, x, iters):
    """``projection.project`` of x onto {constraint >= floor} in at most ``iters`` (a traced
    int) Gauss-Newton updates, (point, constraint values there, updates used): one program per
    (controller, constraint) and process for the step's proposal, every descent trial and
    ``restore``'s projection, whatever the rest of the tuner."""
    return project(functools.partial(_constraint_values, spec, constraint, base), x, constraint.floor, iters)


@functools.partial(trace_cache.program, static_argnums=(0, 1))
def _soft_smallest(spec, constraint, base, x):
    """Value and gradient of the soft minimum (temperature 0.01) of the constraint values at x:
    the objective of ``restore``'s ascent, compiled once per (controller, constraint)."""
    return jax.value_and_grad(lambda t: softmin(_constraint_values(spec, constraint, base, t), 0.01))(x)


def _bound(tuner, base):
    v = stability_constraint(tuner, base)
    return None if v is None else Bound(v, tuner.constraint.floor, tuner.constraint.iters)


def sample_costs(tuner: Tuner, base, theta, batch, mode: Optional[str] = None):
    """Per-sample costs (``SampleCosts``) at theta, and with ``mode`` "reverse"/"forward" their
    gradients G (B, n): ``vmap`` of one sample's rollout, split over the devices by ``shard_map``
    when the batch divides evenly."""
    if isinstance(batch, Mixture):
        return _mixture_costs(tuner, base, theta, batch, mode)
    par = parametrization(tuner, base)
    cfg = tuner.train_config

    def one(th, sc):
        out = sample_cost(cfg, par.to_gains(th), sc, tuner.objective)
        return out.J, out

    fused_fn = None
    if mode is None:
        fn = lambda th, sc: one(th, sc)[1]  # noqa: E731
    elif mode == "reverse":
        def fn(th, sc):
            (_, out), g = jax.value_and_grad(one, has_aux=True)(th, sc)
            return out, g

        if cfg.remat:
            # Groups by the fused engine: the rollout's explicit reverse pass (residual buffers
            # kept from block to block, packed; docs/performance.md, "The residual buffers,
            # owned"), chained through the gains. Under vmap it gained nothing.
            def fused_fn(th, sc):
                gains, to_gains_vjp = jax.vjp(par.to_gains, th)
                out, ct_gains = sample_cost_grad(cfg, gains, sc, tuner.objective)
                return out, to_gains_vjp(ct_gains)[0]
    else:
        def fn(th, sc):
            return one(th, sc)[1], jax.jacfwd(lambda t: one(t, sc)[0])(th)
    # Costs alone (the descent check, validation): the fused engine (ftcjax.soa). Reverse mode in
    # groups whose residuals stay small (``gradient_group``), each group by the fused engine from
    # FUSED_GRADIENT_MIN_GROUP rows, by vmap below (docs/performance.md); forward mode by vmap.
    if mode is None:
        local = soa_vmap(fn, in_axes=(None, 0))
    elif mode != "reverse":
        local = jax.vmap(fn, in_axes=(None, 0))
    else:
        steps = cfg.log_every if cfg.remat else cfg.n_steps
        size = jnp.dtype(batch.x0.vel_w.dtype).itemsize
        local = functools.partial(_grouped, fn, fused_fn or fn, steps, size)
    n_dev = jax.device_count()
    if n_dev > 1 and ftcjax.batch_size(batch) % n_dev == 0:
        spec = PartitionSpec("samples")
        local = jax.shard_map(local, mesh=ftcjax.sample_mesh(), in_specs=(PartitionSpec(), spec), out_specs=spec,
                              check_vma=False)
    return local(theta, batch)


GROUP_RESIDUAL_BYTES = 256 * 100 * 8
"""A gradient's group of samples times its remat block's steps times the item size, at most: the
block's stored residuals (~290 values per sample-step, ~420 before the rotation's hand-written
derivative) then stay under ~60 MB. At 512 flights per device x blocks of 100 steps in float64
(~170 MB in one vmap, then) the gradient of sampled batches ran 19-24 % faster in groups of 256
or 128 (docs/performance.md, "The gradient in groups"); re-checked with the rule, 256 still
holds ("The rotation's derivative")."""


def gradient_group(n: int, block_steps: int, itemsize: int) -> int:
    """The group size for the reverse-mode gradient of ``n`` samples on one device, whose remat
    blocks are ``block_steps`` steps of ``itemsize``-byte floats: n itself when it is within
    ``GROUP_RESIDUAL_BYTES``, else the largest divisor of n in (g_max / 2, g_max] (n when there is
    none). Float32 at blocks of 100: groups of up to 512; float64: 256."""
    g_max = max(1, GROUP_RESIDUAL_BYTES // (int(block_steps) * int(itemsize)))
    if n <= g_max:
        return n
    return next((g for g in range(g_max, g_max // 2, -1) if n % g == 0), n)


FUSED_GRADIENT_MIN_GROUP = 64
"""The smallest group whose reverse-mode gradient runs by the fused engine (``soa_vmap``) rather
than ``jax.vmap``. The tuner's gradient (float64, blocks of 100 steps, one device, both programs in
one process, alternated): the fused one took 1.05x the vmapped one's time at 32 rows, 0.93x at 64,
0.86x at 128 and 0.76x at 256, with the same compile time (docs/performance.md, "The tuner's
gradient by the fused engine")."""


def gradient_engine(group: int):
    """The vectorisation of a reverse-mode gradient group of ``group`` rows: ``soa_vmap`` from
    ``FUSED_GRADIENT_MIN_GROUP`` rows, ``jax.vmap`` below."""
    return soa_vmap if group >= FUSED_GRADIENT_MIN_GROUP else jax.vmap


def _grouped(fn, fused_fn, block_steps, itemsize, theta, batch):
    """One sample's costs and gradient over ``batch``, vectorised by ``gradient_engine`` in
    ``gradient_group``'s groups one after another (``ftcjax.batching.in_groups``): ``fused_fn``
    where the fused engine runs the groups, ``fn`` where vmap does (the same values to round-off)."""
    n = ftcjax.batch_size(batch)
    g = gradient_group(n, block_steps, itemsize)
    engine = gradient_engine(g)
    vf = engine(fused_fn if engine is soa_vmap else fn, in_axes=(None, 0))
    if g == n:
        return vf(theta, batch)
    return in_groups(lambda b: vf(theta, b), g, batch)


def _mixture_costs(tuner, base, theta, mix: Mixture, mode):
    """Each family's per-sample costs (and gradients), concatenated, each scaled by w_f B / B_f
    (``tuning.mixture``): the objective's mean over them is the weighted mixture of the families'."""
    outs = [sample_costs(tuner, base, theta, b, mode) for b in mix.batches]
    costs = [o if mode is None else o[0] for o in outs]
    sc = SampleCosts(J=jnp.concatenate([c.J * s for c, s in zip(costs, mix.scales(), strict=True)]),
                     crashed=jnp.concatenate([c.crashed for c in costs]),
                     rmse=jnp.concatenate([c.rmse for c in costs]))
    if mode is None:
        return sc
    return sc, jnp.concatenate([o[1] * s for o, s in zip(outs, mix.scales(), strict=True)])


def loss_fn(tuner: Tuner, base):
    """(theta, batch) -> (loss, aux): the training loss by the path ``step`` runs (the per-sample
    costs of ``sample_costs``, aggregated by the tuner's objective), for gradient checks and your
    own loops. aux: n_diverged (crashed samples, counted in the loss), rmse (mean RMSE of the
    others, m)."""

    def f(theta, batch):
        sc = sample_costs(tuner, base, theta, batch)
        rmse = _mean_ok(sc.rmse, ~sc.crashed)
        return tuner.objective.aggregate(sc.J), dict(n_diverged=jnp.sum(sc.crashed), rmse=rmse)

    return f


def _programs_tuner(tuner):
    return (tuner.for_programs(),)


@functools.partial(trace_cache.program, static_argnums=0, canonical=_programs_tuner)
def train_loss(tuner: Tuner, base, theta, batch):
    """The training loss at theta on ``batch``: one forward batch rollout of the training
    controller (its per-sample costs aggregated by the objective). One compiled program serves
    ``init`` and every trial of the descent check."""
    return tuner.objective.aggregate(sample_costs(tuner, base, theta, batch).J)
