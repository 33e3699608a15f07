"""The gain conditions of Theorems 6 and 7 (Eq. 52 and 62) as computed, differentiable margins.

The paper states its conditions as C > 0 for nine constants C = gain - sum of "proper constants
produced by inequality transformations" and never gives those constants. ``docs/stability.md``
redoes both proofs and derives every constant from Lemma 1 (Young's inequality) applied to a named
cross term with an explicit splitting weight, or from a stated bound. This module evaluates them.

Conventions (all derived in docs/stability.md, section numbers in brackets):

* Young's inequality (Lemma 1) for a cross term ``k X^c Y^d`` with c + d = 1 + alpha1 splits it
  with one weight w = exp(theta) into ``k c/(c+d) w X^(c+d)`` and
  ``k d/(c+d) w^(-c/d) Y^(c+d)``. **Each cross term has one weight, shared by the two conditions
  it feeds**: a loop (inner, Theorem 6; outer, Theorem 7) has one weight vector.
* Margins are reported absolute (``C``, the units of its gain) and relative (``C / gain``,
  dimensionless, at most 1). The weights of each loop maximise the smallest relative margin of
  that loop. The max-min is solved as the maximum of a soft minimum (log-sum-exp, temperature
  ``TAU``); every margin is concave in the log-weights, so this is a concave maximisation, solved
  by a damped Newton method. Its value is a lower bound on the exact max-min within
  ``TAU * ln(n)``. The weights are held fixed (stop-gradient) when differentiating with respect
  to the gains, which by Danskin's theorem gives the exact gradient of the smooth max-min.
* Two states of the anti-windup systems: ``"unsaturated"`` (U_t1 = 0, U_M1 = 0) and
  ``"saturating"`` (an input clipped; Young's inequality on xi U^alpha1 adds gamma_xi,2 and
  gamma_xi_t,2). The saturating state is the harder one.
* Bounds (``StabilityBounds``): F_max >= k_t0 u_t (the specific thrust), C_U >= 1/||U_v,d||
  (so that ||R3d'|| <= C_U ||U_v,d'||), and the disturbance-rate bounds of Assumption 1 used by
  the observer conditions (Eq. 17). ``full_envelope`` (default) and ``near_hover`` are provided.

What a positive margin guarantees, and what it takes as hypotheses, is listed in
docs/stability.md section 5 (in short: the homogeneous part of the Lyapunov derivative is
negative definite; the terms of the virtual-control derivatives that carry negative powers of an
error, the target-frame motion (C_1), the observer transient and the inner-loop residual are
hypotheses, as in the paper).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .params import Gains, NominalCoeffs, PlantParams, _arr, check_finite_leaves
from .types import is_concrete, pytree, tree_cast

__all__ = ["StabilityBounds", "StabilityReport", "margins", "check", "smallest_margin",
           "INNER", "OUTER", "OBSERVER", "EXPONENT", "STATES", "TAU"]

INNER = ("C_qv", "C_omega_f", "C_omega_e", "C_xi")  # Eq. (52), A13
OUTER = ("C_Pe", "C_Vef", "C_Ve", "C_xi_t", "C_gamma_e")  # Eq. (62)
OBSERVER = ("obs_F_k2", "obs_F_k1", "obs_M_k2", "obs_M_k1")  # Eq. (17) for DOs (21), (22)
EXPONENT = ("alpha1>1/2", "alpha1<=1", "alpha3>0")  # Remark 8, Eq. (33); docs/stability.md 4.2
STATES = ("unsaturated", "saturating")
TAU = 1e-3  # soft-min temperature on relative margins: the smooth max-min is within TAU*ln(9)
_NEWTON_ITERS = 12  # per temperature stage

# Which gain each condition is a margin of (the denominator of the relative margin).
GAIN_OF = {
    "C_qv": "K_q", "C_omega_f": "K_omegaf", "C_omega_e": "K_omega", "C_xi": "K_chiM/K_chiMf",
    "C_Pe": "K_P", "C_Vef": "K_Vf", "C_Ve": "K_V", "C_xi_t": "K_chit/K_chitf",
    "C_gamma_e": "K_gamma1 = 2^-(1+alpha3)/2 K_gamma",
}


@pytree
class StabilityBounds:
    """The bounds the conditions depend on (dynamic leaves, so they can be vmapped).

    F_max: bound on the specific thrust k_t0 u_t (m/s^2); multiplies the thrust-direction cross
      term of Eq. (58).
    C_U: bound on 1/||U_v,d|| (s^2/m), so that ||dR3d/dt|| <= C_U ||dU_v,d/dt|| (Eq. 36). Eq. (31)
      guarantees ||U_v,d|| >= T_bar, hence the full-envelope value 1/T_bar.
    c_dF, c_dM: bounds on ||d Delta_F/dt|| (m/s^3) and ||d Delta_M/dt|| (rad/s^3), Assumption 1;
      used only by the observer conditions (Eq. 17, Lemma 4).
    """

    F_max: jax.Array
    C_U: jax.Array
    c_dF: jax.Array
    c_dM: jax.Array

    @classmethod
    def full_envelope(cls, gains=None, coeffs=None, plant=None, c_dF=1.0, c_dM=1.0):
        """Everything the input limits allow: F_max = k_t0 u_t,max, C_U = 1/T_bar (Eq. 31).

        Defaults: the paper's nominal coefficients and plant limits (k_t0 = 10, u_t,max = 2, so
        F_max = 20 m/s^2) and T_bar of ``gains`` (1 m/s^2 for the paper's gains)."""
        coeffs = NominalCoeffs.paper() if coeffs is None else coeffs
        plant = PlantParams.paper() if plant is None else plant
        T_bar = Gains.paper().T_bar if gains is None else gains.T_bar
        return cls(F_max=_arr(coeffs.kt0 * plant.u_max[..., 0]), C_U=_arr(1.0 / T_bar),
                   c_dF=_arr(c_dF), c_dM=_arr(c_dM))

    @classmethod
    def near_hover(cls, g=9.81, c_dF=1.0, c_dM=1.0):
        """Linearised at hover: k_t0 u_t = ||U_v,d|| = g, so F_max = g and C_U = 1/g."""
        return cls(F_max=_arr(g), C_U=_arr(1.0 / g), c_dF=_arr(c_dF), c_dM=_arr(c_dM))

    def validate(self):
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            if is_concrete(x) and not np.all(np.asarray(x) > 0 if f.name != "c_dF" and f.name != "c_dM"
                                             else np.asarray(x) >= 0):
                rng = ">= 0" if f.name in ("c_dF", "c_dM") else "> 0"
                raise ValueError(f"StabilityBounds.{f.name} must be {rng}, got {np.asarray(x)}")
        check_finite_leaves("StabilityBounds", self)
        return self


def _young(k, c, d, theta):
    """Lemma 1 on k X^c Y^d (c + d = 1 + alpha1): the coefficients moved onto X^(c+d) and Y^(c+d)."""
    s = c + d
    return k * c / s * jnp.exp(theta), k * d / s * jnp.exp(-theta * c / d)


def _exps(a):
    """alpha1 -> the exponents used by the derivation (docs/stability.md section 1)."""
    return dict(c2=2 * a - 1, ma=2 - a, c3=jnp.maximum(3 * a - 2, 0.0), d3=3 - 2 * a,
                alpha3=(a + (2 * a - 1) - 1) / (2 * a - 1))


def _sat_gamma(a, K_f):
    """gamma_xi,2: Young on xi U^a / K_f against the -|U|^(1+a) of f_chi, with the forced weight
    w = (a/((1+a) K_f))^a that exactly cancels |U|^(1+a) (docs/stability.md 2.4)."""
    return (a / ((1 + a) * K_f)) ** a / ((1 + a) * K_f)


def _inner(g, b, theta, saturating):
    """Theorem 6: the four conditions of Eq. (52). theta: (4,) log-weights for the cross terms
    (q,w_e), (q,w_ef), (K_q^2 q^(2a-1), w_ef), (w_e, xi_M). Returns absolute margins and gains."""
    a = g.alpha1
    e = _exps(a)
    one = jnp.ones_like(a)
    # [2.1] ||q_v|| ||omega_e||  and  ||q_v|| ||omega_ef||   (Eq. 47)
    q1, we1 = _young(one, one, a, theta[0])
    q2, wf1 = _young(one, one, a, theta[1])
    # [2.2] ||omega_ef||^((2-a)/a) * (1/2) K_q^2 ||q_v||^(2a-1)   (Eq. 48-49)
    q3, wf2 = _young(0.5 * g.K_q ** 2, e["c2"], e["ma"], theta[2])
    # [2.3] ||omega_e||^((2-a)/a) * c_n Xi_M^(2a-1)   (Eq. 49b), c_n from l_{2(2a-1)} <= l_{1+a}
    c_n = 3.0 ** (0.5 - e["c2"] / (1 + a))
    we2, x1 = _young(c_n, e["ma"], e["c2"], theta[3])
    x2 = _sat_gamma(a, g.K_chiMf) if saturating else 0.0
    gains = dict(C_qv=g.K_q, C_omega_f=g.K_omegaf, C_omega_e=g.K_omega, C_xi=g.K_chiM / g.K_chiMf)
    C = dict(C_qv=g.K_q - q1 - q2 - q3, C_omega_f=g.K_omegaf - wf1 - wf2,
             C_omega_e=g.K_omega - we1 - we2, C_xi=gains["C_xi"] - x1 - x2)
    gam = dict(gamma_q1=q1 + q2, gamma_q2=q3, gamma_omegaf1=wf1, gamma_omegaf2=wf2,
               gamma_omegae1=we1, gamma_omegae2=we2, gamma_xi1=x1, gamma_xi2=x2 * one)
    return C, gains, gam


def _outer(g, b, theta, saturating):
    """Theorem 7: the five conditions of Eq. (62). theta: (7,) log-weights for the cross terms
    (P,V_e), (P,V_ef), (K_P^2 P^(2a-1), V_ef), (F V_e, gamma_e), (V_e, xi_t),
    (C_U K_V^2 V_e^(3a-2), gamma_e), (C_U K_Vf^2 V_ef^(3a-2), gamma_e)."""
    a = g.alpha1
    e = _exps(a)
    one = jnp.ones_like(a)
    # [3.1] P_e^T (V_e + V_ef)   (Eq. 56)
    p1, ve1 = _young(one, one, a, theta[0])
    p2, vf1 = _young(one, one, a, theta[1])
    # [3.2] ||V_ef||^((2-a)/a) K_P^2 ||P_e||^(2a-1)   (Eq. 57)
    p3, vf2 = _young(g.K_P ** 2, e["c2"], e["ma"], theta[2])
    # [3.3] F_max ||V_e||^((2-a)/a) ||gamma_e||   (Eq. 58)
    ve2, ge1 = _young(b.F_max * one, e["ma"], e["c2"], theta[3])
    # [3.3] ||V_e||^((2-a)/a) |xi_t|^(2a-1)   (Eq. 58)
    ve3, xt1 = _young(one, e["ma"], e["c2"], theta[4])
    # [3.5] ||gamma_e||^((2-a_c2)/a_c2) C_U (K_V^2 ||V_e||^(2 a2 - 1) + K_Vf^2 ||V_ef||^(2 a2 - 1))  (Eq. 60)
    ve4, ge2 = _young(b.C_U * g.K_V ** 2, e["c3"], e["d3"], theta[5])
    vf3, ge3 = _young(b.C_U * g.K_Vf ** 2, e["c3"], e["d3"], theta[6])
    xt2 = _sat_gamma(a, g.K_chitf) if saturating else 0.0
    K_gamma1 = 2.0 ** (-(1 + e["alpha3"]) / 2) * g.K_gamma  # [3.5] Lemma 2, gamma_3 >= 0
    gains = dict(C_Pe=g.K_P, C_Vef=g.K_Vf, C_Ve=g.K_V, C_xi_t=g.K_chit / g.K_chitf,
                 C_gamma_e=K_gamma1)
    C = dict(C_Pe=g.K_P - p1 - p2 - p3, C_Vef=g.K_Vf - vf1 - vf2 - vf3,
             C_Ve=g.K_V - ve1 - ve2 - ve3 - ve4, C_xi_t=gains["C_xi_t"] - xt1 - xt2,
             C_gamma_e=K_gamma1 - ge1 - ge2 - ge3)
    gam = dict(gamma_P1=p1 + p2, gamma_P2=p3, gamma_Vf1=vf1, gamma_Vf2=vf2, gamma_Vf3=vf3,
               gamma_Ve1=ve1, gamma_Ve2=ve2 + ve3, gamma_Ve3=ve4, gamma_xit1=xt1,
               gamma_xit2=xt2 * one, gamma_gammae1=ge1, gamma_gammae2=ge2 + ge3, K_gamma1=K_gamma1)
    return C, gains, gam


_LOOPS = {"inner": (_inner, INNER, 4), "outer": (_outer, OUTER, 7)}


def _softmin(r, tau=TAU):
    return -tau * jax.nn.logsumexp(-r / tau)


def _relative(fn, g, b, theta, saturating, mask=None):
    C, gains, _ = fn(g, b, theta, saturating)
    r = jnp.stack([C[k] / jnp.maximum(gains[k], 1e-9) for k in C])  # a zero gain: very negative, finite
    return r if mask is None else jnp.where(mask, r, 1e3)  # masked-out conditions never bind


def _solve_weights(fn, n, g, b, saturating, mask=None):
    """argmax_theta softmin(relative margins): damped Newton on a concave function (n <= 7), with
    continuation in the temperature (1 -> TAU) so that the kinks of the exact min do not stall it."""
    dtype = jnp.result_type(g.alpha1)
    taus = jnp.asarray(np.geomspace(1.0, TAU, 8), dtype)

    def newton(th, tau):
        obj = lambda t: _softmin(_relative(fn, g, b, t, saturating, mask), tau)  # noqa: E731
        gr, H = jax.grad(obj)(th), jax.hessian(obj)(th)
        lam = 1e-9 + 1e-6 * jnp.max(jnp.abs(jnp.diag(H)))
        step = jnp.linalg.solve(H - lam * jnp.eye(n, dtype=dtype), -gr)
        step = jnp.where(jnp.all(jnp.isfinite(step)), step, gr)
        nrm = jnp.linalg.norm(step)
        step = step * jnp.minimum(1.0, 1.0 / jnp.maximum(nrm, 1e-30))  # trust region: 1 in log-weight
        # backtracking: halve until the objective does not decrease (concave, so this terminates)
        def shrink(i, s):
            ok = obj(jnp.clip(th + s, -30.0, 30.0)) >= obj(th)
            return jnp.where(ok, s, 0.5 * s)
        step = jax.lax.fori_loop(0, 12, shrink, step)
        new = jnp.clip(th + step, -30.0, 30.0)
        return jnp.where(obj(new) >= obj(th), new, th)

    def stage(th, tau):
        th = jax.lax.fori_loop(0, _NEWTON_ITERS, lambda _, t: newton(t, tau), th)
        return th, None

    th, _ = jax.lax.scan(stage, jnp.zeros((n,), dtype), taus)
    return th


def _observer(g, b):
    """Eq. (17) for each observer: k2 > 2 c, k1 > 3 c / sqrt(k2 - c); relative, finite everywhere."""
    out = {}
    for tag, k1, k2, c in (("F", g.K_1d, g.K_2d, b.c_dF), ("M", g.K_3d, g.K_4d, b.c_dM)):
        out[f"obs_{tag}_k2"] = (k2 - 2 * c) / k2
        out[f"obs_{tag}_k1"] = (k1 * jnp.sqrt(jnp.maximum(k2 - c, 0.0)) - 3 * c) / (k1 * jnp.sqrt(k2))
    return out


def _exponent(g):
    a = g.alpha1
    # alpha3 = (3 alpha1 - 2)/(2 alpha1 - 1) > 0 is alpha1 > 2/3, which section 3.5 needs too
    return {"alpha1>1/2": (a - 0.5) / 0.5, "alpha1<=1": 1.0 - a, "alpha3>0": (3 * a - 2) / (2 * a - 1)}


def _validate(gains, bounds, state):
    if not isinstance(gains, Gains):
        raise TypeError(f"gains must be ftcjax.Gains, got {type(gains).__name__}")
    for f in dataclasses.fields(gains):
        x = getattr(gains, f.name)
        want = (3,) if f.name == "xi_M0" else ()
        if jnp.shape(x) != want:
            raise ValueError(f"gains.{f.name} must have shape {want} (vmap margins for batches), "
                             f"got {jnp.shape(x)}")
    gains.validate()
    if not isinstance(bounds, StabilityBounds):
        raise TypeError(f"bounds must be StabilityBounds, got {type(bounds).__name__}")
    bounds.validate()
    if state not in STATES:
        raise ValueError(f"state must be one of {STATES}, got {state!r}")


def _margins_impl(gains, bounds, saturating):
    out = {}
    for loop, (fn, names, n) in _LOOPS.items():
        # The weights are an argmax held fixed (Danskin): solve on stop-gradient inputs, so that
        # differentiating margins never traces derivatives of the Newton solver itself.
        sg = jax.lax.stop_gradient
        theta = _solve_weights(fn, n, sg(gains), sg(bounds), saturating)
        C, gn, gam = fn(gains, bounds, theta, saturating)
        for k in names:
            out[k] = C[k]
            out[f"{k}/gain"] = C[k] / gn[k]
        out[f"{loop}_weights"] = jnp.exp(theta)
        out.update({f"{loop}:{k}": v for k, v in gam.items()})
        out[f"{loop}_smallest"] = _softmin(_relative(fn, gains, bounds, theta, saturating))
    out.update(_observer(gains, bounds))
    out.update(_exponent(gains))
    rel = [out["inner_smallest"], out["outer_smallest"]] + [out[k] for k in OBSERVER]
    out["smallest"] = jnp.min(jnp.stack(rel))
    return out


_margins_jit = jax.jit(_margins_impl, static_argnums=2)


@jax.jit
def _leave_one_out(gains, bounds):
    """Max-min of each loop with each of its conditions left out in turn, in both states:
    {state: {loop: (n,) array}}. A condition whose removal makes its loop feasible is one the
    loop fails on (docs/stability.md 1.3)."""
    out = {}
    for state in STATES:
        sat = state == "saturating"
        out[state] = {}
        for loop, (fn, names, n) in _LOOPS.items():
            masks = ~jnp.eye(len(names), dtype=bool)

            def one(mask, fn=fn, n=n, sat=sat):
                th = _solve_weights(fn, n, gains, bounds, sat, mask)
                return _softmin(_relative(fn, gains, bounds, th, sat, mask))

            out[state][loop] = jax.vmap(one)(masks)
    return out


def _canon(gains, bounds):
    """One float dtype (that of alpha1) and no weak types, so that jit compiles once."""
    dtype = jnp.asarray(gains.alpha1).dtype
    return tree_cast((gains, bounds), dtype)


def margins(gains, bounds=None, state="saturating"):
    """Every margin of Eq. (52), (62), the observer conditions (17) and the exponent conditions.

    gains: ``Gains`` (unbatched; ``jax.vmap`` for batches). bounds: ``StabilityBounds``
    (default ``StabilityBounds.full_envelope(gains)``). state: "saturating" (default, the harder
    state) or "unsaturated".

    Returns a dict of scalars: ``C_qv, C_omega_f, C_omega_e, C_xi`` (Eq. 52), ``C_Pe, C_Vef,
    C_Ve, C_xi_t, C_gamma_e`` (Eq. 62) in the units of their gains; the same divided by their gain
    (``"C_qv/gain"``, ...); the observer conditions ``obs_F_k2, obs_F_k1, obs_M_k2, obs_M_k1``
    (relative, > 0 means Eq. 17 holds); the exponent conditions; every gamma (``"inner:gamma_q1"``,
    ...), the chosen Young weights, ``inner_smallest``/``outer_smallest`` (smooth max-min of the
    relative margins of each loop) and ``smallest`` (the least of those and the observer margins:
    the quantity to keep positive when tuning). Differentiable with respect to gains and bounds.
    """
    if bounds is None:
        bounds = StabilityBounds.full_envelope(gains)
    if is_concrete(gains.alpha1):
        _validate(gains, bounds, state)
        gains, bounds = _canon(gains, bounds)
    return _margins_impl(gains, bounds, state == "saturating") if not is_concrete(gains.alpha1) \
        else _margins_jit(gains, bounds, state == "saturating")


def smallest_margin(gains, bounds=None, state="saturating"):
    """The smooth max-min relative margin (differentiable; > 0 implies every condition holds)."""
    return margins(gains, bounds, state)["smallest"]


@dataclasses.dataclass(frozen=True)
class StabilityReport:
    """Result of ``check``: which conditions hold, in both anti-windup states, and by how much.

    ok: both loops are feasible in both states (a common choice of Young weights makes every
    condition of Eq. 52 and of Eq. 62 positive), and every observer and exponent condition holds.
    loops: the smooth max-min relative margin of each loop, ``"inner[saturating]"`` style.
    failing: the conditions a failing loop fails on, ``"C_xi[saturating]"`` style: those whose
    removal alone would make their loop feasible (all of the loop's conditions when no single
    removal does), then the failing observer and exponent conditions.
    margins: {state: margins dict (floats / lists)} at the max-min weights. bounds: the bounds.
    """

    ok: bool
    failing: tuple
    loops: dict
    margins: dict
    bounds: dict
    notes: tuple

    def __bool__(self):
        return self.ok

    def to_dict(self):
        return dataclasses.asdict(self)

    def __str__(self):
        lines = [f"stability check: {'OK' if self.ok else 'FAILS'}"
                 f"  (F_max={self.bounds['F_max']:.4g} m/s^2, C_U={self.bounds['C_U']:.4g} s^2/m, "
                 f"c_dF={self.bounds['c_dF']:.3g}, c_dM={self.bounds['c_dM']:.3g})"]
        lines.append(f"  {'condition':<12} {'gain':<34} " + "  ".join(f"{s:>22}" for s in STATES))
        for k in INNER + OUTER:
            cells = []
            for s in STATES:
                m = self.margins[s]
                cells.append(f"{m[k]:>10.4g} ({m[k + '/gain']:>+8.3f})")
            eq = "Eq.52" if k in INNER else "Eq.62"
            lines.append(f"  {k:<12} {GAIN_OF[k]:<34} " + "  ".join(f"{c:>22}" for c in cells)
                         + f"  {eq}")
        m = self.margins["saturating"]
        for k in OBSERVER + EXPONENT:
            lines.append(f"  {k:<12} {'(relative)':<34} {m[k]:>+10.4f}")
        lines.append("  max-min per loop: " + ", ".join(f"{k}={v:+.4f}" for k, v in self.loops.items()))
        if self.failing:
            lines.append("  failing: " + ", ".join(self.failing))
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def check(gains, bounds=None, f_chi_t_sign=-1):
    """Check ``gains`` against every condition, in both anti-windup states.

    ``check(Gains.paper())`` uses the full-envelope bounds. ``f_chi_t_sign`` names the reading of
    f_chi_t (Ambiguity A8): the conditions are derived for the proof-consistent -1; with the
    printed +1 the saturating-state thrust channel keeps a cross term ||V_e||^((2-a)/a) |U_t1| of
    degree 3 - alpha1 that no gain condition dominates, and the report says so.
    """
    if f_chi_t_sign not in (1, -1):
        raise ValueError(f"f_chi_t_sign must be +1 (printed) or -1 (proof-consistent), got {f_chi_t_sign!r}")
    if bounds is None:
        bounds = StabilityBounds.full_envelope(gains)
    _validate(gains, bounds, "saturating")
    gains, bounds = _canon(gains, bounds)
    out, failing, loops = {}, [], {}
    loo = None
    for s in STATES:
        m = {k: np.asarray(v).tolist() for k, v in margins(gains, bounds, s).items()}
        out[s] = m
        for loop, (_, names, _) in _LOOPS.items():
            loops[f"{loop}[{s}]"] = m[f"{loop}_smallest"]
            if m[f"{loop}_smallest"] > 0:
                continue
            if loo is None:
                loo = jax.tree_util.tree_map(np.asarray, _leave_one_out(gains, bounds))
            named = [k for k, v in zip(names, loo[s][loop]) if v > 0]
            failing += [f"{k}[{s}]" for k in (named or names)]
    m = out["saturating"]
    failing += [k for k in OBSERVER if not m[k] > 0]
    failing += [k for k in EXPONENT if not (m[k] >= 0 if k == "alpha1<=1" else m[k] > 0)]
    notes = []
    if f_chi_t_sign == 1:
        notes.append("f_chi_t_sign=+1 (printed Eq. 30): in the saturating state the thrust "
                     "cross term does not cancel (A8); C_Ve/C_xi_t[saturating] assume the "
                     "proof-consistent sign")
        failing.append("f_chi_t_sign=+1[saturating]")
    b = {k: float(getattr(bounds, k)) for k in ("F_max", "C_U", "c_dF", "c_dM")}
    return StabilityReport(ok=not failing, failing=tuple(failing), loops=loops, margins=out,
                           bounds=b, notes=tuple(notes))


TUNABLE = ("K_P", "K_V", "K_q", "K_omega", "K_Vf", "K_gamma", "K_omegaf", "K_1d", "K_2d", "K_3d",
           "K_4d", "K_chit", "K_chitf", "K_chiM", "K_chiMf")


def nearest_feasible(gains, bounds=None, target=0.02, free=TUNABLE, state="saturating", iters=400,
                     step=0.05):
    """A small change of the ``free`` gains that makes every condition hold with relative margin
    >= ``target``; returns (new_gains, info dict with the gain ratios).

    Method, in x = log(gains): (A) normalised gradient ascent (``step`` in log-gain per iteration)
    of a soft minimum of the constraints (the smallest margin of each loop and the observer
    margins) until all are >= target; (B) bisection back toward the start along the straight
    segment, to the least fraction of the move that stays feasible. This is a short feasible
    change, not a certified minimum-norm one. ``bounds`` None: the full envelope at each
    iterate's T_bar. Raises if ``target`` is not in (0, 1) or a ``free`` name is not a gain > 0."""
    if not 0.0 < target < 1.0:
        raise ValueError(f"target must be in (0, 1) (a relative margin), got {target}")
    bad = [n for n in free if n not in Gains.POSITIVE + Gains.NONNEG]
    if bad:
        raise ValueError(f"free names must be gains > 0 of Gains, got {bad}; valid: {Gains.POSITIVE + Gains.NONNEG}")
    _validate(gains, StabilityBounds.full_envelope(gains) if bounds is None else bounds, state)
    gains, bounds = _canon(gains, bounds) if bounds is not None else (_canon(gains, gains)[0], None)
    sat = state == "saturating"
    x0 = jnp.log(jnp.stack([jnp.maximum(getattr(gains, n), 1e-12) for n in free]))

    def cons(x):
        g = gains.replace(**{n: jnp.exp(x[i]) for i, n in enumerate(free)})
        b = StabilityBounds.full_envelope(g) if bounds is None else bounds
        m = _margins_impl(g, b, sat)
        return jnp.stack([m["inner_smallest"], m["outer_smallest"]] + [m[k] for k in OBSERVER])

    def smin(x):
        return -0.01 * jax.nn.logsumexp(-cons(x) / 0.01)

    vg = jax.jit(jax.value_and_grad(smin))
    mn = jax.jit(lambda x: jnp.min(cons(x)))
    x = x0
    history = []
    for _ in range(iters):  # phase A: normalised ascent of the smallest constraint
        v, gr = vg(x)
        history.append(float(mn(x)))
        if history[-1] >= target:
            break
        x = x + step * gr / jnp.maximum(jnp.linalg.norm(gr), 1e-30)
    lo, hi = 0.0, 1.0  # phase B: pull back toward x0 along the segment while feasible
    if history[-1] >= target:
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            if float(mn(x0 + mid * (x - x0))) >= target:
                hi = mid
            else:
                lo = mid
        x = x0 + hi * (x - x0)
    v = float(mn(x))
    new = gains.replace(**{n: jnp.exp(x[i]).astype(jnp.result_type(getattr(gains, n)))
                           for i, n in enumerate(free)})
    ratio = {n: float(jnp.exp(x[i] - x0[i])) for i, n in enumerate(free)}
    return new, dict(smallest=v, feasible=v > 0, ratio=ratio, log_distance=float(jnp.linalg.norm(x - x0)),
                     iterations=len(history))


def sensitivity(gains, bounds=None, state="saturating", names=TUNABLE):
    """d(smallest margin of each loop)/d(log gain): which gains a failing loop is limited by."""
    sat = state == "saturating"

    def loops(x):
        g = gains.replace(**{n: jnp.exp(x[i]) for i, n in enumerate(names)})
        b = StabilityBounds.full_envelope(g) if bounds is None else bounds
        m = _margins_impl(g, b, sat)
        return jnp.stack([m["inner_smallest"], m["outer_smallest"]])

    x = jnp.log(jnp.stack([getattr(gains, n) for n in names]))
    J = jax.jit(jax.jacrev(loops))(x)
    return {loop: {n: float(J[i, j]) for j, n in enumerate(names)} for i, loop in enumerate(("inner", "outer"))}
