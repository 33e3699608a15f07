"""The measurement model between the plant and the controller: noise, bias and delay.

A controller sees ``measure(...)`` of the true state instead of the state itself when the scenario
carries ``SensorParams`` (``Scenario.sensors``; ``None``, the default, is a perfect sensor and
costs nothing: results are bitwise those without a sensor model):

* additive noise on position, velocity and body rate, and a small rotation of the attitude
  (rotation-vector noise), each component with its own standard deviation;
* a constant bias on each of them;
* a delay of ``delay`` whole steps (0 .. ``buffer``; ``buffer`` is static, the delay per sample
  dynamic), through a ring buffer of past measurements carried in the loop.

Noise at step k is drawn from ``fold_in(key, k)`` with the sample's own key, so a run is
reproducible and a sample can be regenerated alone. The motor states ``u_a`` are not measured
(no controller here reads them) and pass through.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import quaternion as quat
from .params import as_float, check_finite_leaves
from .types import PlantState, is_concrete, pytree, static_field

__all__ = ["SensorParams", "measure", "sensor_init", "sensor_update"]


@pytree
class SensorParams:
    """Noise standard deviations (pos_std m, vel_std m/s, att_std rad, rate_std rad/s, each (3,)),
    biases (pos_bias, vel_bias, att_bias (a rotation vector), rate_bias, each (3,)), the delay in
    steps (int32, 0 .. buffer), the PRNG key ((2,) uint32) and the static buffer length."""

    pos_std: jax.Array
    vel_std: jax.Array
    att_std: jax.Array
    rate_std: jax.Array
    pos_bias: jax.Array
    vel_bias: jax.Array
    att_bias: jax.Array
    rate_bias: jax.Array
    delay: jax.Array
    key: jax.Array
    buffer: int = static_field(0)

    @classmethod
    def make(cls, pos_std=0.0, vel_std=0.0, att_std=0.0, rate_std=0.0, pos_bias=0.0, vel_bias=0.0,
             att_bias=0.0, rate_bias=0.0, delay=0, buffer=None, seed=0, dtype=None):
        """Scalars broadcast to the three axes; ``buffer`` defaults to ``delay``."""
        v = lambda x: jnp.broadcast_to(as_float(x, dtype), (3,))  # noqa: E731
        for name, x in (("delay", delay), ("buffer", buffer)):
            if x is None:
                continue
            a = np.asarray(x)
            if (
                a.dtype == bool
                or not np.issubdtype(a.dtype, np.number)
                or not np.all(a == np.round(a))
                or np.any(a < 0)
            ):
                raise ValueError(f"SensorParams.make: {name} must be a whole number of steps >= 0, got {x!r}")
        buffer = int(np.max(delay)) if buffer is None else int(buffer)
        return cls(pos_std=v(pos_std), vel_std=v(vel_std), att_std=v(att_std), rate_std=v(rate_std),
                   pos_bias=v(pos_bias), vel_bias=v(vel_bias), att_bias=v(att_bias), rate_bias=v(rate_bias),
                   delay=jnp.asarray(delay, jnp.int32), key=jax.random.PRNGKey(seed), buffer=buffer).validate()

    def validate(self, nb=0):
        for name in ("pos_std", "vel_std", "att_std", "rate_std", "pos_bias", "vel_bias", "att_bias", "rate_bias"):
            x = getattr(self, name)
            if tuple(np.shape(x))[nb:] != (3,):
                raise ValueError(f"SensorParams.{name} must have shape (3,), got {tuple(np.shape(x))}")
            if name.endswith("_std") and is_concrete(x) and not np.all(np.asarray(x) >= 0):
                raise ValueError(f"SensorParams.{name} must be >= 0, got {np.asarray(x)}")
        if not (isinstance(self.buffer, int) and 0 <= self.buffer <= 1000):
            raise ValueError(f"SensorParams.buffer must be an int in [0, 1000] (steps), got {self.buffer!r}")
        if is_concrete(self.delay) and not np.all(
            (np.asarray(self.delay) >= 0) & (np.asarray(self.delay) <= self.buffer)
        ):
            raise ValueError(
                f"SensorParams.delay must be in [0, buffer={self.buffer}] steps, got {np.asarray(self.delay)}"
            )
        check_finite_leaves("SensorParams", self)
        return self


def measure(s: SensorParams, x: PlantState, k) -> PlantState:
    """The state as measured at step k (noise from fold_in(key, k), plus the biases). The attitude
    error is a body-frame rotation q (x) exp(delta/2); a product of unit quaternions stays unit to
    round-off, and with zero noise and bias every field is returned bit for bit."""
    n = jax.random.normal(jax.random.fold_in(s.key, k), (4, 3), x.vel_w.dtype)
    dq = quat.from_rotvec(s.att_std * n[2] + s.att_bias)
    return x.replace(pos_w=x.pos_w + s.pos_std * n[0] + s.pos_bias, vel_w=x.vel_w + s.vel_std * n[1] + s.vel_bias,
                     quat=quat.mul(x.quat, dq), omega_b=x.omega_b + s.rate_std * n[3] + s.rate_bias)


def sensor_init(s: SensorParams, x0: PlantState):
    """The ring buffer of the last ``buffer + 1`` measurements, filled with the measurement at 0."""
    m0 = measure(s, x0, jnp.asarray(0, jnp.int32))
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (s.buffer + 1,) + a.shape), m0)


def sensor_update(s: SensorParams, buf, x: PlantState, k):
    """Push the measurement at step k; returns (new buffer, the measurement ``delay`` steps old)."""
    m = measure(s, x, k)
    buf = jax.tree_util.tree_map(lambda b, a: jnp.concatenate([a[None], b[:-1]], 0), buf, m)
    d = jnp.clip(s.delay, 0, s.buffer)
    return buf, jax.tree_util.tree_map(lambda b: jax.lax.dynamic_index_in_dim(b, d, 0, keepdims=False), buf)
