"""The paper's claims about its simulations as three-valued verdicts (docs/readings.md, The
simulations).

Each claim is a signed margin (> 0 when the claim holds) and a floor measured in the same run:

* a steady error's floor is its fluctuation over the last 5 s (``metrics.steady_abs_error_std``,
  the observers' chatter), or its change from dt to dt/2 where the run has both, whichever is
  larger;
* an RMSE's floor is its change from dt to dt/2 (0 without the rerun);
* a time read off the log has the log's time step as its floor (or its dt to dt/2 change);
* every floor is at least the quantity's change in a *round-off twin* where the run has one: the
  same flight at the same dt with the plant's mass moved by a few units in the last place
  (``TWIN_ULPS``). The closed loop amplifies round-off (the observers' sign and the fractional
  powers switch on it), so any difference of the last bit (another CPU's vector width, another
  XLA version, an algebraically equal rewrite) moves the numbers by about as much as the twin
  does; a margin inside that cannot be told from round-off.

A comparison of two quantities uses the sum of their floors: each may move by its own floor, so
their difference by the sum (with the larger of the two alone, a re-run on another CPU could turn
"not separable" into "fails": docs/readings.md, "Judging the claims"). ``verdict``: "holds"
(margin > floor), "fails" (margin < -floor) or "not separable" (|margin| <= floor: the run cannot
tell). A claim over several comparisons fails if any fails and holds only if all hold.

    python -m experiments.claims FILE    # judge a results.json's stored numbers again, in place
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ftcjax.cli import file_system_errors
from ftcjax.files import write_json

__all__ = ["VERDICTS", "PAPER", "TWIN_ULPS", "verdict", "combine", "claims", "judged", "rejudge", "same_conclusions",
           "table"]

VERDICTS = ("holds", "fails", "not separable")
PAPER = ("proposed", "no_do", "bs", "no_aux")
TWIN_ULPS = 4      # the round-off twin's mass is m (1 + TWIN_ULPS eps), eps of the run's precision


def verdict(margin: float, floor: float) -> str:
    """"holds" if margin > floor, "fails" if margin < -floor (or not finite), else "not separable"."""
    if not np.isfinite(margin):
        return "fails"
    if abs(margin) <= floor:
        return "not separable"
    return "holds" if margin > 0 else "fails"


def combine(verdicts) -> str:
    verdicts = list(verdicts)
    if "fails" in verdicts:
        return "fails"
    return "holds" if all(v == "holds" for v in verdicts) else "not separable"


class _Floors:
    """The floor of each quantity of one run, from its own spread and (if given) the other dt."""

    def __init__(self, r, other, t_log, twin=None):
        self.r, self.other, self.t_log, self.twin = r, other, t_log, twin

    def _change(self, case, c, get):
        ch = 0.0
        for o in (self.other, self.twin):
            if o is not None and c in o.get(case, {}):
                ch = max(ch, abs(float(get(self.r[case][c])) - float(get(o[case][c]))))
        return ch

    def steady(self, case, c, i):
        s = self.r[case][c]
        return max(float(s["steady_abs_error_std"][i]),
                   self._change(case, c, lambda v: v["steady_abs_error"][i]))

    def steady_norm(self, case, c):
        s = self.r[case][c]
        return max(float(np.linalg.norm(s["steady_abs_error_std"])),
                   self._change(case, c, lambda v: np.linalg.norm(v["steady_abs_error"])))

    def rmse(self, case, c, key):
        return self._change(case, c, lambda v: v[key])

    def time(self, case, c, key):
        return max(self.t_log, self._change(case, c, lambda v: v[key]))

    def basis(self):
        parts = ["steady errors: their fluctuation over the last 5 s"]
        if self.other is not None:
            parts.append("every quantity: its change from dt to the other dt")
        if self.twin is not None:
            parts.append(f"every quantity: its change in the round-off twin (mass x (1 + {TWIN_ULPS} eps))")
        if self.t_log:
            parts.append(f"times: the log step {self.t_log:g} s")
        return "; ".join(parts)


def _claim(margin, floor, **values):
    v = verdict(margin, floor)
    return dict(verdict=v, holds=v == "holds", margin=float(margin), floor=float(floor), **values)


def _all(parts, **values):
    v = combine(p["verdict"] for p in parts)
    return dict(verdict=v, holds=v == "holds", parts=parts, **values)


def claims(r, other=None, t_log: float = 0.0, twin=None) -> dict:
    """The paper's claims on run ``r`` ({case: {controller: metrics.summary + rmse_norm_after_10s}}),
    with floors from its own spread, from ``other`` (the same cases at the other dt) when given,
    from ``twin`` (the same cases and dt, round-off twin: module docstring) when given, and from
    the log's time step ``t_log`` (s). Only the paper's variants are judged."""
    r = {case: {k: v for k, v in res.items() if k in PAPER} for case, res in r.items()}
    F = _Floors(r, other, t_log, twin)
    c1, c2 = r["case1"], r["case2"]
    out = {}
    for c in ("proposed", "bs"):
        z = float(c1[c]["steady_abs_error"][2])
        out[f"case1_{c}_steady_z_below_1cm"] = _claim(0.01 - z, F.steady("case1", c, 2), value_m=z)
    p, b = c1["proposed"]["steady_abs_error"][:2], c1["bs"]["steady_abs_error"][:2]
    out["case1_proposed_steady_xy_below_bs"] = _all(
        [_claim(b[i] - p[i], F.steady("case1", "proposed", i) + F.steady("case1", "bs", i),
                axis="xy"[i], proposed_m=float(p[i]), bs_m=float(b[i])) for i in range(2)],
        proposed_m=[float(x) for x in p], bs_m=[float(x) for x in b])
    norms = {k: float(np.linalg.norm(v["steady_abs_error"])) for k, v in c1.items()}
    rest = max((k for k in norms if k != "no_do"), key=norms.get)
    out["case1_no_do_worst_under_wind"] = _claim(
        norms["no_do"] - norms[rest], F.steady_norm("case1", "no_do") + F.steady_norm("case1", rest),
        worst=max(norms, key=norms.get), steady_norm_m=norms)
    dp, dn = float(c1["proposed"]["desaturation_time"]), float(c1["no_aux"]["desaturation_time"])
    out["case1_no_aux_saturates_ut_longer"] = _claim(
        dn - dp, F.time("case1", "proposed", "desaturation_time") + F.time("case1", "no_aux", "desaturation_time"),
        proposed_s=dp, no_aux_s=dn)
    for key in ("rmse_norm", "rmse_norm_after_10s"):
        v = {k: float(c2[k][key]) for k in ("proposed", "bs", "no_do")}
        fl = {k: F.rmse("case2", k, key) for k in v}
        out[f"case2_{key}_proposed_lt_bs_lt_no_do"] = _all(
            [_claim(v["bs"] - v["proposed"], fl["bs"] + fl["proposed"], pair="proposed < bs"),
             _claim(v["no_do"] - v["bs"], fl["no_do"] + fl["bs"], pair="bs < no_do")], values_m=v)
    allres = [s for case in r.values() for s in case.values()]
    for name, ok in (("no_variant_diverges", not any(s["diverged"] for s in allres)),
                     ("no_nan_anywhere", all(s["finite"] for s in allres))):
        out[name] = dict(verdict="holds" if ok else "fails", holds=ok)
    for c in out.values():
        if "floor" in c or "parts" in c:
            c["floor_basis"] = F.basis()
    return out


def judged(runs, half=None, t_log: float = 0.0, twins=(None, None)):
    """(the claims at dt, the claims at dt/2 or None): ``runs`` and ``half`` the cases at dt and
    dt/2, each judged with the other and with its own round-off twin (``twins``) in its floors."""
    if half is None:
        return claims(runs, t_log=t_log, twin=twins[0]), None
    return (claims(runs, other=half, t_log=t_log, twin=twins[0]),
            claims(half, other=runs, t_log=t_log, twin=twins[1]))


def same_conclusions(at_dt: dict, at_half: dict) -> bool:
    """Whether every claim has the same verdict at dt and at dt/2."""
    return all(at_half[k]["verdict"] == at_dt[k]["verdict"] for k in at_half)


def rejudge(results: dict) -> dict:
    """``results`` (an ``experiments.paper`` results.json) with its claims judged again from its
    stored numbers: the verdicts under this module's rules of a run made under earlier ones."""
    cases = ("case1", "case2", "circle")
    runs = {k: results[k] for k in cases}
    dc = results.get("dt_check")
    half = None if dc is None else {**{k: dc[k] for k in ("case1", "case2")}, "circle": results["circle"]}
    rc = results.get("roundoff_check")
    twins = (None if rc is None else {k: rc[k] for k in cases if k in rc},
             None if dc is None or "roundoff_check" not in dc else
             {k: dc["roundoff_check"][k] for k in cases if k in dc["roundoff_check"]})
    at_dt, at_half = judged(runs, half, results["settings"]["dt"] * results["settings"]["log_every"], twins)
    out = dict(results, claims=at_dt)
    if at_half is not None:
        out["dt_check"] = dict(dc, claims=at_half, same_conclusions=same_conclusions(at_dt, at_half))
    return out


