"""The paper's finite-time backstepping controller (Section III-IV, Eq. 24-43) and its variants.

One implementation serves four variants, each a static ``PaperVariant`` bound to the functions
(``functools.partial``), registered under its name:

* ``proposed``: everything.
* ``bs``: alpha1 = 1 (so alpha2 = alpha_c2 = alpha3 = 1), the traditional backstepping / DSC special
  case of Remark 8; observers and auxiliary systems kept.
* ``no_do``: observers off, Delta_F_hat = Delta_M_hat = 0 (their states stay at zero).
* ``no_aux``: auxiliary (anti-windup) systems off, xi_t = xi_M = 0.

The controller sees the measured plant state (the paper's VICON + IMU setup) and knows only what
``ControllerInfo`` holds (nominal coefficients, input limits, gravity). Its internal states
(observers, filters, auxiliary systems) advance by one forward-Euler step per sample dt.

The auxiliary systems are integrated in their cubic coordinates chi = xi^3/3 (Eq. 30, 43; the
xi-form of Eq. 34 is singular at xi = 0), and xi = cbrt(3 chi).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp

from .. import quaternion as quat
from .. import stability
from ..filters import ft_filter_update, quat_filter_update, thrust_direction_rate
from ..numerics import (
    clip_cotangent,
    dot_last,
    norm_pow,
    real_cbrt,
    safe_norm,
    sig,
    sign_pm,
    smooth_cbrt,
    smooth_sig,
    vsig,
)
from ..observer import ObserverState, observer_init, observer_update
from ..params import Gains
from ..references import RefSample
from ..types import PlantState, pytree
from .registry import ControllerInfo, ControllerSpec, register_controller

__all__ = ["PaperState", "PaperVariant", "VARIANTS", "exponents", "paper_init", "paper_step", "PAPER_VARIANTS",
           "safe_cbrt", "aux_root", "aux_chi", "stability_constraint", "PAPER_TUNED"]


@dataclasses.dataclass(frozen=True)
class PaperVariant:
    """Static switches of the paper's law, bound into its ``ControllerSpec`` (never in
    ``SimConfig``).

    alpha1: a fixed exponent (1.0 for BS) or None (the gains' alpha1); observers: use the
    disturbance observers (Eq. 21-22); anti_windup: use the auxiliary systems (Eq. 30, 43).
    f_chi_t_sign: sign of the cross term of f_chi_t in Eq. (30): +1 printed (default), -1
      proof-consistent (docs/readings.md).
    sign_eps: smooth surrogate of the observers' sign (Eq. 21-22) for training: 0 = exact.
    aux_eps: smooth surrogate of the anti-windup states' cube root for training (xi solves
      xi^3 + aux_eps^2 xi = 3 chi instead of xi = cbrt(3 chi), Eq. 30/43): 0 = exact. The exact
      root has slope 1/xi^2 at xi ~ 0, which makes long-horizon reverse-mode gradients overflow.
    aux_grad_clip: for training, clip the reverse-mode cotangent of the auxiliary states chi_t,
      chi_M to [-c, c] at every step (0 = off; values are unchanged). Their dynamics are not
      Lipschitz at xi = 0, so unclipped gradients over long horizons can overflow.
    ``paper_controller(name, **options)`` gives a variant's spec with other options."""

    alpha1: Optional[float] = None
    observers: bool = True
    anti_windup: bool = True
    f_chi_t_sign: int = 1
    sign_eps: float = 0.0
    aux_eps: float = 0.0
    aux_grad_clip: float = 0.0

    def __post_init__(self):
        if self.f_chi_t_sign not in (1, -1):
            raise ValueError(f"f_chi_t_sign must be +1 or -1, got {self.f_chi_t_sign!r}")
        for name in ("sign_eps", "aux_eps", "aux_grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(
                    f"{name} must be a finite number >= 0 (0 = {'off' if name == 'aux_grad_clip' else 'exact'}), "
                    f"got {v!r}"
                )

    @property
    def certified(self) -> bool:
        """Theorems 6 and 7 cover the law with both its observers and its anti-windup systems
        (any alpha1, BS's 1 included): only then does the law carry the stability constraint."""
        return self.observers and self.anti_windup


OPTIONS = ("f_chi_t_sign", "sign_eps", "aux_eps", "aux_grad_clip")


