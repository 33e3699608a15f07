"""The margin algebra of Theorems 6 and 7: Lyapunov parts, cross terms, conditions.

Everything here is a table: each loop (inner, Theorem 6; outer, Theorem 7) has

* **parts**: the pieces of its Lyapunov function that carry one free weight lambda > 0. Parts
  whose cross terms must cancel share one weight (the omega_e and xi_M pieces through the U_M1
  terms of Eq. 49b/50; the V_e and xi_t pieces through the U_t1 terms of Eq. 58/59), so they form
  one part. The first part's weight is fixed to 1 (a common factor changes no margin).
* **conditions** (Eq. 52, 62): each belongs to a part and has a leading gain.
* **cross terms** k X^c Y^d (c + d = 1 + alpha1, in the homogeneous variables of
  docs/stability.md 1.1), each found in the derivative of one part (its source) and split by
  Lemma 1 with its own Young weight w into k c/(c+d) w X^(1+a), charged to X's condition, and
  k d/(c+d) w^(-c/d) Y^(1+a), charged to Y's condition. A charge is scaled by
  lambda_source / lambda_part(condition), since each condition is normalised by the weight of
  its own part.

In the log-weights z = (log w ..., log lambda ...) every relative margin is 1 minus a sum of
exponentials of affine functions of z: concave. The derivative bounds that produce the
coefficients are derived in docs/stability.md (sections cited per term) and tested against
autodiff in tests/test_stability_bounds.py.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp

__all__ = ["CrossTerm", "Condition", "Loop", "LOOPS", "INNER", "OUTER", "exponent_table", "loop_margins",
           "omega_d_rate_coef", "V_d_rate_coef", "U_vd_rate_coef", "c_n", "K_gamma1_factor", "sat_gamma"]


def exponent_table(a):
    """alpha1 -> every exponent of the derivation (docs/stability.md 1.1, 3.5, 4.2)."""
    return dict(a=a, c2=2 * a - 1, ma=2 - a, c3=jnp.maximum(3 * a - 2, 0.0), d3=3 - 2 * a,
                alpha2=2 - 1 / a, alpha3=(3 * a - 2) / (2 * a - 1))


# ---- the derivative bounds (coefficients of the cross terms), docs/stability.md 2.2-3.5 -------

def omega_d_rate_coef(K_q, a):
    """[2.2] || d/dt omega_e,d || from the part of dq_e,v/dt that omega_e,d drives: it is radial,
    (1/2) q_e,w omega_e,d, and the Jacobian of vsig(., a) has radial eigenvalue a ||q_e,v||^(a-1),
    so the norm is exactly (1/2) a K_q^2 |q_e,w| ||q_e,v||^(2a-1) <= this * ||q_e,v||^(2a-1)."""
    return 0.5 * a * K_q ** 2


def V_d_rate_coef(K_P, a):
    """[3.2] || d/dt V_d || from the part of dP_e/dt that V_d drives (-K_P vsig(P_e, a), radial):
    exactly this * ||P_e||^(2a-1)."""
    return a * K_P ** 2


def U_vd_rate_coef(K, alpha2):
    """[3.5] || d/dt (K vsig(x, alpha2)) || from the radial part -K vsig(x, alpha2) of dx/dt
    (x = V_e with K = K_V, x = V_t - V_d with K = K_Vf): exactly this * ||x||^(2 alpha2 - 1)."""
    return alpha2 * K ** 2


def c_n(a, n=3):
    """[2.3] Hoelder between l_{2(2a-1)} and l_{1+a} on n components:
    ||xi^(2a-1)||_2 <= c_n Xi^(2a-1), c_n = n^(max(0, 1/2 - (2a-1)/(1+a)))."""
    return float(n) ** jnp.maximum(0.5 - (2 * a - 1) / (1 + a), 0.0)


def K_gamma1_factor(alpha3):
    """[3.5] K_gamma,1 / K_gamma = 2^(-(1+alpha3)/2) (Lemma 2 and gamma_1^2 + gamma_2^2 >=
    ||gamma_e||^2 / 2 while gamma_3 >= 0)."""
    return 2.0 ** (-(1 + alpha3) / 2)


def sat_gamma(a, K_f):
    """[2.4] gamma_xi,2: Lemma 1 on |xi| |U|^a / K_f against the -|U|^(1+a) of f_chi, with the
    forced weight w = (a/((1+a) K_f))^a that exactly uses up |U|^(1+a)."""
    return (a / ((1 + a) * K_f)) ** a / ((1 + a) * K_f)


# ---- the tables ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class CrossTerm:
    """k X^c Y^d in the derivative of part ``source``, charged to conditions ``x`` and ``y``.
    ``gammas``: the paper's names of the two charges (summed with the other terms of that name)."""
    name: str
    source: str
    x: str
    y: str
    coef: Callable
    c: Callable
    d: Callable
    gammas: tuple
    section: str


