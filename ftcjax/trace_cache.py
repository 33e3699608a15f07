"""Traced programs kept between runs: a jitted function's StableHLO, exported once and reloaded.

The persistent compilation cache (``ftcjax.compile_cache``) keeps what XLA compiled, but JAX still
traces the Python function first, in every process: for a tuner step's gradient that is ~10-20 s
of a warm start, before the cache is even asked. ``program(fun, static_argnums=...)`` is
``jax.jit(fun, static_argnums=...)`` that, while the compilation cache is on, keeps the traced
program too: on the first call with given static arguments and argument shapes it traces ``fun``
once with ``jax.export``, writes the serialized program to ``<compile cache>/traced/`` and runs
*that* program; a later process with the same key loads it (milliseconds) and runs it, without
tracing. Cold or warm, a process runs the same program, so the results are bitwise the same.

The key covers everything the trace can depend on:

* the function's name, JAX's and jaxlib's versions, the JAX settings that change a trace
  (x64, PRNG implementation, dtype promotion, matmul precision), the platform, device count and
  device kinds;
* the source of every *trusted* package (``ftcjax`` and, once imported, ``tuning``;
  ``trust(package)`` adds your own): one byte changed in any of their ``.py`` files is a new key;
* the static arguments and the pytree structure of the others, pickled: functions and classes
  are pickled by reference, and each referenced module must belong to a trusted package, the
  standard library, or JAX, jaxlib, NumPy, optax or ml_dtypes (their versions are in the key);
* every argument leaf's shape, dtype, weak type, sharding and commitment.

Anything else makes the call *uncacheable*, and it runs as plain ``jax.jit`` (the compilation
cache still applies): a static argument holding a closure or a lambda, a class or function from
a module outside the trusted packages (a controller of your own, unless you ``trust`` its
package), traced arguments (a call inside another ``jit`` or ``grad``), several processes
(``jax.distributed``). So a user's code never runs a program traced from other source. A damaged
entry is reported in one line and traced afresh; an unwritable folder costs one line and the run
goes on. Off with the compilation cache (``FTCJAX_NO_CACHE=1``, ``--no-compile-cache``), or alone
with ``FTCJAX_NO_TRACE_CACHE=1``; ``python -m ftcjax.compile_cache --clear`` removes both.

``Program.warm(*args)`` compiles a program in the background for the arguments a later call will
pass (``ftcjax.warming``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import io
import os
import pickle
import sys
import threading

import jax

from . import compile_cache, warming
from .files import atomic_path
from .tracing import fewer_collections

__all__ = ["program", "trust", "trusted_packages", "folder", "stats", "disabled_by_env", "Program", "ENV_OFF"]

FORMAT = 1
SUBFOLDER = "traced"
_THIRD_PARTY = ("jax", "jaxlib", "numpy", "optax", "ml_dtypes")
_CONFIG = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable", "jax_numpy_dtype_promotion",
           "jax_default_matmul_precision", "jax_numpy_rank_promotion", "jax_dynamic_shapes")
_trusted: dict[str, str | None] = {"ftcjax": None}      # package -> its source digest (computed once)
_warned: set = set()
_MISSING = object()
_stats = dict(loaded=0, exported=0, plain=0)
ENV_OFF = "FTCJAX_NO_TRACE_CACHE"


class Uncacheable(Exception):
    """The call's key cannot cover what its trace depends on (run as plain jit)."""


def trust(package: str) -> None:
    """Treat ``package`` (an importable top-level package or module) as code whose source is
    hashed into every key, so programs whose static arguments reference it can be kept. Trust
    only a package whose traced code reads nothing but its own source and its arguments."""
    if not (isinstance(package, str) and package and "." not in package):
        raise ValueError(f"trust: package must be a top-level package name, got {package!r}")
    if importlib.util.find_spec(package) is None:
        raise ValueError(f"trust: no package named {package!r} can be imported")
    _trusted.setdefault(package, None)


def trusted_packages() -> tuple:
    return tuple(sorted(_trusted))


def disabled_by_env() -> bool:
    """Whether ``FTCJAX_NO_TRACE_CACHE`` turns the traced programs off alone (the compilation
    cache stays on): any value but '', '0', 'false', 'no'."""
    return os.environ.get(ENV_OFF, "").strip().lower() not in ("", "0", "false", "no")


