"""Shared command-line plumbing for the experiment scripts (precision, output folder, gains)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def add_common_args(p: argparse.ArgumentParser, default_out: str):
    p.add_argument("--out", default=default_out, help=f"output folder (default {default_out})")
    p.add_argument("--float32", action="store_true",
                   help="run in float32 (default float64: the sliding-mode observers and the stiff "
                        "anti-windup states are sensitive to precision, equations.md H16)")
    p.add_argument("--gains", default=None,
                   help="JSON file of tuned gains (to_json format, e.g. tuning.tune's tuned_gains.json); "
                        "with several controllers, NAME=FILE[,NAME=FILE...]; a plain FILE applies to every "
                        "controller whose gains class it holds")
    return p


def setup_precision(args):
    """Use one XLA device per CPU core (unless XLA_FLAGS sets a count or an accelerator is
    chosen; ``ftcjax.devices.use_all_cores``), lift the CPU collective timeouts, and enable
    float64 unless --float32; must run before jax computes anything."""
    from ftcjax.devices import use_all_cores
    use_all_cores()
    import jax
    jax.config.update("jax_enable_x64", not args.float32)
    import jax.numpy as jnp
    return jnp.float32 if args.float32 else jnp.float64


def load_gains(ftcjax, controller, spec, dtype):
    """Gains for ``controller`` from the --gains argument ``spec`` (None, FILE or NAME=FILE,...):
    the file's gains when it names this controller (or holds its gains class), else the
    controller's defaults (the paper's Section V gains for the paper's variants)."""
    spec = ftcjax.get_controller(controller)
    cls = spec.gains_cls
    default = spec.default_gains(dtype)
    if not spec:
        return default
    if "=" in spec:
        files = dict(item.split("=", 1) for item in spec.split(",") if item)
        bad = [k for k in files if k not in ftcjax.CONTROLLERS]
        if bad:
            raise SystemExit(f"--gains: unknown controller(s) {bad}; valid: {', '.join(sorted(ftcjax.CONTROLLERS))}")
        return cls.from_json(files[controller], dtype) if controller in files else default
    with open(spec) as fh:
        kind = json.load(fh).get("controller_gains", "Gains")
    return cls.from_json(spec, dtype) if kind == cls.__name__ else default


def write_json(path, obj):
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as fh:
        json.dump(obj, fh, indent=2, sort_keys=False)


class Progress:
    """A one-line progress display on stderr: count, elapsed, ETA."""

    def __init__(self, total: int, label: str = ""):
        self.total, self.label, self.n, self.t0 = total, label, 0, time.time()

    def update(self, k: int = 1, note: str = ""):
        self.n += k
        el = time.time() - self.t0
        eta = el / self.n * (self.total - self.n) if self.n else float("nan")
        sys.stderr.write(f"\r{self.label} {self.n}/{self.total}  elapsed {el:6.1f}s  ETA {eta:6.1f}s  {note[:60]:<60}")
        sys.stderr.flush()
        if self.n >= self.total:
            sys.stderr.write("\n")