# --- the README's table ---------------------------------------------------------------------

def _m(x):
    return f"{x:.2e}" if abs(x) < 1e-2 else f"{x:.3f}"


def _measured(name, c):
    if name.startswith("case1_") and name.endswith("_steady_z_below_1cm"):
        return f"{_m(c['value_m'])} m", _m(c["floor"]) + " m"
    if name == "case1_proposed_steady_xy_below_bs":
        p, b = c["proposed_m"], c["bs_m"]
        fl = max(q["floor"] for q in c["parts"])
        return f"{_m(p[0])} / {_m(p[1])} m vs {_m(b[0])} / {_m(b[1])} m", _m(fl) + " m"
    if name == "case1_no_do_worst_under_wind":
        n = c["steady_norm_m"]
        others = max(v for k, v in n.items() if k != "no_do")
        return f"steady error norm {_m(n['no_do'])} m vs at most {_m(others)} m for the others", _m(c["floor"]) + " m"
    if name == "case1_no_aux_saturates_ut_longer":
        return f"{c['no_aux_s']:.3f} s vs {c['proposed_s']:.3f} s (proposed)", f"{c['floor']:.3f} s"
    if name.startswith("case2_"):
        v = c["values_m"]
        fl = max(q["floor"] for q in c["parts"])
        return f"{v['proposed']:.4f} < {v['bs']:.4f} < {v['no_do']:.4f} m", _m(fl) + " m"
    return "", ""


