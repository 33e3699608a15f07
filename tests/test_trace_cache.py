"""Traced programs kept between runs (ftcjax.trace_cache): a second process runs the program the
first traced without tracing it, bitwise the same as plain jit; a changed source, an untrusted
or unpicklable static argument, a traced call and a damaged or unwritable folder each do the
safe thing.

Each check runs in fresh processes (a process traces each program once and keeps it in memory),
on a package written for the test, so that its source can be changed."""

import json
import logging
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import tuning
from ftcjax import trace_cache, warming

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PKG = '''
import jax.numpy as jnp
TRACES = []

def f(cfg, x, y):
    TRACES.append(1)                       # runs only while JAX traces f
    for _ in range(dict(cfg)["n"]):
        x = jnp.sin(x) * 1.0001 + y
    return dict(out=x, s=jnp.sum(x))
'''

# argv: mode. Prints one JSON line: the results (as lists), how often f was traced, the entries.
SCRIPT = r'''
import functools, json, os, sys
import jax, jax.numpy as jnp, numpy as np
from ftcjax import compile_cache, trace_cache
import tmppkg
mode = sys.argv[1]
compile_cache.enable()
if mode != "untrusted":
    trace_cache.trust("tmppkg")
prog = trace_cache.program(tmppkg.f, static_argnums=0)
x, y = jnp.linspace(0.0, 1.0, 5), jnp.float32(0.25)
cfg = (("n", 40),)
if mode == "closure":
    k = 3
    cfg = (("n", 40), ("g", lambda: k))      # a lambda: cannot be pickled by reference
out = prog(cfg, x, y)
traces = len(tmppkg.TRACES)                              # by the kept program's call alone
inner = jax.jit(lambda a: prog(cfg, a, y)["s"])(x)     # traced arguments: plain jit inside
plain = jax.jit(tmppkg.f, static_argnums=0)(cfg, x, y)
folder = trace_cache.folder()
entries = sorted(os.listdir(folder)) if folder and os.path.isdir(folder) else []
print(json.dumps(dict(out=np.asarray(out["out"]).tolist(), s=float(out["s"]), inner=float(inner),
                      same_as_jit=bool(np.array_equal(out["out"], plain["out"])), traces=traces,
                      entries=entries, folder=folder)))
'''


def _run(tmp_path, mode="plain", **env_extra):
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "FTCJAX_CACHE_DIR",
                                                            "FTCJAX_NO_CACHE")}
    env.update(FTCJAX_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=f"{tmp_path / 'src'}{os.pathsep}{ROOT}",
               XLA_FLAGS="--xla_force_host_platform_device_count=1")
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def _package(tmp_path, source=PKG):
    d = tmp_path / "src" / "tmppkg"
    d.mkdir(parents=True, exist_ok=True)
    (d / "__init__.py").write_text(source)


def test_a_second_process_runs_the_kept_program_without_tracing_and_bitwise_as_jit(tmp_path):
    _package(tmp_path)
    a, err_a = _run(tmp_path)
    assert a["traces"] == 1 and len(a["entries"]) == 1 and a["entries"][0].startswith("f-")
    assert a["same_as_jit"] and a["inner"] == a["s"]
    assert oct(os.stat(a["folder"]).st_mode & 0o777) == "0o700"
    b, err_b = _run(tmp_path)
    assert b["traces"] == 0, "the kept program was traced again"
    assert b["out"] == a["out"] and b["s"] == a["s"] and b["same_as_jit"] and b["entries"] == a["entries"]
    assert "ftcjax:" not in err_a + err_b
    off, _ = _run(tmp_path, FTCJAX_NO_CACHE="1")                           # off: plain jit, same numbers
    assert off["folder"] is None and off["traces"] == 1 and off["out"] == a["out"]


def test_a_changed_source_is_a_new_program(tmp_path):
    _package(tmp_path)
    a, _ = _run(tmp_path)
    _package(tmp_path, PKG.replace("1.0001", "1.0002"))
    b, _ = _run(tmp_path)
    assert b["traces"] == 1 and len(b["entries"]) == 2 and b["out"] != a["out"]


