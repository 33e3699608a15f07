"""Command-line plumbing shared by every command (``experiments.*`` and ``tuning.tune``,
``tuning.gradcheck``), below both: precision and devices, output folders
(probes, one-writer locks, refusing another run's folder), gains files, simulation settings and
scenario names, plugins, signals, one-line file-system errors, progress, and the writers of
``ftcjax.files`` and the run control of ``ftcjax.runs`` (folder locks, signals, exit) re-exported.

Order: a command must choose its XLA host device count (``devices.use_all_cores``, through
``setup_precision``) and its precision before jax starts a backend or makes an array. Importing
jax or ``ftcjax`` starts neither, so every import is at module level; what must come first is
the call to ``setup_precision``, before the command computes anything."""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

import ftcjax
from ftcjax.compile_cache import ENV_OFF
from ftcjax.devices import use_all_cores
from ftcjax.simulate import validate_config

from .files import atomic_path, save_figure, save_npz, write_json, write_text  # noqa: F401  (the commands' writers)
from .runs import (  # noqa: F401  (the commands' run control)
    Terminated,
    exit_now,
    handle_sigterm,
    hold_folder,
    raise_if_interrupted,
    refuse_other_run,
)

PRECISIONS = ("float32", "float64")


def command_parser(doc: str, epilog: bool = True, **kw) -> argparse.ArgumentParser:
    """A command's parser from its module docstring: the first paragraph is the description and,
    with ``epilog``, the rest is shown after the flags, as written (every command's preamble)."""
    head, _, rest = (doc or "").strip().partition("\n\n")
    return argparse.ArgumentParser(description=head, epilog=(rest or None) if epilog else None,
                                   formatter_class=argparse.RawDescriptionHelpFormatter, **kw)


class _Precision(argparse.Action):
    """--precision P, and its aliases --float32 / --float64: sets ``precision`` and the booleans
    ``float32`` and ``float64`` that the commands read."""

    def __call__(self, parser, namespace, value, option_string=None):
        v = self.const if self.const is not None else value
        namespace.precision, namespace.float32, namespace.float64 = v, v == "float32", v == "float64"


def add_precision_arg(p: argparse.ArgumentParser, default: str = "float64"):
    """The one precision convention of every command: ``--precision {float32,float64}``, with
    ``--float32`` and ``--float64`` as aliases. The default is float64 wherever float32 can change
    a conclusion (the sliding-mode observers and the stiff anti-windup states are sensitive to
    precision, docs/readings.md); the throughput benchmarks default to float32."""
    p.add_argument("--precision", choices=PRECISIONS, action=_Precision,
                   help=f"floating-point precision (default {default})")
    p.add_argument("--float32", nargs=0, action=_Precision, const="float32", help="alias of --precision float32")
    p.add_argument("--float64", nargs=0, action=_Precision, const="float64", help="alias of --precision float64")
    p.set_defaults(precision=default, float32=default == "float32", float64=default == "float64")
    add_cache_arg(p)
    return p


def add_cache_arg(p: argparse.ArgumentParser):
    """--no-compile-cache: compile everything anew and keep nothing (``ftcjax.compile_cache``;
    the same as FTCJAX_NO_CACHE=1)."""
    p.add_argument("--no-compile-cache", action="store_true", default=False,
                   help="do not keep or load compiled programs (default: kept in $FTCJAX_CACHE_DIR, else "
                        "~/.cache/ftcjax/jax; clear with python -m ftcjax.compile_cache --clear)")
    return p


def apply_cache_arg(args):
    """Honour --no-compile-cache before ``use_all_cores`` opens the cache."""
    if getattr(args, "no_compile_cache", False):
        os.environ[ENV_OFF] = "1"


def add_common_args(p: argparse.ArgumentParser, default_out: str):
    add_plugin_arg(p)
    p.add_argument("--out", default=default_out, help=f"output folder (default {default_out})")
    add_precision_arg(p, "float64")
    p.add_argument("--gains", default=None,
                   help="JSON file of gains (to_json format, e.g. tuning.tune's tuned_gains.json); "
                        "with several controllers, NAME=FILE[,NAME=FILE...]; a plain FILE applies to every "
                        "controller whose gains class it holds, and must fit at least one")
    return p


class _ImportPlugin(argparse.Action):
    """--plugin MODULE: import it now (during parsing), so the controllers it registers exist
    before any name is checked; the names are kept in the namespace (a list)."""

    def __call__(self, parser, namespace, value, option_string=None):
        import_plugins(parser, [value])
        setattr(namespace, self.dest, list(getattr(namespace, self.dest) or []) + [value])


def import_plugins(p: argparse.ArgumentParser, modules):
    """Import each module (dotted name, from the current folder too), refusing one that fails in
    one line."""
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
    for m in modules or ():
        try:
            importlib.import_module(m)
        except Exception as e:  # noqa: BLE001  (the user's module: report whatever it raised)
            p.error(f"--plugin {m}: could not import it ({type(e).__name__}: {e})")


