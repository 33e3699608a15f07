"""Back a tuned gain set off toward its start until no held-out flight of any family crashes.

    python -m experiments.backoff --set px4=px4:docs/tuned/raw/px4.json --out docs/tuned

A tuned set can crash rare flights that neither its training batch nor its validation held: the
tuner's chosen px4 iterate crashes 8 of 4,096 held-out Case 1 flights, the Case-2-only apm set 13 of
1,024 circle flights. This command walks the line from the start (the controller's defaults, or
``--start FILE``) to the tuned gains in the tuner's parameters theta (``tuning.Parametrization``:
the log of every positive gain, the logit of alpha1), gains(a) = gains(theta_start + a (theta_tuned
- theta_start)), from a = 1 (the tuned set) down the ``--alphas`` grid. At each a it flies every
family of ``experiments.crash_check`` (``--families``) on the validation sampler (seed 1 by default:
training draws seed 0, the crash check scores seeds 2 and 3) and keeps the first a, the largest, at
which no flight of any family crashes. For a controller with a stability constraint, ``--bounds``
names the bound set whose margins (Eq. 17/52/62, unsaturated state) must stay > 0 at that a too.

Writes DIR/LABEL.json (the backed-off gains, ``to_json``) and DIR/LABEL_backoff.json: the start and
tuned gains, every a flown with its crashes (which samples) and mean RMSE per family, the chosen a
and the command. Exit status 1, one line, when even a = 0 (the start) crashes a flight. The exact
controller, dt 1 ms, float64 unless ``--precision float32``.
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

import ftcjax
from experiments.crash_check import FAMILIES, fly, parse_sets
from ftcjax.cli import add_precision_arg, command_parser, file_system_errors, prepare_out, setup_precision, write_json
from ftcjax.stability import BOUND_SETS, margin_on
from tuning.parametrize import Parametrization

ALPHAS = tuple(round(1.0 - 0.1 * i, 1) for i in range(11))          # 1.0, 0.9, ..., 0.0


def blend(spec, start, tuned, alpha):
    """The gains at ``alpha`` on the line from ``start`` (0) to ``tuned`` (1) in the tuner's theta
    over ``spec.tunable``; the other fields are ``tuned``'s."""
    par = Parametrization(tuned, tuple(spec.tunable))
    th0, th1 = par.to_theta(start), par.to_theta(tuned)
    return par.to_gains(th0 + jnp.asarray(alpha, th1.dtype) * (th1 - th0))


def back_off(ctrl, start, tuned, families, n_first, n_other, seed=1, dt=1e-3, dtype=jnp.float64, alphas=ALPHAS,
             bounds=None, progress=True):
    """The walk (module docstring): (chosen alpha or None, its gains or None, the rows flown)."""
    spec = ftcjax.get_controller(ctrl)
    rows, t0 = [], time.perf_counter()
    for a in alphas:
        g = tuned if a == 1.0 else blend(spec, start, tuned, a)
        m = None if spec.constraint is None or bounds is None else margin_on(g, bounds)
        row = dict(alpha=a, margin=m)
        if m is not None and not m > 0:
            row.update(certified=False)
            rows.append(row)
            continue
        row["families"] = fly(ctrl, g, families, n_first, n_other, seed, dt, dtype)
        row["crashed"] = sum(v["crashed"] for v in row["families"].values())
        rows.append(row)
        if progress:
            fams = ", ".join(f"{f} {v['crashed']}/{v['n']}" for f, v in row["families"].items())
            sys.stderr.write(f"  alpha {a:.2f}: crashed {fams}  [{time.perf_counter() - t0:.0f} s]\n")
        if row["crashed"] == 0:
            return a, g, rows
    return None, None, rows


def _parse_alphas(text):
    vals = [float(x) for x in text.split(",")]
    ordered = vals == sorted(set(vals), reverse=True)
    if not vals or not ordered or any(not 0.0 <= v <= 1.0 for v in vals):
        raise ValueError(f"must be distinct numbers in [0, 1], largest first, got {text!r}")
    return tuple(vals)