VARIANTS = {
    "proposed": PaperVariant(),
    "bs": PaperVariant(alpha1=1.0),
    "no_do": PaperVariant(observers=False),
    "no_aux": PaperVariant(anti_windup=False),
}
PAPER_VARIANTS = tuple(VARIANTS)

PAPER_TUNED = Gains.TUNABLE         # the gains the tuner may change (ftcjax.params.Gains.TUNABLE)


@pytree
class PaperState:
    """Controller state: observers (Eq. 21, 22), filters (Eq. 26, 32, 40), auxiliary states in
    cubic coordinates (Eq. 30, 43)."""

    obs_V: ObserverState
    obs_w: ObserverState
    V_t: jax.Array
    q_t: jax.Array
    omega_tf: jax.Array
    chi_t: jax.Array
    chi_M: jax.Array


def exponents(alpha1):
    """(alpha2, alpha_c2, alpha3) derived from alpha1 (Eq. 26, 33)."""
    alpha2 = 2.0 - 1.0 / alpha1
    alpha_c2 = 2.0 * alpha1 - 1.0
    alpha3 = (alpha1 + alpha_c2 - 1.0) / alpha_c2
    return alpha2, alpha_c2, alpha3


@jax.custom_jvp
def safe_cbrt(x):
    """Real cube root (sign kept). Its derivative 1/(3 cbrt(x)^2) is infinite at x = 0 (hazard
    docs/readings.md, Numerics) and overflows long before: the auxiliary states converge to 0 in finite time, so
    cbrt(x) reaches 1e-160 (float64) or 1e-20 (float32), where cbrt(x)^2 underflows and the
    reverse pass multiplies inf by the zero cotangents of the unsaturated loop (NaN). The
    derivative is therefore replaced by 0 where |cbrt(x)| < eps^1.5 (3e-24 in float64, 4e-11 in
    float32), as it is at 0; there xi's term in the commands, sig(xi, 2 alpha1 - 1), is below
    1.5e-8 in float64 (5e-9 in float32 at the paper's alpha1 = 0.9, 3e-4 at alpha1 -> 2/3).
    Computed by exp/log (``numerics.real_cbrt``: vectorised on the CPU, where ``cbrt`` is not)."""
    return real_cbrt(x)


@safe_cbrt.defjvp
def _safe_cbrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = real_cbrt(x)
    big = jnp.abs(y) >= jnp.finfo(y.dtype).eps ** 1.5
    safe_y = jnp.where(big, y, jnp.ones_like(y))
    return y, jnp.where(big, dx / (3.0 * safe_y * safe_y), jnp.zeros_like(dx))


def aux_root(variant, chi):
    """xi from the cubic coordinate chi (Eq. 30, 43): ``cbrt(3 chi)`` (``safe_cbrt``), or with
    ``variant.aux_eps > 0`` the training surrogate: the root of xi^3 + eps^2 xi = 3 chi
    (``numerics.smooth_cbrt``), whose slope d xi/d chi <= 3/eps^2 is bounded where cbrt's
    1/xi^2 is not. With the surrogate the commands' xi^(2 alpha1 - 1) (Eq. 29, 42) is smoothed
    too (``numerics.smooth_sig``): the composition chi -> sig(cbrt(3 chi), 2 alpha1 - 1) has slope
    ~|chi|^((2 alpha1 - 4)/3), the term that made long-horizon gradients overflow (docs/tuning.md)."""
    if variant.aux_eps > 0:
        return smooth_cbrt(3.0 * chi, variant.aux_eps)
    return safe_cbrt(3.0 * chi)


def aux_chi(variant, xi):
    """The inverse of ``aux_root``: chi = (xi^3 + eps^2 xi)/3 (eps = 0: xi^3/3)."""
    return (xi ** 3 + variant.aux_eps ** 2 * xi) / 3.0


def paper_init(cfg, gains: Gains, info: ControllerInfo, x0: PlantState, ref0: RefSample, *,
               variant: PaperVariant = PaperVariant()) -> PaperState:
    """Initial controller state (docs/readings.md, unspecified initial states): filters start at
    the measured state (V_t = V, q_t = q, omega_tf = 0), observers at x_hat = x and zero
    disturbance estimates, and xi(0) = ``gains.xi_t0``, ``gains.xi_M0`` (0 without anti-windup)."""
    dtype = x0.vel_w.dtype
    aux = variant.anti_windup
    chi_t = aux_chi(variant, gains.xi_t0) if aux else jnp.zeros((), dtype)
    chi_M = aux_chi(variant, gains.xi_M0) if aux else jnp.zeros(3, dtype)
    return PaperState(obs_V=observer_init(x0.vel_w), obs_w=observer_init(x0.omega_b),
                      V_t=x0.vel_w, q_t=x0.quat, omega_tf=jnp.zeros_like(x0.omega_b),
                      chi_t=jnp.asarray(chi_t, dtype), chi_M=jnp.asarray(chi_M, dtype))


