"""A plain NumPy implementation of the same closed loop, vectorised over samples.

It is written independently of the JAX code (closed-form reference derivatives, explicit
matrices) and serves two purposes: a correctness oracle for ``ftcjax.rollout`` (tests compare
trajectories) and the speed baseline of ``experiments.benchmark``.

Scope: the paper's controller (variants proposed, bs, no_do, no_aux), the step and figure-8
references, RK4 or Euler, literal CoM moment, wind step with drag. Arrays have the sample axis
first: (B, 3) etc.
"""

from __future__ import annotations

import dataclasses

import numpy as np

E3 = np.array([0.0, 0.0, 1.0])
A_A = np.array([[1.0, 1, 1, 1], [-1, 1, 1, -1], [1, 1, -1, -1], [1, -1, 1, -1]])


def _vsig(x, a):
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    safe = np.where(n > 0, n, 1.0)
    return np.where(n > 0, safe ** a * x / safe, 0.0)


def _sig(x, a):
    ax = np.abs(x)
    return np.where(ax > 0, np.sign(x) * np.where(ax > 0, ax, 1.0) ** a, 0.0)


def _qmul(a, b):
    w1, v1, w2, v2 = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]
    return np.concatenate([w1 * w2 - np.sum(v1 * v2, -1, keepdims=True),
                           w1 * v2 + w2 * v1 + np.cross(v1, v2)], -1)


def _conj(q):
    return q * np.array([1.0, -1, -1, -1])


def _rotmat(q):
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _rot(q, v):
    return np.einsum("bij,bj->bi", _rotmat(q), v)


def _rot_t(q, v):
    return np.einsum("bji,bj->bi", _rotmat(q), v)


def _qdot(q, w):
    return 0.5 * _qmul(q, np.concatenate([np.zeros_like(w[:, :1]), w], -1))


def _normalize(q):
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def reference(kind, p, target, t, B):
    """(P_d, dP_d/dt), (B, 3) each, closed forms of Eq. (69) / the step."""
    if kind == "step":
        return target.copy(), np.zeros((B, 3))
    h, r, ts, a, Tx, b, Ty = (p[:, i] for i in range(7))
    tau = t - ts
    after = t > ts
    wx, wy = 2 * np.pi / Tx, 2 * np.pi / Ty
    pos = np.stack([np.where(after, a - a * np.cos(wx * tau), 0.0), np.where(after, b * np.sin(wy * tau), 0.0),
                    -h * (1 - np.exp(-r * t))], -1)
    vel = np.stack([np.where(after, a * wx * np.sin(wx * tau), 0.0), np.where(after, b * wy * np.cos(wy * tau), 0.0),
                    -h * r * np.exp(-r * t)], -1)
    return pos, vel