@dataclasses.dataclass(frozen=True)
class Condition:
    name: str
    part: str
    gain: Callable
    gain_name: str


@dataclasses.dataclass(frozen=True)
class Loop:
    name: str
    parts: tuple
    conditions: tuple
    terms: tuple
    saturating: Callable       # (g, e) -> {condition: gamma added while an input saturates}

    @property
    def names(self):
        return tuple(c.name for c in self.conditions)

    @property
    def n_vars(self):
        return len(self.terms) + len(self.parts) - 1


_one = lambda g, b, e: jnp.ones_like(e["a"])  # noqa: E731

_INNER = Loop(
    name="inner",
    parts=("q", "omega_f", "omega_e+xi_M"),
    conditions=(
        Condition("C_qv", "q", lambda g, e: g.K_q, "K_q"),
        Condition("C_omega_f", "omega_f", lambda g, e: g.K_omegaf, "K_omegaf"),
        Condition("C_omega_e", "omega_e+xi_M", lambda g, e: g.K_omega, "K_omega"),
        Condition("C_xi", "omega_e+xi_M", lambda g, e: g.K_chiM / g.K_chiMf, "K_chiM/K_chiMf"),
    ),
    terms=(
        CrossTerm("q_v.omega_e", "q", "C_qv", "C_omega_e", _one, lambda e: 1.0, lambda e: e["a"],
                  ("gamma_q1", "gamma_omegae1"), "2.1"),
        CrossTerm("q_v.omega_ef", "q", "C_qv", "C_omega_f", _one, lambda e: 1.0, lambda e: e["a"],
                  ("gamma_q1", "gamma_omegaf1"), "2.1"),
        CrossTerm("omega_d rate", "omega_f", "C_qv", "C_omega_f",
                  lambda g, b, e: omega_d_rate_coef(g.K_q, e["a"]), lambda e: e["c2"], lambda e: e["ma"],
                  ("gamma_q2", "gamma_omegaf2"), "2.2"),
        CrossTerm("xi_M in U_M,c", "omega_e+xi_M", "C_omega_e", "C_xi",
                  lambda g, b, e: c_n(e["a"]) * jnp.ones_like(e["a"]), lambda e: e["ma"], lambda e: e["c2"],
                  ("gamma_omegae2", "gamma_xi1"), "2.3"),
    ),
    saturating=lambda g, e: {"C_xi": ("gamma_xi2", sat_gamma(e["a"], g.K_chiMf))},
)