def position_step(gains: Gains, cs: PaperState, x: PlantState, ref: RefSample, a1, a2, dt):
    """Step 1, the position loop: the desired velocity and its finite-time filter.
    Returns (V_t at the next sample, dV_t/dt)."""
    P_e = x.pos_w - ref.pos                                                # Eq. (24)
    V_d = ref.vel - gains.K_P * vsig(P_e, a1)                              # Eq. (25)
    return ft_filter_update(cs.V_t, V_d, gains.K_Vf, a2, dt)               # Eq. (26)


def thrust_step(gains: Gains, info: ControllerInfo, cs: PaperState, x: PlantState, dV_t, DF_hat, xi_t, a1, a2,
                aux_eps):
    """Step 2, the velocity loop: the thrust vector, its magnitude (with the anti-windup state)
    and its direction. Returns (V_e, u_t,c, R_3d)."""
    e3 = jnp.array([0.0, 0.0, 1.0], x.vel_w.dtype)
    V_e = x.vel_w - cs.V_t                                                 # Eq. (27)
    U_vc = -info.g * e3 + dV_t - DF_hat - gains.K_V * vsig(V_e, a2)        # Eq. (28)
    U_vd = U_vc.at[2].set(jnp.minimum(U_vc[2], -gains.T_bar))              # Eq. (31)
    n_U = safe_norm(U_vd)                                                  # >= T_bar by (31)
    u_tc = (n_U + smooth_sig(xi_t, 2.0 * a1 - 1.0, aux_eps)) / info.kt0    # Eq. (29)
    return V_e, u_tc, -U_vd / n_U                                          # R_3d, Eq. (29)


def attitude_step(gains: Gains, cs: PaperState, x: PlantState, omega_t, a1, a2, dt):
    """Step 3, the attitude loop against the filtered thrust direction q_t. Returns (q_e,w,
    omega_d, omega_tf at the next sample, d omega_tf/dt)."""
    q_e = quat.mul(quat.conj(cs.q_t), x.quat)                              # q_e = q_t^-1 (x) q
    q_ew, q_ev = q_e[0], q_e[1:]
    omega_ed = -gains.K_q * sign_pm(q_ew) * vsig(q_ev, a1)                 # Eq. (39)
    omega_d = quat.rotate_inv(q_e, omega_t) + omega_ed                     # Eq. (38)
    omega_tf_next, domega_tf = ft_filter_update(cs.omega_tf, omega_d, gains.K_omegaf, a2, dt)  # (40)
    return q_ew, omega_d, omega_tf_next, domega_tf


def rate_step(gains: Gains, info: ControllerInfo, cs: PaperState, x: PlantState, domega_tf, DM_hat, xi_M, a1, a2,
              aux_eps):
    """Step 4, the angular-rate loop. Returns (omega_e, u_M,c (3,))."""
    omega_e = x.omega_b - cs.omega_tf                                      # Eq. (41)
    U_Mc = (-gains.K_omega * vsig(omega_e, a2) - DM_hat + domega_tf
            + smooth_sig(xi_M, 2.0 * a1 - 1.0, aux_eps))                   # Eq. (42)
    return omega_e, U_Mc / info.K_omega0                                   # Eq. (42)


def anti_windup_update(cfg, variant: PaperVariant, gains: Gains, cs: PaperState, U_t1, U_M1, V_e, R3d, omega_e,
                       xi_t, xi_M, a1):
    """The auxiliary systems in cubic coordinates (chi = xi^3 / 3), one explicit Euler step driven
    by the saturation excesses U_t1 (Eq. 30) and U_M1 (Eq. 43). Returns (chi_t, chi_M) next."""
    dt = cfg.dt
    pV = norm_pow(V_e, 2.0 / a1 - 2.0)
    f_chit = (variant.f_chi_t_sign * pV * dot_last(V_e, R3d) * U_t1
              + sig(jnp.abs(U_t1), 1.0 + a1))                               # Eq. (30), sign: docs/readings.md
    dchi_t = (-gains.K_chit * sig(xi_t, a1 + 2.0) - gains.K_chitf * f_chit * xi_t
              + sig(U_t1, a1) * xi_t * xi_t)                               # Eq. (30)
    pw = norm_pow(omega_e, 2.0 / a1 - 2.0)
    f_chiM = pw * omega_e * U_M1 + sig(jnp.abs(U_M1), 1.0 + a1)             # Eq. (43)
    dchi_M = (-gains.K_chiM * sig(xi_M, a1 + 2.0) - gains.K_chiMf * f_chiM * xi_M
              + sig(U_M1, a1) * xi_M * xi_M)                               # Eq. (43)
    return cs.chi_t + dt * dchi_t, cs.chi_M + dt * dchi_M


