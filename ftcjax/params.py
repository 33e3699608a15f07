"""Physical parameters of the true plant, the nominal coefficients the controller is told, and
the disturbance settings. All are pytrees whose leaves can be vmapped and differentiated.

The paper's Table 1 (the simulated plant) is missing from its text; ``PlantParams.paper()`` is the
proposed "true plant" of docs/readings.md (the true plant), which makes the nominal coefficients a crude
(about +-10 %) approximation as the paper intends.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from .files import write_json
from .gain_transforms import Interval
from .types import is_concrete, pytree

__all__ = ["PlantParams", "NominalCoeffs", "DisturbanceParams", "Gains", "GainsJSON", "check_finite_leaves", "as_float"]


def as_float(x, dtype=None):
    """``x`` as an array of ``dtype``, by default the enabled float (float64 with x64, else
    float32): the constructor of every default parameter and gain."""
    return jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))


def _check_shape(name, x, shape, nb=0):
    """Shape check ignoring ``nb`` leading batch axes."""
    if tuple(np.shape(x))[nb:] != tuple(shape) or np.ndim(x) < nb:
        raise ValueError(f"{name} must have shape {tuple(shape)}"
                         + (f" after {nb} batch axes" if nb else "") + f", got {tuple(np.shape(x))}")


def _check_positive(name, x):
    if is_concrete(x) and not np.all(np.asarray(x) > 0):
        raise ValueError(f"{name} must be > 0 (valid range (0, inf)), got {np.asarray(x)}")


def _check_nonneg(name, x):
    if is_concrete(x) and not np.all(np.asarray(x) >= 0):
        raise ValueError(f"{name} must be >= 0 (valid range [0, inf)), got {np.asarray(x)}")


def check_finite_leaves(name, tree):
    """Raise ValueError if a concrete floating leaf of ``tree`` holds NaN or inf."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        if is_concrete(leaf) and jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            if not np.all(np.isfinite(np.asarray(leaf))):
                raise ValueError(f"{name}{jax.tree_util.keystr(path)} must be finite")


@pytree
class PlantParams:
    """The true quadrotor (Eq. 1, 2, 9-11, 68) and its channel input limits (Eq. 10).

    m: mass, kg.  g: gravity, m/s^2.  J: (3,) principal inertias (Jxx, Jyy, Jzz), kg m^2 (Eq. 2).
    kf: thrust of one motor per unit throttle, N (Eq. 11; T = kf u_t, u_t = sum of throttles).
    kq: yaw torque per unit u_psi, N m.  l1: lateral rotor offset (roll arm), m.
    l2: longitudinal rotor offset (pitch arm), m.  Tr: motor time constant, s (Eq. 68).
    u_min, u_max: (4,) limits of (u_t, u_phi, u_theta, u_psi) (Eq. 10).
    """

    m: jax.Array
    g: jax.Array
    J: jax.Array
    kf: jax.Array
    kq: jax.Array
    l1: jax.Array
    l2: jax.Array
    Tr: jax.Array
    u_min: jax.Array
    u_max: jax.Array

    @classmethod
    def paper(cls, dtype=None):
        """The proposed true plant (docs/readings.md: Table 1 is missing), with the Section V input limits."""
        return cls(
            m=as_float(0.55, dtype),
            g=as_float(9.81, dtype),
            J=as_float([1.15e-3, 1.55e-3, 2.4e-3], dtype),
            kf=as_float(5.0, dtype),
            kq=as_float(0.80, dtype),
            l1=as_float(0.10, dtype),
            l2=as_float(0.11, dtype),
            Tr=as_float(0.05, dtype),
            u_min=as_float([0.1, -1.0, -1.0, -1.0], dtype),
            u_max=as_float([2.0, 1.0, 1.0, 1.0], dtype),
        )

    @classmethod
    def experiment(cls, dtype=None):
        """A 550 g plant for the experiment's circle (Section VI), chosen so that the experiment's
        identified coefficients (40.3, 1273, 881, 276) are each within about 10 % of the truth:
        kf/m = 42.0 (+4 %), kf l1/Jxx = 1274 (0 %), kf l2/Jyy = 979 (+11 %), kq/Jzz = 257 (-7 %).
        The input scale is 4.2x smaller than the simulation's (hover u_t = mg/kf = 0.234), so the
        limits are scaled by 1/4: u_t in [0.025, 0.5] (thrust/weight 2.1), |u_i| <= 0.25."""
        return cls(
            m=as_float(0.55, dtype),
            g=as_float(9.81, dtype),
            J=as_float([1.45e-3, 2.36e-3, 3.6e-3], dtype),
            kf=as_float(23.1, dtype),
            kq=as_float(0.925, dtype),
            l1=as_float(0.08, dtype),
            l2=as_float(0.10, dtype),
            Tr=as_float(0.03, dtype),
            u_min=as_float([0.025, -0.25, -0.25, -0.25], dtype),
            u_max=as_float([0.5, 0.25, 0.25, 0.25], dtype),
        )

    def validate(self, nb=0):
        """Raise ValueError for shapes or (concrete) values outside the valid ranges."""
        for name in ("m", "g", "kf", "kq", "l1", "l2", "Tr"):
            _check_shape(f"PlantParams.{name}", getattr(self, name), (), nb)
        for name in ("J", ):
            _check_shape(f"PlantParams.{name}", getattr(self, name), (3,), nb)
        _check_shape("PlantParams.u_min", self.u_min, (4,), nb)
        _check_shape("PlantParams.u_max", self.u_max, (4,), nb)
        for name in ("m", "J", "kf", "kq", "l1", "l2", "Tr"):
            _check_positive(f"PlantParams.{name}", getattr(self, name))
        _check_nonneg("PlantParams.g", self.g)
        if is_concrete(self.u_min) and is_concrete(self.u_max):
            lo, hi = np.asarray(self.u_min), np.asarray(self.u_max)
            if not np.all(lo <= hi):
                raise ValueError(f"PlantParams.u_min must be <= u_max elementwise, got u_min={lo}, u_max={hi}")
        check_finite_leaves("PlantParams", self)
        return self

    @property
    def hover_throttle(self):
        """Collective u_t that balances gravity, m g / kf."""
        return self.m * self.g / self.kf


