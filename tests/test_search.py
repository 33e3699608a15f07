"""The one feasible-point search (``ftcjax.stability.ascend_then_pull_back``, behind both
``stability.nearest_feasible`` and ``tuning.restore``) on an analytic constraint: the disk
smallest(x) = 1 - ||x||, feasible with target 0.5 where ||x|| <= 0.5."""

import jax
import jax.numpy as jnp
import numpy as np

from ftcjax.stability import ascend_then_pull_back


def _smallest(x):
    return 1.0 - jnp.sqrt(jnp.sum(x * x))


def test_ascent_then_bisection_lands_on_the_boundary():
    """From (2, 1) the normalised ascent walks toward the centre in steps of 0.05 (history rises
    by at most 0.05 a step, the disk's constraint being 1-Lipschitz) until ||x|| <= 0.5; the
    bisection pulls back along the straight segment to the boundary: 30 halvings leave at most
    2^-30 of the segment (~2 m) between x and the boundary, far below the 1e-6 tolerance."""
    x0 = jnp.asarray([2.0, 1.0])
    vg = jax.value_and_grad(_smallest)
    x, hist = ascend_then_pull_back(vg, _smallest, x0, 0.5, iters=400, step=0.05, bisections=30)
    assert hist[0] == float(_smallest(x0)) and hist[-1] >= 0.5 > hist[-2]
    assert np.all(np.diff(hist) <= 0.05 + 1e-12) and np.all(np.diff(hist) > 0)
    assert abs(float(jnp.linalg.norm(x)) - 0.5) < 1e-6
    # the ascent of 1 - ||x|| runs straight toward the centre, and the pull-back along the same
    # line: x stays on the ray through x0 (2-D cross product 0 to round-off)
    xa, xb = np.asarray(x), np.asarray(x0)
    assert abs(xa[0] * xb[1] - xa[1] * xb[0]) < 1e-12 and xa @ xb > 0


def test_a_start_already_feasible_is_kept_and_a_nonfinite_gradient_stops():
    x0 = jnp.asarray([0.1, 0.0])
    x, hist = ascend_then_pull_back(jax.value_and_grad(_smallest), _smallest, x0, 0.5, bisections=30)
    assert len(hist) == 1 and np.array_equal(np.asarray(x), np.asarray(x0))
    nan_grad = lambda x: (0.0, jnp.full_like(x, jnp.nan))  # noqa: E731
    x, hist = ascend_then_pull_back(nan_grad, _smallest, jnp.asarray([3.0, 0.0]), 0.5)
    assert len(hist) == 1 and np.all(np.isfinite(np.asarray(x)))        # stopped, unchanged, finite