def add_plugin_arg(p: argparse.ArgumentParser):
    p.add_argument("--plugin", action=_ImportPlugin, default=[], metavar="MODULE",
                   help="import this module first (repeatable), e.g. one that registers your controllers "
                        "with ftcjax.register_controller (examples.pd_controller)")
    return p


def add_sim_args(p: argparse.ArgumentParser, duration=20.0, dt=1e-3, log_every=100):
    """--duration, --dt, --log-every with these defaults (``sim_config`` checks them)."""
    p.add_argument("--duration", type=float, default=duration, help=f"simulated seconds (default {duration:g})")
    p.add_argument("--dt", type=float, default=dt, help=f"step, s (default {dt:g})")
    p.add_argument("--log-every", type=int, default=log_every, help=f"log decimation (default {log_every})")
    return p


def micro_batch_arg(text: str):
    """``--micro-batch``: ``auto`` or an int >= 0 (argparse type)."""
    if text == "auto":
        return text
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be 'auto' or an int >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be 'auto' or an int >= 0, got {v}")
    return v


def add_micro_batch_arg(p: argparse.ArgumentParser):
    p.add_argument("--micro-batch", type=micro_batch_arg, default="auto",
                   help="samples simulated as one vectorised group (ftcjax.rollout_batch): 'auto' (default: "
                        "the largest of 512, 256, 128, 64 that pads a chunk by at most 1/8 on a CPU, one vmap "
                        "on a GPU), or an int (0 = one vmap); the size used is in the output JSON")


def sim_config(p: argparse.ArgumentParser, args, **kw):
    """``SimConfig`` from --duration/--dt/--log-every (and ``kw``), its ValueError turned into one
    usage line naming the flag (exit 2)."""
    try:
        return validate_config(ftcjax.SimConfig(dt=args.dt, duration=args.duration, log_every=args.log_every, **kw))
    except ValueError as e:
        msg = str(e)
        for field, flag in (("duration", "--duration"), ("dt", "--dt"), ("log_every", "--log-every")):
            msg = msg.replace(f"SimConfig.{field}", flag)
        p.error(msg)


def scenario_help():
    return ("base scenario: case1, case2, circle, slalom (built in), or FILE.json with "
            '{"times": [...], "points": [[x, y, z], ...]} (a minimum-snap waypoint trajectory flown on '
            "the case2 plant and disturbances)")


def scenario_from_arg(p: argparse.ArgumentParser, name: str, dtype, flag: str = "--scenario"):
    """The scenario a --scenario value names (``Scenario.from_spec``: a built-in name or a
    waypoint JSON file); a bad value ends the command in one line naming the flag."""
    try:
        return ftcjax.Scenario.from_spec(name, dtype)
    except ValueError as e:
        p.error(f"{flag} {e}" if name.endswith(".json") else f"{flag}: {e}")


def setup_precision(args):
    """Use one XLA device per CPU core (unless XLA_FLAGS sets a count or an accelerator is
    chosen; ``ftcjax.devices.use_all_cores``), lift the CPU collective timeouts, keep compiled
    programs between runs unless --no-compile-cache (``ftcjax.compile_cache``), and enable
    float64 unless --float32; must run before jax computes anything."""
    apply_cache_arg(args)
    use_all_cores()
    jax.config.update("jax_enable_x64", not args.float32)
    return jnp.float32 if args.float32 else jnp.float64


def prepare_out(p: argparse.ArgumentParser, out: str, files=()):
    """Create the output folder and check, before any computation, that it and the named files
    in it can be written (an existing folder where a file will go is refused)."""
    if os.path.exists(out) and not os.path.isdir(out):
        p.error(f"--out {out}: exists and is not a folder")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".write_test_{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        p.error(f"--out {out}: not writable ({e.strerror or e})")
    for f in files:
        path = os.path.join(out, f)
        if os.path.isdir(path):
            p.error(f"--out {out}: {f} is a folder, so the results could not be written there")


# What each command's settings.json says it is (its "kind"), for refusing a folder by what it holds.
KINDS = {"tuning.tune": "a tuning run (tuning.tune)", "experiments.compare": "a comparison (experiments.compare)",
         "experiments.monte_carlo": "a Monte Carlo sweep (experiments.monte_carlo)"}


def describe_kind(kind) -> str:
    return KINDS.get(kind, f"the results of {kind}" if kind else "another command's results")


