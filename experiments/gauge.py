"""The machine's speed at one moment, by two fixed workloads, so that timings taken in
different hours can be compared.

This machine's speed moves by up to ~3x from hour to hour (other work shares its cores), and the
engine's figures move with it. A timing recorded with a gauge reading beside it can be compared
with another: divide each by its gauge, or compare only runs whose gauges agree.

* ``loop_us``: microseconds per iteration of a fixed ``lax.fori_loop`` whose body is a chain of
  small elementwise kernels split by reductions over 32 numbers, the shape of the engine's
  launch-bound loops (a tuner flight per device is 32 samples). The best of ``repeats`` timings.
* ``matmul_gflops``: a 512 x 512 float64 matrix product in NumPy, the best of ``repeats``, in
  Gflop/s: the cores' arithmetic rate, which the loop does not measure.

``reading()`` takes both (~0.5 s after a ~0.1 s compilation); ``python -m experiments.gauge``
prints one reading as JSON.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

LOOP_ITERS = 4000
LOOP_KERNELS = 8        # reduction-split stages per iteration
LOOP_WIDTH = 32
MATMUL_N = 512

_compiled = {}


def _loop():
    if "loop" not in _compiled:
        def body(_, x):
            for _ in range(LOOP_KERNELS):
                x = jnp.cos(x) * (1.0 + 1e-3 * jnp.sum(x))     # the sum ends a fusion
            return x

        f = jax.jit(lambda x: jax.lax.fori_loop(0, LOOP_ITERS, body, x))
        x = jnp.linspace(0.0, 1.0, LOOP_WIDTH, dtype=jnp.float32)
        _compiled["loop"] = (f.lower(x).compile(), x)
    return _compiled["loop"]


def reading(repeats: int = 3) -> dict:
    """One gauge reading: ``loop_us``, ``matmul_gflops`` and the UTC time it was taken."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    f, x = _loop()
    f(x).block_until_ready()
    loop = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(x).block_until_ready()
        loop.append(time.perf_counter() - t0)
    a = np.linspace(0.0, 1.0, MATMUL_N * MATMUL_N).reshape(MATMUL_N, MATMUL_N)
    a @ a
    mm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ a
        mm.append(time.perf_counter() - t0)
    return {"loop_us": round(min(loop) / LOOP_ITERS * 1e6, 3),
            "matmul_gflops": round(2 * MATMUL_N ** 3 / min(mm) / 1e9, 2),
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def span(before: dict, after: dict) -> dict:
    """The readings taken before and after a measurement, and their mean ``loop_us``, the figure
    a timing taken between them is compared by."""
    return {"before": before, "after": after, "loop_us": round((before["loop_us"] + after["loop_us"]) / 2, 3)}


if __name__ == "__main__":
    print(json.dumps(reading()))