_OUTER = Loop(
    name="outer",
    parts=("P", "V_f", "V_e+xi_t", "gamma_e"),
    conditions=(
        Condition("C_Pe", "P", lambda g, e: g.K_P, "K_P"),
        Condition("C_Vef", "V_f", lambda g, e: g.K_Vf, "K_Vf"),
        Condition("C_Ve", "V_e+xi_t", lambda g, e: g.K_V, "K_V"),
        Condition("C_xi_t", "V_e+xi_t", lambda g, e: g.K_chit / g.K_chitf, "K_chit/K_chitf"),
        Condition("C_gamma_e", "gamma_e", lambda g, e: K_gamma1_factor(e["alpha3"]) * g.K_gamma,
                  "K_gamma1 = 2^-(1+alpha3)/2 K_gamma"),
    ),
    terms=(
        CrossTerm("P_e.V_e", "P", "C_Pe", "C_Ve", _one, lambda e: 1.0, lambda e: e["a"],
                  ("gamma_P1", "gamma_Ve1"), "3.1"),
        CrossTerm("P_e.V_ef", "P", "C_Pe", "C_Vef", _one, lambda e: 1.0, lambda e: e["a"],
                  ("gamma_P1", "gamma_Vf1"), "3.1"),
        CrossTerm("V_d rate", "V_f", "C_Pe", "C_Vef",
                  lambda g, b, e: V_d_rate_coef(g.K_P, e["a"]), lambda e: e["c2"], lambda e: e["ma"],
                  ("gamma_P2", "gamma_Vf2"), "3.2"),
        CrossTerm("thrust direction", "V_e+xi_t", "C_Ve", "C_gamma_e",
                  lambda g, b, e: b.F_max * jnp.ones_like(e["a"]), lambda e: e["ma"], lambda e: e["c2"],
                  ("gamma_Ve2", "gamma_gammae1"), "3.3"),
        CrossTerm("xi_t in u_t,c", "V_e+xi_t", "C_Ve", "C_xi_t", _one, lambda e: e["ma"], lambda e: e["c2"],
                  ("gamma_Ve2", "gamma_xit1"), "3.3"),
        CrossTerm("R3d rate (K_V)", "gamma_e", "C_Ve", "C_gamma_e",
                  lambda g, b, e: b.C_U * U_vd_rate_coef(g.K_V, e["alpha2"]), lambda e: e["c3"],
                  lambda e: e["d3"], ("gamma_Ve3", "gamma_gammae2"), "3.5"),
        CrossTerm("R3d rate (K_Vf)", "gamma_e", "C_Vef", "C_gamma_e",
                  lambda g, b, e: b.C_U * U_vd_rate_coef(g.K_Vf, e["alpha2"]), lambda e: e["c3"],
                  lambda e: e["d3"], ("gamma_Vf3", "gamma_gammae2"), "3.5"),
    ),
    saturating=lambda g, e: {"C_xi_t": ("gamma_xit2", sat_gamma(e["a"], g.K_chitf))},
)

LOOPS = {"inner": _INNER, "outer": _OUTER}
INNER = _INNER.names   # Eq. (52), the fourth condition read as C_xi
OUTER = _OUTER.names   # Eq. (62)


def loop_margins(loop: Loop, g, b, z, saturating: bool):
    """Absolute margins C (gain units), leading gains, and every gamma of one loop at log-weights
    z = (log w for each cross term, log lambda for each part but the first)."""
    e = exponent_table(g.alpha1)
    nt = len(loop.terms)
    logw = {p: (jnp.zeros_like(z[0]) if i == 0 else z[nt + i - 1]) for i, p in enumerate(loop.parts)}
    part_of = {c.name: c.part for c in loop.conditions}
    charges = {c.name: [] for c in loop.conditions}
    gammas = {}
    for i, t in enumerate(loop.terms):
        k, c, d = t.coef(g, b, e), t.c(e), t.d(e)
        s = c + d
        gx = k * c / s * jnp.exp(z[i] + logw[t.source] - logw[part_of[t.x]])
        gy = k * d / s * jnp.exp(-z[i] * c / d + logw[t.source] - logw[part_of[t.y]])
        for cond, name, v in ((t.x, t.gammas[0], gx), (t.y, t.gammas[1], gy)):
            charges[cond].append(v)
            gammas[name] = gammas.get(name, 0.0) + v
    if saturating:
        for cond, (name, v) in loop.saturating(g, e).items():
            charges[cond].append(v)
            gammas[name] = gammas.get(name, 0.0) + v
    else:
        for _cond, (name, v) in loop.saturating(g, e).items():
            gammas[name] = 0.0 * v
    gains = {c.name: c.gain(g, e) for c in loop.conditions}
    C = {n: gains[n] - sum(charges[n]) for n in gains}
    if loop.name == "outer":
        gammas["K_gamma1"] = gains["C_gamma_e"]
    return C, gains, gammas
