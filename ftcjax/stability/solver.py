"""The max-min over the log-weights: argmax_z softmin(relative margins of one loop).

Every relative margin is concave in z (terms.py), so the soft minimum is concave too; a damped
Newton method with backtracking and a unit trust region finds its maximum (at most 10 variables),
with continuation in the soft-min temperature (1 -> TAU) so that the kinks of the exact minimum
do not stall it (docs/stability.md 1.3). Log-weights are kept in [-Z_MAX, Z_MAX].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .terms import Loop, loop_margins

__all__ = ["TAU", "Z_MAX", "softmin", "relative", "solve_weights"]

TAU = 1e-3       # soft-min temperature on relative margins: within TAU ln(n) of the exact minimum
Z_MAX = 30.0     # |log weight| bound (weights between 1e-13 and 1e13)
_NEWTON_ITERS = 12  # per temperature stage
_STAGES = 8


def softmin(r, tau=TAU):
    return -tau * jax.nn.logsumexp(-r / tau)


def relative(loop: Loop, g, b, z, saturating, mask=None):
    """(n_conditions,) relative margins C / gain; ``mask``: conditions left out never bind."""
    C, gains, _ = loop_margins(loop, g, b, z, saturating)
    r = jnp.stack([C[k] / jnp.maximum(gains[k], 1e-9) for k in loop.names])  # a zero gain: very negative, finite
    return r if mask is None else jnp.where(mask, r, 1e3)


def solve_weights(loop: Loop, g, b, saturating, mask=None):
    """The log-weights z* maximising the smooth minimum of the loop's relative margins."""
    n = loop.n_vars
    dtype = jnp.result_type(g.alpha1)
    taus = jnp.asarray(np.geomspace(1.0, TAU, _STAGES), dtype)

    def newton(z, tau):
        obj = lambda t: softmin(relative(loop, g, b, t, saturating, mask), tau)  # noqa: E731
        gr, H = jax.grad(obj)(z), jax.hessian(obj)(z)
        lam = 1e-9 + 1e-6 * jnp.max(jnp.abs(jnp.diag(H)))
        step = jnp.linalg.solve(H - lam * jnp.eye(n, dtype=dtype), -gr)
        step = jnp.where(jnp.all(jnp.isfinite(step)), step, gr)
        step = step * jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.linalg.norm(step), 1e-30))  # trust region 1
        f0 = obj(z)

        def shrink(i, s):   # halve until the objective does not decrease (concave: terminates)
            ok = obj(jnp.clip(z + s, -Z_MAX, Z_MAX)) >= f0
            return jnp.where(ok, s, 0.5 * s)

        step = jax.lax.fori_loop(0, 12, shrink, step)
        new = jnp.clip(z + step, -Z_MAX, Z_MAX)
        return jnp.where(obj(new) >= f0, new, z)

    def stage(z, tau):
        return jax.lax.fori_loop(0, _NEWTON_ITERS, lambda _, t: newton(t, tau), z), None

    z, _ = jax.lax.scan(stage, jnp.zeros((n,), dtype), taus)
    return z