@pytree
class NominalCoeffs:
    """All the controller is told of the model (Eq. 12-14): k_t0 ~ kf/m, k_phi0 ~ kf l1/Jxx,
    k_theta0 ~ kf l2/Jyy, k_psi0 ~ kq/Jzz; and J0, a (3,) nominal diagonal inertia (kg m^2) for
    the controllers that model Eq. 8's gyroscopic term W x J W (the paper's law does not: it is
    part of its lumped Delta M). Only J0's ratios matter to them."""

    kt0: jax.Array
    kphi0: jax.Array
    ktheta0: jax.Array
    kpsi0: jax.Array
    J0: jax.Array

    @classmethod
    def paper(cls, dtype=None):
        """Section V: (10, 400, 400, 300); J0 = (1.2, 1.5, 2.5) g m^2, a designer's round
        estimate of the simulated plant's (1.15, 1.55, 2.4) (the paper gives no inertia)."""
        return cls(kt0=as_float(10.0, dtype), kphi0=as_float(400.0, dtype), ktheta0=as_float(400.0, dtype),
                   kpsi0=as_float(300.0, dtype), J0=as_float([1.2e-3, 1.5e-3, 2.5e-3], dtype))

    @classmethod
    def experiment(cls, dtype=None):
        """Section VI least-squares identification: (40.3, 1273, 881, 276); J0 = (1.5, 2.4, 3.5)
        g m^2, a round estimate of the experiment plant's (1.45, 2.36, 3.6)."""
        return cls(kt0=as_float(40.3, dtype), kphi0=as_float(1273.0, dtype), ktheta0=as_float(881.0, dtype),
                   kpsi0=as_float(276.0, dtype), J0=as_float([1.5e-3, 2.4e-3, 3.5e-3], dtype))

    @property
    def K_omega0(self):
        """(3,) diagonal of K_omega0 = diag(k_phi0, k_theta0, k_psi0) (Eq. 14)."""
        return jnp.stack([self.kphi0, self.ktheta0, self.kpsi0], -1)

    def validate(self, nb=0):
        for name in ("kt0", "kphi0", "ktheta0", "kpsi0"):
            _check_shape(f"NominalCoeffs.{name}", getattr(self, name), (), nb)
            _check_positive(f"NominalCoeffs.{name}", getattr(self, name))
        _check_shape("NominalCoeffs.J0", self.J0, (3,), nb)
        _check_positive("NominalCoeffs.J0", self.J0)
        check_finite_leaves("NominalCoeffs", self)
        return self