def observers_update(cfg, variant: PaperVariant, gains: Gains, info: ControllerInfo, cs: PaperState, x: PlantState,
                     u):
    """The disturbance observers (Eq. 21, 22) driven by the saturated inputs through the nominal
    model (Eq. 14). Returns (obs_V, obs_w) next."""
    e3 = jnp.array([0.0, 0.0, 1.0], x.vel_w.dtype)
    U_V = -quat.rotate(x.quat, e3) * info.kt0 * u[0]                       # Eq. (14)
    U_M = info.K_omega0 * u[1:]                                            # Eq. (14)
    obs_V = observer_update(cs.obs_V, x.vel_w, U_V + info.g * e3, gains.K_1d, gains.K_2d, cfg.dt,
                            variant.sign_eps)                              # Eq. (21)
    obs_w = observer_update(cs.obs_w, x.omega_b, U_M, gains.K_3d, gains.K_4d, cfg.dt,
                            variant.sign_eps)                              # Eq. (22)
    return obs_V, obs_w


def paper_step(cfg, gains: Gains, info: ControllerInfo, cs: PaperState, x: PlantState, ref: RefSample, t, *,
               variant: PaperVariant = PaperVariant()):
    """One controller sample along the paper's Steps 1-4: the channel commands and the next
    controller state.

    Args:
      cfg: SimConfig (static): dt.
      gains: Gains.  info: what the controller knows (nominal coefficients, limits, gravity).
      cs: controller state.  x: measured plant state.  ref: reference sample.  t: time (unused).
      variant: static PaperVariant (the law's switches and its training options).
    Returns:
      (u_c (4,) commands before saturation, next PaperState, diagnostics dict).
    """
    dt = cfg.dt
    dtype = x.vel_w.dtype
    a1 = gains.alpha1 if variant.alpha1 is None else variant.alpha1
    a2, ac2, a3 = exponents(a1)
    DF_hat = cs.obs_V.d_hat if variant.observers else jnp.zeros(3, dtype)
    DM_hat = cs.obs_w.d_hat if variant.observers else jnp.zeros(3, dtype)
    if variant.aux_grad_clip > 0:     # training only: bounded reverse-mode sensitivities
        c = jnp.asarray(variant.aux_grad_clip, dtype)
        cs = cs.replace(chi_t=clip_cotangent(cs.chi_t, c), chi_M=clip_cotangent(cs.chi_M, c))
    xi_t = aux_root(variant, cs.chi_t)
    xi_M = aux_root(variant, cs.chi_M)

    V_t_next, dV_t = position_step(gains, cs, x, ref, a1, a2, dt)                           # Step 1
    V_e, u_tc, R3d = thrust_step(gains, info, cs, x, dV_t, DF_hat, xi_t, a1, a2, variant.aux_eps)  # Step 2
    omega_t, gamma = thrust_direction_rate(cs.q_t, R3d, gains.K_gamma, a3, ref.yaw_rate)  # (33)
    q_t_next = quat_filter_update(cs.q_t, omega_t, dt)                                      # Eq. (32)
    q_ew, omega_d, omega_tf_next, domega_tf = attitude_step(gains, cs, x, omega_t, a1, a2, dt)  # Step 3
    omega_e, u_Mc = rate_step(gains, info, cs, x, domega_tf, DM_hat, xi_M, a1, a2, variant.aux_eps)  # Step 4
    u_c = jnp.concatenate([u_tc[None], u_Mc])

    # Saturation as the plant applies it (Eq. 10): the observers and the auxiliary systems see it.
    u = jnp.clip(u_c, info.u_min, info.u_max)
    U_t1 = info.kt0 * (u[0] - u_tc)                                        # Eq. (30)
    U_M1 = info.K_omega0 * (u[1:] - u_Mc)                                  # Eq. (43)
    chi_t_next, chi_M_next = (anti_windup_update(cfg, variant, gains, cs, U_t1, U_M1, V_e, R3d, omega_e, xi_t, xi_M,
                                                 a1)
                              if variant.anti_windup else (cs.chi_t, cs.chi_M))
    obs_V, obs_w = (observers_update(cfg, variant, gains, info, cs, x, u) if variant.observers
                    else (cs.obs_V, cs.obs_w))

    nxt = PaperState(obs_V=obs_V, obs_w=obs_w, V_t=V_t_next, q_t=q_t_next,
                     omega_tf=omega_tf_next, chi_t=chi_t_next, chi_M=chi_M_next)
    diag = {"Delta_F_hat": DF_hat, "Delta_M_hat": DM_hat, "xi_t": xi_t, "xi_M": xi_M,
            "gamma": gamma, "q_e_w": q_ew, "omega_d": omega_d, "omega_tf": cs.omega_tf,
            "V_t": cs.V_t, "q_t": cs.q_t}
    return u_c, nxt, diag


