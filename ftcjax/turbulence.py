"""Dryden turbulence (MIL-F-8785C / MIL-HDBK-1797), synthesised as a random-phase sum of cosines.

The three turbulence components in wind axes (u along the mean wind, v horizontal across it, w
vertical, down positive) have the Dryden spectra, in temporal frequency omega = V Omega
(Taylor's frozen-turbulence hypothesis with advection speed V):

    Phi_u(omega) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u omega / V)^2)
    Phi_v(omega) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v omega / V)^2) / (1 + (L_v omega / V)^2)^2

(Phi_w as Phi_v with L_w, sigma_w), one-sided over omega >= 0, integrating to sigma^2.

Synthesis (the spectral representation of a stationary Gaussian process): for each axis,
``n`` frequencies omega_k, one per equal-width band of [0, omega_max] at a uniformly random
position inside it, amplitude a_k = sqrt(2 Phi(omega_k) d_omega), and independent uniform phases:

    s(t) = sum_k a_k cos(omega_k t + phi_k),     E[s^2] = sum_k a_k^2 / 2 ~ int_0^omega_max Phi.

The result is a deterministic, smooth function of t given the PRNG key: it is evaluated inside
the scan at every integrator stage at no state cost, is reproducible on any device count, and
is differentiable (it does not depend on the gains at all). Low-altitude scales and intensities
(MIL-F-8785C, h in feet): L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2,
sigma_w = 0.1 W_20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["dryden_psd", "low_altitude", "dryden_components", "turbulence_signal"]

FT = 0.3048


def dryden_psd(omega, sigma, L, V, axis):
    """One-sided Dryden PSD, (m/s)^2 / (rad/s), of axis 0 (u) or 1, 2 (v, w) at omega (rad/s)."""
    x = (L * omega / V) ** 2
    if axis == 0:
        return sigma ** 2 * 2.0 * L / (jnp.pi * V) / (1.0 + x)
    return sigma ** 2 * L / (jnp.pi * V) * (1.0 + 3.0 * x) / (1.0 + x) ** 2


def low_altitude(h, W20):
    """MIL-F-8785C low-altitude model: (sigma (3,), L (3,)) in m/s and m for altitude h (m) and
    the wind speed W20 at 20 ft (m/s). h is clipped to [10 ft, 1000 ft], the model's range."""
    hf = jnp.clip(jnp.asarray(h) / FT, 10.0, 1000.0)
    d = 0.177 + 0.000823 * hf
    Lw, Luv = hf * FT, hf / d ** 1.2 * FT
    sw = 0.1 * jnp.asarray(W20)
    suv = sw / d ** 0.4
    return jnp.stack([suv, suv, sw]), jnp.stack([Luv, Luv, Lw])


def dryden_components(key, sigma, L, V, n=24, omega_max=None):
    """Amplitudes, frequencies and phases, each (n, 3), of the three wind-axis components.

    sigma, L: (3,) intensities (m/s) and scales (m); V: advection speed (m/s, > 0);
    omega_max: top of the synthesised band (default 20 V / min(L): the spectrum there is < 1/400
    of its peak)."""
    sigma, L = jnp.asarray(sigma), jnp.asarray(L)
    dtype = sigma.dtype
    V = jnp.asarray(V, dtype)
    wmax = 20.0 * V / jnp.min(L) if omega_max is None else jnp.asarray(omega_max, dtype)
    k1, k2 = jax.random.split(key)
    dw = wmax / n
    u = jax.random.uniform(k1, (n, 3), dtype)
    omega = (jnp.arange(n, dtype=dtype)[:, None] + u) * dw
    phi = jax.random.uniform(k2, (n, 3), dtype, 0.0, 2.0 * np.pi)
    psd = jnp.stack([dryden_psd(omega[:, j], sigma[j], L[j], V, j) for j in range(3)], axis=1)
    return jnp.sqrt(2.0 * psd * dw), omega, phi


def turbulence_signal(t, amp, freq, phase):
    """s(t) = sum_k amp_k cos(freq_k t + phase_k) per axis: (3,) for (n, 3) inputs; zeros when n = 0."""
    return jnp.sum(amp * jnp.cos(freq * t + phase), axis=0)