def resumed_args(p: argparse.ArgumentParser, args, argv, kind: str):
    """``args`` updated with the settings saved in ``args.resume``/settings.json by a run of the
    command ``kind``: the one ``--resume DIR`` of the sweep and the comparison. Refused in one line
    (exit 2), never a traceback: another flag given with it, a missing folder or file, a damaged
    file, a folder holding another command's results (named, ``describe_kind``) or settings this
    version does not know (a folder with chunks/ and no kind is a sweep's, from before settings.json
    recorded its kind). The saved ``--plugin`` modules are imported again."""
    folder = args.resume
    given = [a for a in (argv if argv is not None else sys.argv[1:]) if a.startswith("--") and a != "--resume"]
    if given:
        p.error(f"--resume takes the saved settings; remove {', '.join(given)}")
    if not os.path.isdir(folder):
        p.error(f"--resume {folder}: " + (f"is a file, not the folder of {describe_kind(kind)}"
                                          if os.path.exists(folder) else "no such folder"))
    path = os.path.join(folder, "settings.json")
    if not os.path.isfile(path):
        p.error(f"--resume {folder}: no settings.json there, so it holds no run of {kind}")
    try:
        with open(path) as fh:
            saved = json.load(fh)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        p.error(f"--resume {path} is damaged (not valid JSON: {e}); start afresh with --overwrite")
    found = saved.get("kind") if isinstance(saved, dict) else None
    if found is None and os.path.isdir(os.path.join(folder, "chunks")):
        found = "experiments.monte_carlo"
    if found != kind or not isinstance(saved.get("settings"), dict):
        p.error(f"--resume {folder}: holds {describe_kind(found)}, not {describe_kind(kind)}")
    unknown = sorted(set(saved["settings"]) - set(vars(args)))
    if unknown:
        p.error(f"--resume {folder}: settings of another version (unknown {', '.join(unknown)}); start afresh")
    args = argparse.Namespace(**{**vars(args), **saved["settings"]})
    import_plugins(p, args.plugin)
    return args


def resolve_gains(p: argparse.ArgumentParser, spec: str | None, controllers, dtype):
    """{controller: gains} for the --gains argument, every file read and checked now.

    None: each controller's defaults. FILE: the file's gains for every listed controller whose
    gains class it holds (defaults for the others); a file that fits none of them is refused.
    NAME=FILE,...: NAME must be a listed controller and FILE must hold its gains class."""
    out = {c: ftcjax.get_controller(c).default_gains(dtype) for c in controllers}
    if not spec:
        return out

    def load(path, cls):
        try:
            return cls.from_json(path, dtype)
        except FileNotFoundError:
            p.error(f"--gains {path}: no such file")
        except (OSError, ValueError, TypeError) as e:
            p.error(f"--gains {path}: {e}")

    if "=" in spec:
        items = [it for it in spec.split(",") if it]
        if not all("=" in it for it in items):
            p.error(f"--gains {spec}: give either one FILE or NAME=FILE,NAME=FILE,...")
        files = dict(it.split("=", 1) for it in items)
        bad = [k for k in files if k not in controllers]
        if bad:
            p.error(f"--gains: {bad} not among the controllers run here ({', '.join(controllers)})")
        for c, path in files.items():
            out[c] = load(path, ftcjax.get_controller(c).gains_cls)
        return out
    try:
        with open(spec) as fh:
            d = json.load(fh)
    except FileNotFoundError:
        p.error(f"--gains {spec}: no such file")
    except (OSError, json.JSONDecodeError) as e:
        p.error(f"--gains {spec}: {e}")
    kind = d.get("controller_gains") if isinstance(d, dict) else None
    fits = [c for c in controllers if ftcjax.get_controller(c).gains_cls.__name__ == (kind or "Gains")]
    if not fits:
        p.error(f"--gains {spec} holds {kind or 'Gains'} gains, which fit none of the controllers run here "
                f"({', '.join(controllers)}); use NAME=FILE")
    for c in fits:
        out[c] = load(spec, ftcjax.get_controller(c).gains_cls)
    return out


def file_system_errors(prog: str):
    """Decorator for a command's main: an OSError (a full disk, a folder removed under it, a
    permission) ends the command with one line naming the path and the cause, exit status 1,
    no traceback; so does a log that would not fit in memory (``ftcjax.memory``)."""

    def wrap(main):
        @functools.wraps(main)
        def run(*a, **kw):
            try:
                return main(*a, **kw)
            except OSError as e:
                where = e.filename or "a file"
                raise SystemExit(f"{prog}: error: {where}: {e.strerror or e}") from None
            except MemoryError as e:
                if type(e).__name__ != "LogMemoryError":
                    raise
                raise SystemExit(f"{prog}: error: {e}") from None
        return run
    return wrap


class Progress:
    """A one-line progress display on stderr: count, elapsed, ETA."""

    def __init__(self, total: int, label: str = ""):
        self.total, self.label, self.n, self.t0 = total, label, 0, time.time()

    def update(self, k: int = 1, note: str = ""):
        raise_if_interrupted()                 # a Ctrl-C that landed where Python dropped it
        self.n += k
        el = time.time() - self.t0
        eta = el / self.n * (self.total - self.n) if self.n else float("nan")
        sys.stderr.write(f"\r{self.label} {self.n}/{self.total}  elapsed {el:6.1f}s  ETA {eta:6.1f}s  {note[:60]:<60}")
        sys.stderr.flush()
        if self.n >= self.total:
            sys.stderr.write("\n")