LABELS = {
    "case1_proposed_steady_z_below_1cm": "Case 1 proposed steady z error < 1 cm",
    "case1_bs_steady_z_below_1cm": "Case 1 BS steady z error < 1 cm",
    "case1_proposed_steady_xy_below_bs": "Case 1 proposed steady x/y error below BS",
    "case1_no_do_worst_under_wind": "Case 1 Without DO worst under wind",
    "case1_no_aux_saturates_ut_longer": "Case 1 Without AU keeps u_t saturated longer",
    "case2_rmse_norm_proposed_lt_bs_lt_no_do": "Case 2 RMSE proposed < BS < Without DO",
    "case2_rmse_norm_after_10s_proposed_lt_bs_lt_no_do": "Case 2 RMSE after 10 s proposed < BS < Without DO",
    "no_variant_diverges": "no variant diverges",
    "no_nan_anywhere": "no NaN anywhere",
}


def table(results: dict) -> str:
    """The README's claims table from a results.json: measured values and floor at dt, the
    verdict at dt and (where the run has it) at dt/2."""
    dt = results["settings"]["dt"]
    half = results.get("dt_check", {}).get("claims")
    head = f"| claim (paper) | measured (dt {dt * 1e3:g} ms) | floor | verdict | verdict at dt/2 |"
    rows = [head, "|---|---|---|---|---|"]
    for name, c in results["claims"].items():
        meas, floor = _measured(name, c)
        rows.append(f"| {LABELS.get(name, name)} | {meas} | {floor} | {c['verdict']} | "
                    f"{half[name]['verdict'] if half else '-'} |")
    return "\n".join(rows)


BASELINE_ROWS = ("proposed", "bs", "no_do", "no_aux", "apm", "px4", "se3")


def baselines_table(results: dict) -> str:
    """The default-gains table of docs/guide/baselines.md from a results.json: RMSE of ||P - P_d|| per case and
    Case 1's steady error norm, for every controller the run flew."""
    def cell(case, c, f):
        s = results.get(case, {}).get(c)
        return "-" if s is None else f(s)
    rows = ["| controller | Case 1 RMSE (m) | Case 1 steady error norm (m) | Case 2 RMSE (m) | circle RMSE (m) |",
            "|---|---|---|---|---|"]
    for c in BASELINE_ROWS:
        if not any(c in results.get(case, {}) for case in ("case1", "case2", "circle")):
            continue
        rmse = {case: cell(case, c, lambda s: f"{s['rmse_norm']:.3f}") for case in ("case1", "case2", "circle")}
        steady = cell("case1", c, lambda s: f"{np.linalg.norm(s['steady_abs_error']):.4f}")
        rows.append(f"| {c} | {rmse['case1']} | {steady} | {rmse['case2']} | {rmse['circle']} |")
    return "\n".join(rows)


@file_system_errors("experiments.claims")
def main(argv=None):
    ap = argparse.ArgumentParser(description="Judge an experiments.paper results.json's claims again from its "
                                 "stored numbers (rewritten in place) and print the README's table.")
    ap.add_argument("file", help="results.json of python -m experiments.paper")
    args = ap.parse_args(argv)
    try:
        with open(args.file) as f:
            res = json.load(f)
        if not all(k in res for k in ("case1", "case2", "circle", "settings")):
            ap.error(f"{args.file} is not a results.json of experiments.paper (no case1/case2/circle/settings)")
    except (OSError, json.JSONDecodeError) as e:
        ap.error(f"cannot read {args.file}: {e}")
    res = rejudge(res)
    write_json(args.file, res)
    print(table(res))


if __name__ == "__main__":
    main()