@pytree
class DisturbanceParams:
    """External disturbances (Eq. 64-67) and the richer models of ``disturbances.py``.

    wind_w:    (3,) wind velocity in the earth frame after onset, m/s (Eq. 65).
    t_wind:    wind onset time, s (the paper: a step at 8 s).
    rho:       air density, kg/m^3 (Eq. 66).
    A_b:       (3,) effective drag areas in the body axes, m^2 (Eq. 66).
    P_C:       (3,) centre-of-mass offset in the body frame, m (Eq. 67).
    gust_amp:  (3,) amplitude of a sinusoidal gust added to the wind, m/s (0: off).
    gust_freq: (3,) its frequency, rad/s.
    gust_phase:(3,) its phase, rad.
    turb_amp, turb_freq, turb_phase: (n, 3) Dryden turbulence as a sum of n cosines per wind axis
      (``turbulence.dryden_components``); n = 0: none. Added to the wind at all times.
    turb_dir:  (3, 3) wind axes (u along the mean wind, v across, w down) to earth frame.
    """

    wind_w: jax.Array
    t_wind: jax.Array
    rho: jax.Array
    A_b: jax.Array
    P_C: jax.Array
    gust_amp: jax.Array
    gust_freq: jax.Array
    gust_phase: jax.Array
    turb_amp: jax.Array
    turb_freq: jax.Array
    turb_phase: jax.Array
    turb_dir: jax.Array

    @staticmethod
    def no_turbulence(dtype=None):
        """The turbulence fields of "no turbulence": 0 cosines per axis, identity axes (a dict to
        pass to the constructor or ``replace``)."""
        z = jnp.zeros((0, 3), as_float(0.0, dtype).dtype)
        return dict(turb_amp=z, turb_freq=z, turb_phase=z, turb_dir=jnp.eye(3, dtype=z.dtype))

    @classmethod
    def paper(cls, dtype=None):
        """Section V: wind step (5, 5, 0) m/s at 8 s, A_b = (0.02, 0.02, 0.04) m^2,
        rho = 1.225 kg/m^3 (not given by the paper), P_C = (0.03, 0.03, 0) m; no gust."""
        z3 = as_float([0.0, 0.0, 0.0], dtype)
        return cls(wind_w=as_float([5.0, 5.0, 0.0], dtype), t_wind=as_float(8.0, dtype), rho=as_float(1.225, dtype),
                   A_b=as_float([0.02, 0.02, 0.04], dtype), P_C=as_float([0.03, 0.03, 0.0], dtype),
                   gust_amp=z3, gust_freq=z3, gust_phase=z3, **cls.no_turbulence(dtype))

    @classmethod
    def none(cls, dtype=None):
        """No wind, no drag, no CoM offset."""
        z3 = as_float([0.0, 0.0, 0.0], dtype)
        return cls(wind_w=z3, t_wind=as_float(0.0, dtype), rho=as_float(0.0, dtype), A_b=z3, P_C=z3,
                   gust_amp=z3, gust_freq=z3, gust_phase=z3, **cls.no_turbulence(dtype))

    def validate(self, nb=0):
        for name in ("t_wind", "rho"):
            _check_shape(f"DisturbanceParams.{name}", getattr(self, name), (), nb)
        for name in ("wind_w", "A_b", "P_C", "gust_amp", "gust_freq", "gust_phase"):
            _check_shape(f"DisturbanceParams.{name}", getattr(self, name), (3,), nb)
        n = np.shape(self.turb_amp)[nb:nb + 1]
        for name in ("turb_amp", "turb_freq", "turb_phase"):
            _check_shape(f"DisturbanceParams.{name}", getattr(self, name), tuple(n) + (3,), nb)
        _check_shape("DisturbanceParams.turb_dir", self.turb_dir, (3, 3), nb)
        _check_nonneg("DisturbanceParams.rho", self.rho)
        _check_nonneg("DisturbanceParams.A_b", self.A_b)
        check_finite_leaves("DisturbanceParams", self)
        return self