class NumpyClosedLoop:
    """The closed loop for a batch: ``P`` holds the arrays of a batched ftcjax Scenario/Gains
    converted with ``np.asarray`` (see ``from_ftcjax``)."""

    def __init__(self, plant, dist, ref_kind, ref_p, ref_target, coeffs, gains, variant="proposed",
                 f_chi_t_sign=1, sign_eps=0.0):
        self.pl, self.d, self.c, self.g = plant, dist, coeffs, gains
        self.ref_kind, self.ref_p, self.ref_target = ref_kind, ref_p, ref_target
        self.variant, self.s, self.eps = variant, f_chi_t_sign, sign_eps

    def _osig(self, e, a):
        """The observers' vsig, or its smooth surrogate (||e||^2 + eps^2)^((a-1)/2) e."""
        if self.eps == 0:
            return _vsig(e, a)
        return (np.sum(e * e, -1, keepdims=True) + self.eps ** 2) ** ((a - 1) / 2) * e

    @classmethod
    def from_ftcjax(cls, scenarios, gains, variant="proposed", f_chi_t_sign=1, sign_eps=0.0):
        """From a batched ftcjax Scenario and one (unbatched) Gains."""
        B = np.asarray(scenarios.x0.pos_w).shape[0]
        tonp = lambda obj: {f.name: np.asarray(getattr(obj, f.name)) for f in dataclasses.fields(obj)}  # noqa: E731
        g = {k: np.broadcast_to(v, (B,) + v.shape) for k, v in tonp(gains).items()}
        return cls(tonp(scenarios.plant), tonp(scenarios.dist), scenarios.ref.kind, np.asarray(scenarios.ref.p),
                   np.asarray(scenarios.ref.target), tonp(scenarios.coeffs), g, variant, f_chi_t_sign, sign_eps)

    # ---- plant (Eq. 1, 8-11, 64-68)
    def plant_deriv(self, t, x, u):
        pl, d = self.pl, self.d
        P, V, q, w, ua = x
        um = 0.25 * u @ A_A                                       # A_a^-1 = A_a^T / 4
        dua = (um - ua) / pl["Tr"][:, None]
        uc = ua @ A_A.T
        T = pl["kf"] * uc[:, 0]
        M = np.stack([pl["kf"] * pl["l1"] * uc[:, 1], pl["kf"] * pl["l2"] * uc[:, 2], pl["kq"] * uc[:, 3]], -1)
        on = (t > d["t_wind"])[:, None]
        Vw = on * (d["wind_w"] + d["gust_amp"] * np.sin(d["gust_freq"] * t + d["gust_phase"]))
        if d["turb_amp"].shape[-2] > 0:  # Dryden sum of cosines, wind axes -> earth
            s = np.sum(d["turb_amp"] * np.cos(d["turb_freq"] * t + d["turb_phase"]), axis=-2)
            Vw = Vw + np.einsum("bij,bj->bi", d["turb_dir"], s)
        vb = _rot_t(q, V - Vw)
        dF = -0.5 * d["rho"][:, None] * d["A_b"] * vb * np.abs(vb)
        dM = pl["kf"][:, None] * np.stack([d["P_C"][:, 1] * uc[:, 1], d["P_C"][:, 0] * uc[:, 2], 0 * T], -1)
        F = np.stack([0 * T, 0 * T, -T], -1) + dF
        dV = pl["g"][:, None] * E3 + _rot(q, F) / pl["m"][:, None]
        J = pl["J"]
        dw = (M + dM - np.cross(w, J * w)) / J
        return [V, dV, _qdot(q, w), dw, dua]

    def integrate(self, t, x, u, dt, method):
        f = lambda tt, xx: self.plant_deriv(tt, xx, u)  # noqa: E731
        add = lambda x, k, h: [a + h * b for a, b in zip(x, k, strict=True)]  # noqa: E731
        if method == "euler":
            x1 = add(x, f(t, x), dt)
        else:
            k1 = f(t, x)
            k2 = f(t + dt / 2, add(x, k1, dt / 2))
            k3 = f(t + dt / 2, add(x, k2, dt / 2))
            k4 = f(t + dt, add(x, k3, dt))
            x1 = [a + dt * (b + 2 * c + 2 * e + h) / 6 for a, b, c, e, h in zip(x, k1, k2, k3, k4, strict=True)]
        x1[2] = _normalize(x1[2])
        return x1

    # ---- controller (Eq. 24-43)
    def init(self, x):
        P, V, q, w, ua = x
        g, B = self.g, V.shape[0]
        aux = self.variant != "no_aux"
        return dict(Vh=V.copy(), DF=np.zeros((B, 3)), wh=w.copy(), DM=np.zeros((B, 3)), Vt=V.copy(), qt=q.copy(),
                    wtf=np.zeros((B, 3)),
                    chit=g["xi_t0"] ** 3 / 3 if aux else np.zeros(B),
                    chiM=g["xi_M0"] ** 3 / 3 if aux else np.zeros((B, 3)))

    def control(self, cs, x, Pd, dPd, dt):
        g, c, pl = self.g, self.c, self.pl
        P, V, q, w, _ = x
        a1 = np.ones_like(g["alpha1"]) if self.variant == "bs" else g["alpha1"]
        a2, ac2 = 2 - 1 / a1, 2 * a1 - 1
        a3 = (a1 + ac2 - 1) / ac2
        col = lambda v: v[:, None]  # noqa: E731
        use_do, use_aux = self.variant != "no_do", self.variant != "no_aux"
        DF = cs["DF"] if use_do else 0 * cs["DF"]
        DM = cs["DM"] if use_do else 0 * cs["DM"]
        xit, xiM = np.cbrt(3 * cs["chit"]), np.cbrt(3 * cs["chiM"])
        Vd = dPd - col(g["K_P"]) * _vsig_b(P - Pd, a1)
        dVt = -col(g["K_Vf"]) * _vsig_b(cs["Vt"] - Vd, a2)
        Ve = V - cs["Vt"]
        Uvc = -col(pl["g"]) * E3 + dVt - DF - col(g["K_V"]) * _vsig_b(Ve, a2)
        Uvd = Uvc.copy()
        Uvd[:, 2] = np.minimum(Uvc[:, 2], -g["T_bar"])
        nU = np.linalg.norm(Uvd, axis=-1)
        utc = (nU + _sig(xit, 2 * a1 - 1)) / c["kt0"]
        R3d = -Uvd / nU[:, None]
        gam = _rot_t(cs["qt"], R3d)
        wt = np.stack([-g["K_gamma"] * _sig(gam[:, 1], a3), g["K_gamma"] * _sig(gam[:, 0], a3), 0 * gam[:, 0]], -1)
        qe = _qmul(_conj(cs["qt"]), q)
        sgn = np.where(qe[:, 0] >= 0, 1.0, -1.0)
        wed = -col(g["K_q"] * sgn) * _vsig_b(qe[:, 1:], a1)
        wd = _rot_t(qe, wt) + wed
        dwtf = -col(g["K_omegaf"]) * _vsig_b(cs["wtf"] - wd, a2)
        we = w - cs["wtf"]
        Kw0 = np.stack([c["kphi0"], c["ktheta0"], c["kpsi0"]], -1)
        UMc = -col(g["K_omega"]) * _vsig_b(we, a2) - DM + dwtf + _sig(xiM, col(2 * a1 - 1))
        uMc = UMc / Kw0
        uc = np.concatenate([utc[:, None], uMc], -1)
        u = np.clip(uc, pl["u_min"], pl["u_max"])
        Ut1 = c["kt0"] * (u[:, 0] - utc)
        UM1 = Kw0 * (u[:, 1:] - uMc)
        nxt = dict(cs)
        if use_aux:
            p = 2 / a1 - 2
            fct = self.s * _npow_b(Ve, p) * np.sum(Ve * R3d, -1) * Ut1 + np.abs(Ut1) ** (1 + a1)
            dchit = -g["K_chit"] * _sig(xit, a1 + 2) - g["K_chitf"] * fct * xit + _sig(Ut1, a1) * xit ** 2
            fcM = col(_npow_b(we, p)) * we * UM1 + np.abs(UM1) ** col(1 + a1)
            dchiM = (-col(g["K_chiM"]) * _sig(xiM, col(a1 + 2)) - col(g["K_chiMf"]) * fcM * xiM
                     + _sig(UM1, col(a1)) * xiM ** 2)
            nxt["chit"] = cs["chit"] + dt * dchit
            nxt["chiM"] = cs["chiM"] + dt * dchiM
        if use_do:
            UV = -_rot(q, np.tile(E3, (q.shape[0], 1))) * col(c["kt0"] * u[:, 0])
            eV = cs["Vh"] - V
            nxt["Vh"] = cs["Vh"] + dt * (UV + col(pl["g"]) * E3 - col(g["K_1d"]) * self._osig(eV, 0.5) + cs["DF"])
            nxt["DF"] = cs["DF"] + dt * (-col(g["K_2d"]) * self._osig(eV, 0.0))
            ew = cs["wh"] - w
            nxt["wh"] = cs["wh"] + dt * (Kw0 * u[:, 1:] - col(g["K_3d"]) * self._osig(ew, 0.5) + cs["DM"])
            nxt["DM"] = cs["DM"] + dt * (-col(g["K_4d"]) * self._osig(ew, 0.0))
        nxt["Vt"] = cs["Vt"] + dt * dVt
        nxt["qt"] = _normalize(cs["qt"] + dt * _qdot(cs["qt"], wt))
        nxt["wtf"] = cs["wtf"] + dt * dwtf
        return uc, u, nxt

    def run(self, x0, dt, n_steps, log_every=1, method="rk4"):
        """Simulate; returns dict of logged arrays (B, n_log, ...), rows at t = 0, ..., n dt."""
        x = [np.array(v, dtype=float) for v in x0]
        cs = self.init(x)
        B = x[0].shape[0]
        rows = {"t": [], "pos": [], "u_cmd": []}
        for k in range(n_steps + 1):
            t = k * dt
            Pd, dPd = reference(self.ref_kind, self.ref_p, self.ref_target, t, B)
            uc, u, cs_next = self.control(cs, x, Pd, dPd, dt)
            if k % log_every == 0:
                rows["t"].append(t)
                rows["pos"].append(x[0].copy())
                rows["u_cmd"].append(uc)
            if k == n_steps:
                break
            x = self.integrate(t, x, u, dt, method)
            cs = cs_next
        return {"t": np.asarray(rows["t"]), "pos": np.stack(rows["pos"], 1), "u_cmd": np.stack(rows["u_cmd"], 1)}


def _vsig_b(x, a):
    """vsig with a per-sample exponent a (B,)."""
    return _vsig(x, np.asarray(a)[:, None] if np.ndim(a) else a)


def _npow_b(x, p):
    p = np.asarray(p)
    if np.all(p == 0):
        return np.ones(x.shape[0])
    n = np.linalg.norm(x, axis=-1)
    return np.where(n > 0, np.where(n > 0, n, 1.0) ** p, np.where(p == 0, 1.0, 0.0))


def x0_from_ftcjax(scenarios):
    x = scenarios.x0
    return [np.asarray(x.pos_w), np.asarray(x.vel_w), np.asarray(x.quat), np.asarray(x.omega_b), np.asarray(x.u_a)]
