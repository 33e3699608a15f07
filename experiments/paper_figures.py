"""The figures of experiments.paper, in the spirit of the paper's Figs. 2-6 and 9-10, plus one
position figure per case against the baselines."""

from __future__ import annotations

import os

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from experiments.claims import PAPER
from ftcjax import quaternion as Q
from ftcjax.cli import save_figure

NAMES = {"proposed": "Proposed", "no_do": "Without DO", "bs": "BS", "no_aux": "Without AU",
         "apm": "APM-style", "px4": "PX4-style", "se3": "SE(3)"}
STYLES = {"proposed": "-", "no_do": "--", "bs": "-.", "no_aux": ":", "apm": "--", "px4": "-.", "se3": ":"}


class Figures:
    """Each method draws one figure from ``logs`` ({case: {controller: Log}}) into ``out_dir``."""

    def __init__(self, logs, out_dir, plant_limits):
        matplotlib.use("Agg")
        self.plt, self.logs, self.out_dir, self.limits, self.files = plt, logs, out_dir, plant_limits, []

    def save(self, fig, name):
        fig.tight_layout()
        save_figure(fig, os.path.join(self.out_dir, name), dpi=110)
        self.plt.close(fig)
        self.files.append(name)

    def positions(self, case, variants, name, title):
        fig, ax = self.plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        L = self.logs[case]
        for i, lab in enumerate("xyz"):
            t = np.asarray(L[variants[0]].t)
            ax[i].plot(t, np.asarray(L[variants[0]].ref_pos[:, i]), "k", lw=2.5, alpha=0.3, label="Reference")
            for v in variants:
                ax[i].plot(np.asarray(L[v].t), np.asarray(L[v].state.pos_w[:, i]), STYLES[v], label=NAMES[v])
            ax[i].set_ylabel(f"{lab} (m)")
            ax[i].grid(alpha=0.3)
        ax[0].legend(ncol=4, fontsize=8)
        ax[0].set_title(title)
        ax[-1].set_xlabel("t (s)")
        self.save(fig, name)

    def case1_inputs(self):
        """Fig. 3: Case 1's inputs with their limits, proposed against without AU."""
        plt = self.plt
        L = self.logs["case1"]
        fig, ax = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
        labels = ["$u_t$", r"$u_\phi$", r"$u_\theta$", r"$u_\psi$"]
        lo, hi = self.limits["case1"]
        for i in range(4):
            for v in ("proposed", "no_aux"):
                ax[i].plot(np.asarray(L[v].t), np.asarray(L[v].u_sat[:, i]), STYLES[v], label=NAMES[v] + " (applied)")
            ax[i].plot(
                np.asarray(L["proposed"].t),
                np.asarray(L["proposed"].u_cmd[:, i]),
                color="C2",
                lw=0.6,
                alpha=0.6,
                label="Proposed (command)",
            )
            ax[i].axhline(lo[i], color="r", lw=0.8)
            ax[i].axhline(hi[i], color="r", lw=0.8)
            ax[i].set_ylabel(labels[i])
            ax[i].set_ylim(lo[i] - 0.3 * (hi[i] - lo[i]), hi[i] + 0.3 * (hi[i] - lo[i]))
            ax[i].grid(alpha=0.3)
        ax[0].legend(fontsize=7, ncol=3)
        ax[0].set_title("Case 1: control inputs and limits (Fig. 3)")
        ax[-1].set_xlabel("t (s)")
        self.save(fig, "fig3_case1_inputs.png")

    def case1_thrust(self):
        """Case 1's thrust command, without AU against proposed (desaturation)."""
        plt = self.plt
        L = self.logs["case1"]
        hi = self.limits["case1"][1]
        fig, ax = plt.subplots(1, 1, figsize=(8, 3.2))
        for v in ("proposed", "no_aux"):
            ax.plot(np.asarray(L[v].t), np.asarray(L[v].u_cmd[:, 0]), STYLES[v], label=NAMES[v] + " $u_{t,c}$")
        ax.axhline(hi[0], color="r", lw=0.8, label="$u_{t,max}$")
        ax.set_xlim(0, 2)
        ax.set_ylim(0, 15)
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=8)
        ax.set_title("Case 1: thrust command, Without AU vs Proposed (desaturation)")
        ax.grid(alpha=0.3)
        self.save(fig, "fig3b_case1_ut_au.png")

    def case2_path(self):
        """Fig. 4: Case 2's 3-D path."""
        plt = self.plt
        L = self.logs["case2"]
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(111, projection="3d")
        r = np.asarray(L["proposed"].ref_pos)
        ax.plot(r[:, 0], r[:, 1], -r[:, 2], "k", lw=2.5, alpha=0.3, label="Reference")
        for v in ("proposed", "bs", "no_do"):
            p = np.asarray(L[v].state.pos_w)
            ax.plot(p[:, 0], p[:, 1], -p[:, 2], STYLES[v], label=NAMES[v])
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("altitude -z (m)")
        ax.legend(fontsize=8)
        ax.set_title("Case 2: 3-D path (Fig. 4)")
        self.save(fig, "fig4_case2_path3d.png")

    def case2_attitude(self):
        """Fig. 5: Case 2's attitude."""
        plt = self.plt
        L = self.logs["case2"]
        fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for v in ("proposed", "bs", "no_do"):
            e = np.rad2deg(np.asarray(Q.to_euler(L[v].state.quat)))
            for i, lab in enumerate(["roll", "pitch", "yaw"]):
                ax[i].plot(np.asarray(L[v].t), e[:, i], STYLES[v], lw=0.8, label=NAMES[v])
                ax[i].set_ylabel(f"{lab} (deg)")
                ax[i].grid(alpha=0.3)
        ax[0].legend(fontsize=8, ncol=3)
        ax[0].set_title("Case 2: attitude (Fig. 5)")
        ax[-1].set_xlabel("t (s)")
        self.save(fig, "fig5_case2_attitude.png")

    def case2_omegaz(self):
        """Fig. 6: Case 2's yaw rate and its command."""
        plt = self.plt
        L = self.logs["case2"]
        fig, ax = plt.subplots(1, 1, figsize=(8, 3.2))
        ax.plot(np.asarray(L["proposed"].t), np.asarray(L["proposed"].state.omega_b[:, 2]), label=r"$\omega_z$")
        ax.plot(
            np.asarray(L["proposed"].t),
            np.asarray(L["proposed"].ctrl["omega_tf"][:, 2]),
            "--",
            label=r"$\omega_{tf,z}$ (command)",
        )
        ax.set_xlabel("t (s)")
        ax.set_ylabel("rad/s")
        ax.legend()
        ax.grid(alpha=0.3)
        ax.set_title(r"Case 2: $\omega_z$ tracking (Fig. 6)")
        self.save(fig, "fig6_case2_omegaz.png")

    def circle_xy(self):
        """The circle's horizontal path."""
        plt = self.plt
        L = self.logs["circle"]
        fig, ax = plt.subplots(1, 1, figsize=(5.5, 5.5))
        r = np.asarray(L["proposed"].ref_pos)
        ax.plot(r[:, 0], r[:, 1], "k", lw=2.5, alpha=0.3, label="Reference")
        for v in ("proposed", "bs"):
            p = np.asarray(L[v].state.pos_w)
            ax.plot(p[:, 0], p[:, 1], STYLES[v], label=NAMES[v])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        ax.set_title("Circle: horizontal path")
        self.save(fig, "fig9b_circle_xy.png")

    def circle_attitude(self):
        """Fig. 10: the circle's attitude and its target."""
        plt = self.plt
        L = self.logs["circle"]
        fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for v in ("proposed", "bs"):
            e = np.rad2deg(np.asarray(Q.to_euler(L[v].state.quat)))
            ed = np.rad2deg(np.asarray(Q.to_euler(L[v].ctrl["q_t"])))
            for i, lab in enumerate(["roll", "pitch", "yaw"]):
                ax[i].plot(np.asarray(L[v].t), e[:, i], STYLES[v], lw=0.8, label=NAMES[v])
                if v == "proposed":
                    ax[i].plot(np.asarray(L[v].t), ed[:, i], color="gray", lw=0.6, label="target $q_t$ (proposed)")
                ax[i].set_ylabel(f"{lab} (deg)")
                ax[i].grid(alpha=0.3)
        ax[0].legend(fontsize=8, ncol=3)
        ax[0].set_title("Circle: attitude and its target (Fig. 10)")
        ax[-1].set_xlabel("t (s)")
        self.save(fig, "fig10_circle_attitude.png")



def figures(logs, out_dir, plant_limits, cases):
    """Every figure; returns the file names. ``cases``: experiments.paper.CASES."""
    f = Figures(logs, out_dir, plant_limits)
    f.positions("case1", ["proposed", "no_do", "bs"], "fig2_case1_positions.png", "Case 1: positions (Fig. 2)")
    f.case1_inputs()
    f.case1_thrust()
    f.case2_path()
    f.positions("case2", ["proposed", "bs", "no_do"], "fig4b_case2_positions.png", "Case 2: positions")
    f.case2_attitude()
    f.case2_omegaz()
    f.positions(
        "circle", ["proposed", "bs"], "fig9_circle_positions.png", "Circle (experiment, Eq. 70): positions (Fig. 9)"
    )
    f.circle_xy()
    f.circle_attitude()
    for case in cases:                    # the proposed law against the baselines, one figure per case
        others = [c for c in cases[case]["controllers"] if c not in PAPER]
        f.positions(case, ["proposed"] + others, f"baselines_{case}_positions.png",
                    f"{case}: proposed vs baselines (default gains)")
    return f.files