class GainsJSON:
    """Dict and JSON I/O for a gains pytree; the class supplies the classmethod ``default(dtype)``
    (its default gains, the values a ``partial=True`` load fills in) and ``validate()``."""

    def to_dict(self):
        """Plain-Python dict (lists and floats), for JSON."""
        return {f.name: np.asarray(getattr(self, f.name)).tolist() for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d, dtype=None, partial=False, source=None):
        """Gains from a {name: value} dict. Every field is required unless ``partial=True`` (then
        the missing ones come from the defaults: the paper's gains for ``Gains``). Values must be
        numbers or lists of numbers. ``source`` names the origin in error messages."""
        where = f"{source}: " if source else ""
        if not isinstance(d, dict):
            raise ValueError(f"{where}{cls.__name__} must be a JSON object {{name: value}}, got {type(d).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = set(d) - set(names)
        if unknown:
            raise ValueError(f"{where}unknown gain names {sorted(unknown)} for {cls.__name__}; valid names: {names}")
        for k, v in d.items():
            flat = v if isinstance(v, list) else [v]
            if not flat or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat):
                raise ValueError(f"{where}{cls.__name__}.{k} must be a number or a list of numbers, got {v!r}")
        missing = [k for k in names if k not in d]
        if missing and not partial:
            raise ValueError(f"{where}{cls.__name__} is missing {missing}; give every field, or load with "
                             "partial=True to take the missing ones from the defaults")
        base = cls.default(dtype).to_dict() if missing else {}
        base.update(d)
        try:
            return cls(**{k: as_float(base[k], dtype) for k in names}).validate()
        except ValueError as e:
            raise ValueError(f"{where}{e}") from None

    def to_json(self, path):
        """Write ``{"controller_gains": class name, "gains": to_dict()}`` to ``path`` atomically."""
        write_json(path, {"controller_gains": type(self).__name__, "gains": self.to_dict()})

    @classmethod
    def from_json(cls, path, dtype=None, partial=False):
        """Load gains written by ``to_json`` (or a plain {name: value} file). A file written for
        another gains class is refused, and so are missing fields unless ``partial=True``; every
        error names the file."""
        try:
            with open(path) as fh:
                d = json.load(fh)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{path}: must hold a JSON object, got {type(d).__name__}")
        kind = d.get("controller_gains")
        if kind is not None and kind != cls.__name__:
            raise ValueError(f"{path} holds {kind} gains, not {cls.__name__}")
        return cls.from_dict(d["gains"] if "gains" in d else d, dtype, partial, source=path)


XI0_MAX = 1.0   # largest accepted initial anti-windup state xi(0) (the paper's reading uses 0.01)


