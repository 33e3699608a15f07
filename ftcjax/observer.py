"""Finite-time disturbance observers: the multivariable super-twisting observer of Eq. (19),
instantiated for the velocity loop (Eq. 21) and the angular-rate loop (Eq. 22).

For ``dx/dt = f(x) + K_u u + d(t)`` with ``||dd/dt|| <= c_d`` the observer

    dx_hat/dt = f(x) + K_u u - K_1 ||e||^(1/2) sign(e) + d_hat,    dd_hat/dt = -K_2 sign(e),

with ``e = x_hat - x`` and the multivariable ``sign(e) = e/||e||``, reaches ``x_hat = x`` and
``d_hat = d`` in finite time when ``K_1 > 3 c_d / sqrt(K_2 - c_d)`` and ``K_2 > 2 c_d``
(Lemma 4, Eq. 17; docs/readings.md). Note ``||dd_hat/dt|| = K_2`` away from e = 0: the estimate slews at
most ``K_2`` per second.

The observer is an init/update pair of pure functions over ``ObserverState``; ``update`` takes one
forward-Euler step of length dt (the controller is sampled every dt).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .numerics import smooth_vsig
from .types import pytree

__all__ = ["ObserverState", "observer_init", "observer_derivative", "observer_update"]


@pytree
class ObserverState:
    """x_hat: (n,) estimate of the measured state; d_hat: (n,) estimate of the lumped disturbance."""

    x_hat: jax.Array
    d_hat: jax.Array


def observer_init(x0) -> ObserverState:
    """x_hat(0) = x(0), d_hat(0) = 0 (docs/readings.md, unspecified initial states)."""
    return ObserverState(x_hat=x0, d_hat=jnp.zeros_like(x0))


def observer_derivative(obs: ObserverState, x, f_known, K1, K2, sign_eps: float = 0.0) -> ObserverState:
    """Right-hand side of Eq. (19) (and so of Eq. 21, 22).

    Args:
      obs: observer state.
      x: (n,) measured state (V for Eq. 21, omega for Eq. 22).
      f_known: (n,) the known part f(x) + K_u u (U_V + g e3 for Eq. 21, U_M for Eq. 22).
      K1, K2: observer gains (K_1d, K_2d or K_3d, K_4d).
      sign_eps: smooth-surrogate width (0: exact multivariable sign).
    """
    e = obs.x_hat - x
    dx_hat = f_known - K1 * smooth_vsig(e, 0.5, sign_eps) + obs.d_hat    # Eq. (19), (21), (22)
    dd_hat = -K2 * smooth_vsig(e, 0.0, sign_eps)                          # Eq. (19), (21), (22)
    return ObserverState(x_hat=dx_hat, d_hat=dd_hat)


def observer_update(obs: ObserverState, x, f_known, K1, K2, dt, sign_eps: float = 0.0) -> ObserverState:
    """One forward-Euler step of Eq. (19) of length dt."""
    d = observer_derivative(obs, x, f_known, K1, K2, sign_eps)
    return ObserverState(x_hat=obs.x_hat + dt * d.x_hat, d_hat=obs.d_hat + dt * d.d_hat)