@pytest.mark.parametrize("mode", ["untrusted", "closure"])
def test_what_the_key_cannot_cover_runs_as_plain_jit_and_keeps_nothing(tmp_path, mode):
    """A static argument from a module outside the trusted packages, or holding a lambda, cannot
    be keyed by its source: the call runs as plain jit (its results those of jit) and no entry is
    written."""
    _package(tmp_path)
    a, err = _run(tmp_path, mode)
    assert a["entries"] == [] and a["same_as_jit"] and a["inner"] == a["s"]
    assert "ftcjax:" not in err


def test_a_damaged_entry_or_an_unusable_folder_costs_one_line(tmp_path):
    _package(tmp_path)
    a, _ = _run(tmp_path)
    entry = os.path.join(a["folder"], a["entries"][0])
    with open(entry, "r+b") as fh:
        fh.truncate(os.path.getsize(entry) // 2)
    b, err = _run(tmp_path)
    lines = [l for l in err.splitlines() if l.startswith("ftcjax:")]
    assert len(lines) == 1 and "could not be read" in lines[0] and "tracing it again" in lines[0], err[-2000:]
    assert b["out"] == a["out"] and b["traces"] == 1
    c, err = _run(tmp_path)                                 # rewritten whole by the run that re-traced it
    assert c["traces"] == 0 and "ftcjax:" not in err
    blocked = tmp_path / "blocked"
    (blocked / "cache").mkdir(parents=True)
    (blocked / "cache" / "traced").write_text("a file where the folder goes")
    _package(blocked)
    d, err = _run(blocked)
    lines = [l for l in err.splitlines() if l.startswith("ftcjax:")]
    assert len(lines) == 1 and "cannot be kept" in lines[0] and d["out"] == a["out"], err[-2000:]


def test_tuners_that_differ_only_in_optimizer_or_descent_share_their_programs():
    """The gradient, training rollout and projection programs are keyed by ``Tuner.for_programs``:
    the optimizer and descent check replaced by stand-ins, which those programs must not read."""
    a = tuning.Tuner(optimizer=tuning.adam(0.05))
    b = tuning.Tuner(optimizer=optax.sgd(0.1), descent=tuning.Descent(steps=2))
    assert a != b and a.for_programs() == b.for_programs() and hash(a.for_programs()) == hash(b.for_programs())
    assert a.for_programs() != tuning.Tuner(sim=a.sim.replace(duration=1.0)).for_programs()
    with pytest.raises(TypeError, match="must not read the tuner's optimizer"):
        a.for_programs().optimizer.init(None)


# The keys of a tuning run's kept programs, computed without tracing anything.
TUNER_KEYS = r'''
import json, sys
import jax, jax.numpy as jnp
import ftcjax
from ftcjax import batching, compile_cache, trace_cache, validation
from tuning import core
from tuning.settings import TuneSettings
compile_cache.enable()
s = TuneSettings(samples=2, val_samples=2, duration=0.5, dt=2.5e-3, val_dt=2.5e-3, log_every=10)
t = s.tuner()
spec = ftcjax.get_controller(s.controller)
g0 = spec.default_gains(jnp.float64)
train, _ = ftcjax.sampling.sample_scenarios(0, 2, ftcjax.Scenario.from_spec("case2", jnp.float64))
theta = jnp.asarray(core.parametrization(t, g0).to_theta(g0))
key = jax.random.PRNGKey(0)
def disk_key(prog, *args):
    statics, dyn = prog._split(args)
    if prog.canonical is not None:
        statics = prog.canonical(*statics)
    leaves, tdef = jax.tree_util.tree_flatten(dyn)
    return prog.disk_key(statics, tdef, tuple(trace_cache._leaf_sig(x) for x in leaves))
cfg = validation.resolved(ftcjax.SimConfig(dt=2.5e-3, duration=0.5, log_every=10, controller=s.controller))
keys = dict(estimate=disk_key(core._estimate, t, g0, theta, key, train),
            train_loss=disk_key(core.train_loss, t, g0, theta, train),
            other_lr=disk_key(core._estimate, s.replace(lr=0.5).tuner(), g0, theta, key, train),
            project=disk_key(core._projection, t.spec, t.active_constraint, g0, theta, jnp.asarray(8, jnp.int32)),
            smallest=disk_key(core._smallest_constraint, t.spec, t.active_constraint, g0, theta),
            ascent=disk_key(core._soft_smallest, t.spec, t.active_constraint, g0, theta),
            validation=disk_key(batching._rollout_batch_jit, cfg, g0, train, False, 64, None, "fused"))
print(json.dumps(keys))
'''


def test_a_tuning_runs_programs_have_keys_that_do_not_depend_on_the_process():
    """Every program a tuning run keeps has a key (none is uncacheable), the same in two
    processes with different string hashing (PYTHONHASHSEED): so a second run finds what the
    first kept. A learning rate (the optimizer, which these programs do not read) changes no key.
    (That the run then equals an uncached one bit for bit: tests/test_durability.py's resumed
    runs, whose four processes share the kept programs.)"""
    outs = []
    for seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=seed, XLA_FLAGS="--xla_force_host_platform_device_count=1")
        env.pop("FTCJAX_NO_CACHE", None)
        r = subprocess.run([sys.executable, "-c", TUNER_KEYS], env=env, cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        outs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    assert outs[0] == outs[1]
    keys = outs[0]
    assert keys["other_lr"] == keys["estimate"] and len(set(keys.values())) == len(keys) - 1


# A batched rollout on two devices: one gain set (uncommitted: a fresh pytree) shared by scenarios
# sharded over both devices, as a validation or a sweep runs it.
TWO_DEVICES = r'''
import json
import jax, jax.numpy as jnp, numpy as np
import ftcjax
from ftcjax import compile_cache, trace_cache
compile_cache.enable()
cfg = ftcjax.SimConfig(dt=2.5e-3, duration=0.2, log_every=10)
scs, _ = ftcjax.sampling.sample_scenarios(0, 4, ftcjax.Scenario.from_spec("case2", jnp.float64))
log = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(jnp.float64), scs, micro_batch=0)
print(json.dumps(dict(devices=jax.device_count(), pos=np.asarray(log.state.pos_w).ravel().tolist(),
                      stats=trace_cache.stats())))
'''


def test_kept_programs_run_on_two_devices_as_plain_jit_does(tmp_path):
    """Uncommitted arguments (the shared gains) beside arguments sharded over two devices: the
    kept program places them on the mesh (not on one device, which jit refuses), and the results
    equal plain jit's, cold and warm."""
    def run(**extra):
        env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "FTCJAX_NO_CACHE",
                                                                "FTCJAX_NO_TRACE_CACHE")}
        env.update(FTCJAX_CACHE_DIR=str(tmp_path / "cache"), XLA_FLAGS="--xla_force_host_platform_device_count=2",
                   JAX_ENABLE_X64="1", **extra)
        r = subprocess.run([sys.executable, "-c", TWO_DEVICES], env=env, cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    cold, warm, plain = run(), run(), run(FTCJAX_NO_TRACE_CACHE="1")
    assert cold["devices"] == 2 and cold["stats"]["exported"] == 1 and warm["stats"]["loaded"] == 1
    assert cold["pos"] == warm["pos"] == plain["pos"] and plain["stats"] == dict(loaded=0, exported=0, plain=0)


def test_equal_static_arguments_held_by_distinct_objects_have_one_key():
    """A resumed run reads its settings back from JSON, so its strings are other objects than a
    fresh run's, which may share one object between two fields (the controller's name in the
    tuner and in its SimConfig). A pickle's memo would write the shared one as a back-reference
    and the other in full; the key's pickle has no memo, so equal values give equal bytes and the
    resumed run finds the programs the fresh run kept."""
    a, b = "".join(["pro", "posed"]), "".join(["pro", "posed"])
    assert a is not b
    shared, distinct = dict(x=a, y=(a, 0.5)), dict(x=a, y=(b, 0.5))
    assert trace_cache._pickled(shared)[0] == trace_cache._pickled(distinct)[0]


def _probe(cfg, x):
    """A kept program's function (module level, picklable by reference) for the warming tests."""
    for _ in range(dict(cfg)["n"]):
        x = jnp.sin(x) * 1.0001 + jnp.cos(x)
    return x


class _CompileCount(logging.Handler):
    """Counts JAX's "Finished XLA compilation of jit(NAME)" records: one per program compiled or
    loaded from the persistent cache (JAX logs both under that line)."""

    def __init__(self, name):
        super().__init__(logging.DEBUG)
        self.name, self.n = f"jit({name})", 0

    def emit(self, record):
        if record.getMessage().startswith(f"Finished XLA compilation of {self.name} "):
            self.n += 1


@pytest.fixture
def compile_count():
    old = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    lg = logging.getLogger("jax._src.dispatch")
    handlers = []

    def count(name):
        h = _CompileCount(name)
        lg.addHandler(h)
        handlers.append(h)
        return h
    try:
        yield count
    finally:
        for h in handlers:
            lg.removeHandler(h)
        jax.config.update("jax_log_compiles", old)


@pytest.mark.parametrize("kept", [True, False])
def test_warm_compiles_in_the_background_once_and_the_call_runs_it(compile_count, kept, monkeypatch):
    """``Program.warm`` compiles for the given arguments in a background thread; the call with
    arguments of the same shapes and placement waits for it and runs that compilation (one
    compile or load of the program in all, not two), with results bitwise those of plain jit.
    ``kept``: a module-level function (the kept-program path, exported once); else a closure
    (plain jit). Each parametrisation uses its own shape, so its programs are its own."""
    monkeypatch.delenv(warming.ENV_OFF, raising=False)      # tests/conftest.py turns it off for the rest
    n = 7919 if kept else 7907

    def closure(cfg, x):
        return _probe(cfg, x)

    fun = _probe if kept else closure
    if kept:
        trace_cache.trust(_probe.__module__)
    prog = trace_cache.program(fun, static_argnums=0)
    cfg = (("n", 300),)                     # long enough to compile that the call arrives during it
    x = jnp.linspace(0.0, 1.0, n)
    c = compile_count(fun.__name__)           # a kept program's call is named after the function too
    assert prog.warm(cfg, x)
    assert not prog.warm(cfg, x)                        # already warming: not started twice
    out = prog(cfg, x)
    assert not prog._warming                            # the call took the background compilation
    assert c.n == 1, c.n
    np.testing.assert_array_equal(np.asarray(out), np.asarray(jax.jit(_probe, static_argnums=0)(cfg, x)))
    assert not prog.warm(cfg, x)                        # compiled: nothing to warm


def test_warm_is_off_by_the_variable_and_a_failure_in_the_background_surfaces_in_the_call(monkeypatch):
    """FTCJAX_NO_BACKGROUND_COMPILE=1: warm starts nothing. A program whose trace fails in the
    background raises its own error at the call, as it would have without warming."""
    prog = trace_cache.program(_probe, static_argnums=0)
    x = jnp.ones(5)
    monkeypatch.setenv(warming.ENV_OFF, "1")
    assert not warming.enabled() and not prog.warm((("n", 3),), x)
    monkeypatch.delenv(warming.ENV_OFF)
    assert prog.warm((("n", "three"),), x)             # range("three"): a TypeError while tracing
    with pytest.raises(TypeError):
        prog((("n", "three"),), x)
    # warmed, then dropped (a caller that will not make the call): forgotten, and a later call
    # still compiles and runs
    assert prog.warm((("n", 4),), x)
    prog.drop_warming()
    assert not prog._warming
    np.testing.assert_array_equal(np.asarray(prog((("n", 4),), x)),
                                  np.asarray(jax.jit(_probe, static_argnums=0)((("n", 4),), x)))


def _default_dtype_probe(cfg, x):
    """Adds a zero of JAX's default float type: float64 with x64 on, float32 with it off."""
    return x + jnp.zeros(x.shape).sum()


def test_warm_inside_a_thread_local_setting_leaves_the_call_to_compile_under_it(monkeypatch):
    """``with jax.enable_x64(False)`` holds for the calling thread only; a background thread
    would trace under the process's x64 and keep a float64 program for a float32 call. The
    background compilation sees that the settings differ and does nothing, so the call traces
    under its own: float32, as plain jit gives there."""
    monkeypatch.delenv(warming.ENV_OFF, raising=False)
    trace_cache.trust(_default_dtype_probe.__module__)
    prog = trace_cache.program(_default_dtype_probe, static_argnums=0)
    with jax.enable_x64(False):
        x = jnp.linspace(0.0, 1.0, 7883, dtype=jnp.float32)
        assert prog.warm((("k", 1),), x)
        out = prog((("k", 1),), x)
        plain = jax.jit(_default_dtype_probe, static_argnums=0)((("k", 1),), x)
    assert jax.config.jax_enable_x64                     # the process's setting (conftest)
    assert out.dtype == plain.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(out), np.asarray(plain))