@pytree
class Gains(GainsJSON):
    """Every gain of the paper's controller (Remark 7), the observer gains, alpha1 and the two
    constants the paper leaves open (T_bar of Eq. 31, the initial auxiliary states).

    alpha1: the fractional power, 2/3 < alpha1 <= 1 (1: the BS special case, Remark 8; alpha3 > 0
      of Eq. 33 is alpha1 > 2/3, docs/stability.md 4.2); the other
      exponents are derived from it: alpha2 = 2 - 1/alpha1, alpha_c2 = 2 alpha1 - 1,
      alpha3 = (alpha1 + alpha_c2 - 1)/alpha_c2.
    K_P, K_V, K_q, K_omega: nominal tracking gains (Eq. 25, 28, 39, 42).
    K_Vf, K_gamma, K_omegaf: finite-time filter gains (Eq. 26, 33, 40).
    K_1d, K_2d: velocity-loop observer gains (Eq. 21). K_3d, K_4d: rate-loop observer (Eq. 22).
    K_chit, K_chitf, K_chiM, K_chiMf: anti-windup auxiliary systems (Eq. 30, 43).
    T_bar: the vertical guard of Eq. (31), m/s^2 (docs/readings.md: 1 = k_t0 u_t,min).
    xi_t0, xi_M0 (3,): initial auxiliary states xi_t(0), xi_M(0). xi = 0 is an equilibrium of
      Eq. (30)/(43) (docs/readings.md), so the default is 0.01, which lets the anti-windup act.
    TRANSFORMS: how a tuner moves alpha1 (the interval (2/3, 1]); every other gain is positive.
    """

    TRANSFORMS = {"alpha1": Interval(2.0 / 3.0, 1.0)}

    alpha1: jax.Array
    K_P: jax.Array
    K_V: jax.Array
    K_q: jax.Array
    K_omega: jax.Array
    K_Vf: jax.Array
    K_gamma: jax.Array
    K_omegaf: jax.Array
    K_1d: jax.Array
    K_2d: jax.Array
    K_3d: jax.Array
    K_4d: jax.Array
    K_chit: jax.Array
    K_chitf: jax.Array
    K_chiM: jax.Array
    K_chiMf: jax.Array
    T_bar: jax.Array
    xi_t0: jax.Array
    xi_M0: jax.Array

    @classmethod
    def paper(cls, dtype=None):
        """The Section V gains."""
        f = lambda v: as_float(v, dtype)  # noqa: E731
        return cls(alpha1=f(0.9), K_P=f(1.0), K_V=f(4.0), K_q=f(15.0), K_omega=f(40.0),
                   K_Vf=f(15.0), K_gamma=f(15.0), K_omegaf=f(15.0),
                   K_1d=f(10.0), K_2d=f(8.0), K_3d=f(10.0), K_4d=f(8.0),
                   K_chit=f(1.0), K_chitf=f(0.1), K_chiM=f(1.0), K_chiMf=f(0.1),
                   T_bar=f(1.0), xi_t0=f(0.01), xi_M0=f([0.01, 0.01, 0.01]))

    @classmethod
    def default(cls, dtype=None):
        """The default gains: the paper's (``paper``)."""
        return cls.paper(dtype)

    # The gains a tuner may change (T_bar and the initial auxiliary states are settings, not
    # gains): the one list; ``controllers.PAPER_TUNED`` and ``stability.TUNABLE`` (without alpha1,
    # which the stability margins take as given) are read from it.
    TUNABLE = ("alpha1", "K_P", "K_V", "K_q", "K_omega", "K_Vf", "K_gamma", "K_omegaf", "K_1d", "K_2d",
               "K_3d", "K_4d", "K_chit", "K_chitf", "K_chiM", "K_chiMf")
    POSITIVE = ("K_P", "K_V", "K_q", "K_omega", "K_Vf", "K_gamma", "K_omegaf", "K_1d", "K_2d",
                "K_3d", "K_4d", "K_chitf", "K_chiMf", "T_bar")
    NONNEG = ("K_chit", "K_chiM")

    def validate(self, nb=0):
        for f in dataclasses.fields(self):
            shape = (3,) if f.name == "xi_M0" else ()
            _check_shape(f"Gains.{f.name}", getattr(self, f.name), shape, nb)
        a = self.alpha1
        if is_concrete(a) and not np.all((np.asarray(a) > 2.0 / 3.0) & (np.asarray(a) <= 1.0)):
            raise ValueError(f"Gains.alpha1 must be in (2/3, 1]: Remark 8 asks 1/2 < alpha1 <= 1 and "
                             f"alpha3 = (3 alpha1 - 2)/(2 alpha1 - 1) > 0 (Eq. 33); got {np.asarray(a)}")
        for name in self.POSITIVE:
            _check_positive(f"Gains.{name}", getattr(self, name))
        for name in self.NONNEG:
            _check_nonneg(f"Gains.{name}", getattr(self, name))
        for name in ("xi_t0", "xi_M0"):
            x = getattr(self, name)
            if is_concrete(x) and not np.all((np.asarray(x) >= 0) & (np.asarray(x) <= XI0_MAX)):
                raise ValueError(f"Gains.{name} must be in [0, {XI0_MAX:g}] (the seed of the anti-windup state; its "
                                 f"sign is set by the dynamics, and xi^(2 alpha1 - 1) enters the commands), "
                                 f"got {np.asarray(x)}")
        check_finite_leaves("Gains", self)
        return self

