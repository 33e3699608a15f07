"""The machine's speed at one moment, by two fixed workloads, so that timings taken in
different hours can be compared.

This machine's speed moves by up to ~3x from hour to hour (other work shares its cores), and the
engine's figures move with it. A timing recorded with a gauge reading beside it can be compared
with another: divide each by its gauge, or compare only runs whose gauges agree.

* ``loop_us``: microseconds per iteration of a fixed ``lax.fori_loop`` run on every device at
  once (``shard_map``), whose body is a chain of small elementwise kernels split by reductions
  over 32 numbers, the shape of the engine's launch-bound loops (a tuner flight per device is 32
  samples). Each timing lasts ~0.2 s, long enough that time taken by other work on the cores
  shows in it, and the reading is the median of ``repeats``.
* ``matmul_gflops``: a 512 x 512 float64 matrix product in NumPy (its threads on every core),
  the median of ``repeats``, in Gflop/s: the cores' arithmetic rate, which the loop does not
  measure.

``reading()`` takes both (~1 s after a ~0.2 s compilation); ``python -m experiments.gauge``
prints one reading as JSON.
"""

from __future__ import annotations

import functools
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import ftcjax  # noqa: F401  (its XLA flags: with multi-output fusion off the loop reads ~5x slower)

LOOP_ITERS = 300_000
LOOP_KERNELS = 8        # reduction-split stages per iteration
LOOP_WIDTH = 32         # per device
MATMUL_N = 512
MATMUL_REPEATS = 20     # products per timing (~0.1 s)

@functools.cache
def _loop():
    """(the loop compiled for this process's devices, its input)."""
    def body(_, x):
        for _ in range(LOOP_KERNELS):
            x = jnp.cos(x) * (1.0 + 1e-3 * jnp.sum(x))     # the sum ends a fusion
        return x

    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("d",))
    spec = jax.sharding.PartitionSpec("d")
    f = jax.jit(jax.shard_map(lambda x: jax.lax.fori_loop(0, LOOP_ITERS, body, x), mesh=mesh, in_specs=spec,
                              out_specs=spec))
    x = jax.device_put(jnp.linspace(0.0, 1.0, LOOP_WIDTH * len(jax.devices()), dtype=jnp.float32),
                       jax.sharding.NamedSharding(mesh, spec))
    return f.lower(x).compile(), x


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
        for _ in range(MATMUL_REPEATS):
            a @ a
        mm.append((time.perf_counter() - t0) / MATMUL_REPEATS)
    return {"loop_us": round(float(np.median(loop)) / LOOP_ITERS * 1e6, 3),
            "matmul_gflops": round(2 * MATMUL_N ** 3 / float(np.median(mm)) / 1e9, 2),
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def span(before: dict, after: dict) -> dict:
    """The readings taken before and after a measurement, and their mean ``loop_us``, the figure
    a timing taken between them is compared by."""
    return {"before": before, "after": after, "loop_us": round((before["loop_us"] + after["loop_us"]) / 2, 3)}


def worker(args=None):
    """Print one reading as JSON (``python -m experiments.gauge``; the benchmark's gauge worker)."""
    print(json.dumps(reading()))


if __name__ == "__main__":
    worker()