def folder() -> str | None:
    """Where traced programs are kept (None while the compilation cache is off, or with
    ``FTCJAX_NO_TRACE_CACHE``)."""
    d = compile_cache.active_dir()
    return None if d is None or disabled_by_env() else os.path.join(d, SUBFOLDER)


def stats() -> dict:
    """This process's counts: programs ``loaded`` from the folder, ``exported`` (traced and
    written), and ``plain`` (calls with a new key that ran as plain jit: uncacheable or off)."""
    return dict(_stats)


def _warn(msg: str):
    if msg not in _warned:
        _warned.add(msg)
        sys.stderr.write(f"ftcjax: {msg}\n")
        sys.stderr.flush()


def _source_digest(package: str) -> str:
    """sha256 over the package's .py files (relative paths and bytes), computed once per process."""
    d = _trusted.get(package)
    if d is not None:
        return d
    spec = importlib.util.find_spec(package)
    h = hashlib.sha256()
    roots = list(spec.submodule_search_locations or []) if spec is not None else []
    files = []
    if roots:
        for root in roots:
            for dirpath, dirnames, names in os.walk(root):
                dirnames[:] = sorted(n for n in dirnames if n != "__pycache__")
                files += [os.path.join(dirpath, n) for n in names if n.endswith(".py")]
        base = roots[0]
    elif spec is not None and spec.origin and spec.origin.endswith(".py"):
        files, base = [spec.origin], os.path.dirname(spec.origin)
    else:
        raise Uncacheable(f"no source for {package}")
    for f in sorted(files):
        h.update(os.path.relpath(f, base).encode() + b"\0")
        with open(f, "rb") as fh:
            h.update(fh.read() + b"\0")
    _trusted[package] = h.hexdigest()
    return _trusted[package]


class _KeyPickler(pickle.Pickler):
    """Pickles a key; records the module of every class and function it meets by reference.

    Without the memo (``fast``): a pickle's memo refers back to an object met before by its
    identity, so two equal settings whose strings or numbers are distinct objects (one parsed
    from the command line, one read back from a resumed run's settings.json) would pickle to
    different bytes. Written out in full each time, equal values give equal keys."""

    def __init__(self, buf, modules):
        super().__init__(buf, protocol=4)
        self.fast = True
        self.modules = modules

    def reducer_override(self, obj):
        if isinstance(obj, type) or callable(obj) and hasattr(obj, "__qualname__"):
            self.modules.add(getattr(obj, "__module__", None) or "?")
        else:
            self.modules.add(type(obj).__module__)
        return NotImplemented


def _module_token(name: str) -> str:
    top = name.split(".")[0]
    if top in _trusted:
        return f"{top}:{_source_digest(top)}"
    if top in _THIRD_PARTY:
        mod = sys.modules.get(top)
        return f"{top}:{getattr(mod, '__version__', '?')}"
    if top in sys.stdlib_module_names or top == "builtins":
        return top
    raise Uncacheable(f"references {name}, outside the trusted packages {trusted_packages()}")


def _pickled(obj) -> tuple[bytes, set]:
    buf, modules = io.BytesIO(), set()
    try:
        _KeyPickler(buf, modules).dump(obj)
    except (pickle.PicklingError, TypeError, AttributeError, ValueError, RecursionError) as e:
        raise Uncacheable(f"cannot be pickled ({type(e).__name__}: {str(e)[:80]})") from None
    return buf.getvalue(), modules


def _sharding_token(x):
    sh = getattr(x, "sharding", None)
    if sh is None:
        return None
    if isinstance(sh, jax.sharding.NamedSharding):
        m = sh.mesh
        return ("named", tuple(m.axis_names), tuple(m.devices.shape), tuple(int(d.id) for d in m.devices.flat),
                str(sh.spec))
    if isinstance(sh, jax.sharding.SingleDeviceSharding):
        return ("single", int(next(iter(sh.device_set)).id))
    raise Uncacheable(f"an argument has a {type(sh).__name__}")


def _leaf_sig(x):
    aval = jax.api_util.shaped_abstractify(x)
    return tuple(aval.shape), str(aval.dtype), bool(getattr(aval, "weak_type", False)), _sharding_token(x)