def _args(argv):
    p = command_parser(__doc__)
    p.add_argument("--set", required=True, metavar="LABEL=CONTROLLER:FILE", help="the tuned gain set")
    p.add_argument("--start", default=None, metavar="FILE", help="the line's other end (default: the defaults)")
    p.add_argument("--out", default="results/backoff", help="output folder (default results/backoff)")
    p.add_argument("--families", default=",".join(f[0] for f in FAMILIES),
                   help="the families flown at each alpha (default all of experiments.crash_check's)")
    p.add_argument("--samples-case2", type=int, default=1024, help="Case 2 flights at each alpha (default 1024)")
    p.add_argument("--samples", type=int, default=1024, help="flights of each other family (default 1024)")
    p.add_argument("--seed", type=int, default=1, help="sampler seed (default 1, the tuner's validation)")
    p.add_argument("--alphas", default=",".join(str(a) for a in ALPHAS), help="the grid, largest first")
    p.add_argument("--dt", type=float, default=1e-3, help="step, s (default 1e-3)")
    p.add_argument("--duration", type=float, default=None, help="seconds for every family (default each family's own)")
    p.add_argument("--bounds", default=None, choices=BOUND_SETS,
                   help="the bound set whose margins must stay > 0 (needed for a controller with a constraint)")
    add_precision_arg(p, "float64")
    args = p.parse_args(argv)
    try:
        (args.label, args.controller, args.path), *rest = parse_sets(args.set)
        if rest:
            raise ValueError("give one set")
    except ValueError as e:
        p.error(f"--set: {e}")
    if args.controller not in ftcjax.CONTROLLERS:
        p.error(f"--set: controller {args.controller!r} is not one of {sorted(ftcjax.CONTROLLERS)}")
    for name, path in (("--set", args.path), ("--start", args.start)):
        if path is not None and not os.path.isfile(path):
            p.error(f"{name}: {path}: no such file")
    known = {f[0]: f for f in FAMILIES}
    names = [f for f in args.families.split(",") if f]
    bad = [f for f in names if f not in known]
    if bad or not names:
        p.error(f"--families: {bad or 'none given'}; valid: {','.join(known)}")
    args.family_specs = tuple(known[f] if args.duration is None else (*known[f][:3], args.duration) for f in names)
    try:
        args.alpha_grid = _parse_alphas(args.alphas)
    except ValueError as e:
        p.error(f"--alphas: {e}")
    if args.samples < 1 or args.samples_case2 < 1 or args.seed < 0 or not 0 < args.dt <= 0.01:
        p.error("--samples and --samples-case2 must be >= 1, --seed >= 0, --dt in (0, 0.01] s")
    if args.duration is not None and not 0 < args.duration <= 3600:
        p.error(f"--duration must be in (0, 3600] s, got {args.duration}")
    if ftcjax.get_controller(args.controller).constraint is not None and args.bounds is None:
        p.error(f"--bounds: controller {args.controller!r} has a stability constraint; name the bound set "
                f"its margins must hold on ({', '.join(BOUND_SETS)})")
    prepare_out(p, args.out, files=(f"{args.label}.json", f"{args.label}_backoff.json"))
    return p, args


@file_system_errors("experiments.backoff")
def main(argv=None):
    p, args = _args(argv)
    dtype = setup_precision(args)
    spec = ftcjax.get_controller(args.controller)
    try:
        tuned = spec.gains_cls.from_json(args.path, dtype)
        start = spec.gains_cls.from_json(args.start, dtype) if args.start else spec.default_gains(dtype)
    except ValueError as e:
        p.error(str(e))
    first = args.family_specs[0][0] == "case2"
    n_first = args.samples_case2 if first else args.samples
    sys.stderr.write(f"{args.label} ({args.controller}): {len(args.alpha_grid)} alphas x "
                     f"{len(args.family_specs)} families, seed {args.seed}, dt {args.dt:g} s, {np.dtype(dtype).name}\n")
    alpha, gains, rows = back_off(args.controller, start, tuned, args.family_specs, n_first, args.samples,
                                  args.seed, args.dt, dtype, args.alpha_grid, args.bounds)
    report = dict(label=args.label, controller=args.controller, tuned_file=args.path, start_file=args.start,
                  seed=args.seed, dt=args.dt, precision=np.dtype(dtype).name, bounds=args.bounds,
                  families=[dict(name=f, base=s, ranges=r, duration=d, n=n_first if i == 0 else args.samples)
                            for i, (f, s, r, d) in enumerate(args.family_specs)],
                  alpha=alpha, rows=rows, tuned=tuned.to_dict(), start=start.to_dict(),
                  command="python -m experiments.backoff " + " ".join(sys.argv[1:] if argv is None else argv))
    write_json(os.path.join(args.out, f"{args.label}_backoff.json"), report)
    if alpha is None:
        sys.stderr.write(f"experiments.backoff: even the start (alpha 0) crashes "
                         f"{rows[-1].get('crashed', '?')} flights; nothing written but the report\n")
        return 1
    gains.to_json(os.path.join(args.out, f"{args.label}.json"))
    print(json.dumps(dict(label=args.label, alpha=alpha, crashed_at_1=rows[0].get("crashed"))))
    print(f"wrote {args.out}/{args.label}.json and {args.label}_backoff.json (alpha {alpha:g})")
    return 0


if __name__ == "__main__":
    from ftcjax.cli import exit_now
    exit_now(main())