# --------------------------------------------------------------------------------------------
# Registration: the four variants, with the stability conditions as the constraint of the two
# the theorems cover (the proposed law, and BS = the same law at alpha1 = 1).

def stability_constraint(gains, bounds=None, state="unsaturated", *, variant: PaperVariant = PaperVariant()):
    """(6,) relative margins the tuner keeps above its floor: each loop's max-min (Eq. 52, 62) and
    the four observer conditions (Eq. 17), at the variant's alpha1 (``ftcjax.stability``)."""

    g = (
        gains
        if variant.alpha1 is None
        else gains.replace(alpha1=jnp.asarray(variant.alpha1, jnp.result_type(gains.alpha1)))
    )
    b = stability.StabilityBounds.full_envelope(g) if bounds is None else bounds
    m = stability.margin_fn(g, b, state)
    return jnp.stack([m["inner_smallest"], m["outer_smallest"]] + [m[k] for k in stability.OBSERVER])


_DESCRIPTIONS = {
    "proposed": "finite-time backstepping with observers and anti-windup (Eq. 24-43)",
    "bs": "the same law with alpha1 = 1 (traditional backstepping / DSC, Remark 8)",
    "no_do": "proposed without disturbance observers (Delta_hat = 0)",
    "no_aux": "proposed without auxiliary anti-windup systems (xi = 0)",
}
_UNUSED = {"proposed": (), "bs": ("alpha1",), "no_do": ("K_1d", "K_2d", "K_3d", "K_4d"),
           "no_aux": ("K_chit", "K_chitf", "K_chiM", "K_chiMf")}
def _spec(name: str, variant: PaperVariant) -> ControllerSpec:
    return ControllerSpec(
        name, functools.partial(paper_init, variant=variant), functools.partial(paper_step, variant=variant), Gains,
        tunable=tuple(n for n in PAPER_TUNED if n not in _UNUSED[name]),
        constraint=(functools.partial(stability_constraint, variant=variant) if variant.certified else None),
        description=_DESCRIPTIONS[name], options=variant,
        configure=functools.partial(paper_controller, name))


@functools.lru_cache(maxsize=None)
def _configured(name: str, variant: PaperVariant) -> ControllerSpec:
    return _spec(name, variant)


def paper_controller(name: str = "proposed", **options) -> ControllerSpec:
    """The spec of one of the paper's variants (``VARIANTS``) with the given options
    (``PaperVariant``'s ``f_chi_t_sign``, ``sign_eps``, ``aux_eps``, ``aux_grad_clip``), e.g.
    ``SimConfig(controller=paper_controller("proposed", sign_eps=0.05))``. The same options give
    the same object (one compiled program); no options give the registered spec."""
    if name not in VARIANTS:
        raise ValueError(f"paper_controller: name must be one of {PAPER_VARIANTS}, got {name!r}")
    bad = sorted(set(options) - set(OPTIONS))
    if bad:
        raise ValueError(f"paper_controller: unknown options {bad}; valid: {list(OPTIONS)}")
    variant = dataclasses.replace(VARIANTS[name], **options)
    if variant == VARIANTS[name] and name in _REGISTERED:
        return _REGISTERED[name]
    return _configured(name, variant)


_REGISTERED = {}
for _name, _v in VARIANTS.items():
    _REGISTERED[_name] = register_controller(_spec(_name, _v))