def _environment() -> tuple:
    devs = jax.devices()
    return (FORMAT, jax.__version__, getattr(jax.lib, "__version__", None) or sys.modules["jaxlib"].__version__,
            tuple((k, str(getattr(jax.config, k, None))) for k in _CONFIG), devs[0].platform, len(devs),
            tuple(sorted({d.device_kind for d in devs})))


def _committed(leaves):
    """The leaves with every uncommitted one (a fresh array, a NumPy array, a Python number) placed
    where the committed ones are (replicated over their mesh, or on their device; else on the
    default device): a jitted exported program is compiled once per committedness of its
    arguments, where plain jit treats the two alike."""
    target = None
    for x in leaves:
        if getattr(x, "committed", False):
            sh = x.sharding
            if isinstance(sh, jax.sharding.NamedSharding) and len(sh.device_set) > 1:
                target = jax.sharding.NamedSharding(sh.mesh, jax.sharding.PartitionSpec())
                break
            target = target or sh
    if target is None:
        target = jax.devices()[0]
    return [x if getattr(x, "committed", False) else jax.device_put(x, target) for x in leaves]


class Program:
    """``jax.jit(fun, static_argnums=...)`` whose traced program is kept between runs (module
    docstring). ``canonical(statics) -> statics`` may replace the static arguments by equivalent
    ones the trace reads no differently (so programs are shared); ``key(statics)`` gives a
    picklable stand-in for static arguments that cannot be pickled (a mesh, say)."""

    def __init__(self, fun, static_argnums=(), canonical=None, key=None, name=None):
        self.fun = fun
        self.static_argnums = tuple(sorted((static_argnums,) if isinstance(static_argnums, int) else static_argnums))
        self.canonical = canonical
        self.key = key
        self.name = name or f"{fun.__module__}.{fun.__qualname__}"
        self.jitted = jax.jit(fun, static_argnums=self.static_argnums)
        self.lower = self.jitted.lower
        self._mem = {}
        self._warming = {}                  # call key -> the background compilation's Future
        self._lock = threading.Lock()
        functools.update_wrapper(self, fun)

    def _split(self, args):
        statics = tuple(args[i] for i in self.static_argnums)
        dyn = tuple(a for i, a in enumerate(args) if i not in self.static_argnums)
        return statics, dyn

    def _merge(self, statics, dyn):
        out, s, d = [], iter(statics), iter(dyn)
        for i in range(len(statics) + len(dyn)):
            out.append(next(s) if i in self.static_argnums else next(d))
        return out

    def _canonical(self, args):
        """(static arguments, dynamic ones, all of them) with ``canonical`` applied to the statics."""
        statics, dyn = self._split(args)
        if self.canonical is not None:
            statics = self.canonical(*statics)
            args = self._merge(statics, dyn)
        return statics, dyn, args

    def _call_key(self, statics, dyn):
        """(the in-memory key of a call, its flat dynamic leaves); raises Uncacheable or TypeError."""
        leaves, tdef = jax.tree_util.tree_flatten(dyn)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            raise Uncacheable("traced arguments")
        sig = tuple(_leaf_sig(x) for x in leaves)
        return (statics, tdef, sig), leaves

    def warm(self, *args) -> bool:
        """Start compiling this program for ``args`` in the background; the first call with
        arguments of the same shapes, dtypes and placement waits for it and runs what was compiled
        (``ftcjax.warming.start``). Returns whether a compilation was started."""
        return warming.start(self, *args)

    def drop_warming(self) -> None:
        """Forget the background compilations no call waited for (``ftcjax.warming.drop``)."""
        warming.drop(self)

    def __call__(self, *args):
        with fewer_collections():           # a first call traces (ftcjax.tracing)
            return self._call(*args)

    def _call(self, *args):
        statics, dyn, args = self._canonical(args)
        if self._warming:
            warming.wait(self, statics, dyn)
        where = folder()
        if where is None:
            return self.jitted(*args)
        try:
            mem_key, leaves = self._call_key(statics, dyn)
            entry = self._mem.get(mem_key, _MISSING)
        except (Uncacheable, TypeError):
            return self.jitted(*args)
        if entry is _MISSING:
            statics, tdef, sig = mem_key
            entry = self._entry(where, statics, tdef, leaves, sig)
            self._mem[mem_key] = entry
        if entry is None:
            return self.jitted(*args)
        call, out_tree = entry
        return jax.tree_util.tree_unflatten(out_tree, call(*_committed(leaves)))

    def disk_key(self, statics, tdef, sig) -> str:
        """The entry's file-name key (raises Uncacheable)."""
        if jax.process_count() > 1:
            raise Uncacheable("several processes")
        stand_in = statics if self.key is None else self.key(*statics)
        if "<locals>" in getattr(self.fun, "__qualname__", "<locals>"):
            raise Uncacheable(f"{self.name} is a closure")
        blob, modules = _pickled((self.name, stand_in, tdef))
        # the modules the key references, the function's own (which must be trusted too) and every
        # trusted package the process has imported (the traced code may read any of them)
        modules |= {self.fun.__module__} | {p for p in trusted_packages() if p in sys.modules}
        mods = tuple(sorted({_module_token(m) for m in modules}))
        h = hashlib.sha256(repr((_environment(), mods, sig)).encode())
        h.update(blob)
        return h.hexdigest()[:40]

    def _entry(self, where, statics, tdef, leaves, sig):
        try:
            key = self.disk_key(statics, tdef, sig)
        except Uncacheable:
            _stats["plain"] += 1
            return None
        path = os.path.join(where, f"{self.name.rsplit('.', 1)[-1].lstrip('_')}-{key}.bin")
        exp = out_tree = None
        if os.path.exists(path):
            try:
                with open(path, "rb") as fh:
                    fmt, blob, tree_blob = pickle.load(fh)
                if fmt != FORMAT:
                    raise ValueError(f"format {fmt}")
                exp, out_tree = jax.export.deserialize(bytearray(blob)), pickle.loads(tree_blob)
            except Exception as e:  # noqa: BLE001  (any damage: trace afresh)
                _warn(f"traced program {path} could not be read ({type(e).__name__}: {str(e)[:120]}); "
                      "tracing it again, the run goes on")
                exp = None
        if exp is None:
            exp, out_tree = self._export(statics, tdef, leaves)
            if exp is None:
                _stats["plain"] += 1
                return None
            self._write(where, path, exp, out_tree)
            _stats["exported"] += 1
        else:
            _stats["loaded"] += 1
        def call(*a):
            return exp.call(*a)
        call.__name__ = call.__qualname__ = self.name.rsplit(".", 1)[-1]   # named so in profiles and logs
        return jax.jit(call), out_tree

    def _export(self, statics, tdef, leaves):
        """(the exported program, its output's tree), or (None, None) if JAX cannot export it."""
        box = {}

        def flat(*lv):
            out = self.fun(*self._merge(statics, jax.tree_util.tree_unflatten(tdef, lv)))
            out_leaves, box["tree"] = jax.tree_util.tree_flatten(out)
            return out_leaves

        try:
            return jax.export.export(jax.jit(flat))(*leaves), box["tree"]
        except Exception as e:  # noqa: BLE001  (what jax.export cannot hold runs as plain jit)
            _warn(f"{self.name} is traced in every run: jax.export refused it ({type(e).__name__}: {str(e)[:120]})")
            return None, None

    @staticmethod
    def _write(where, path, exp, out_tree):
        try:
            blob = pickle.dumps((FORMAT, bytes(exp.serialize()), pickle.dumps(out_tree)))
        except ImportError:                         # jax.export's serializer needs flatbuffers
            _warn("traced programs are not kept between runs: jax.export's serializer needs the flatbuffers "
                  "package (pip install flatbuffers)")
            return
        # several processes may write the same entry at once (the test workers, a sweep's hosts)
        try:
            os.makedirs(where, mode=0o700, exist_ok=True)
            with atomic_path(path, make_folder=False, per_process=True) as tmp, open(tmp, "wb") as fh:
                fh.write(blob)
        except OSError as e:
            _warn(f"traced programs cannot be kept in {where} ({e.strerror or e}); the run goes on")


def program(fun=None, *, static_argnums=(), canonical=None, key=None):
    """Decorator: ``Program(fun, ...)`` (module docstring)."""
    if fun is None:
        return functools.partial(program, static_argnums=static_argnums, canonical=canonical, key=key)
    return Program(fun, static_argnums, canonical, key)

