"""The persistent compilation cache (ftcjax.compile_cache): where it goes, that a second process
loads what the first compiled, and that an unusable or damaged cache costs one line, not the run.

Each check runs in a fresh process: JAX opens its cache once per process, and the test session's
own processes already use the suite's cache (tests/conftest.py)."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A program that takes over MIN_COMPILE_SECS to compile on any machine (a 1,500-step unrolled
# chain), and reports what JAX's cache did (monitoring events) and the result.
SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp
from jax import monitoring
from ftcjax.devices import use_all_cores
events = []
monitoring.register_event_listener(lambda name, **kw: events.append(name))
use_all_cores()
def f(x):
    for i in range(1500):
        x = jnp.sin(x) * 1.0001 + 0.001 * i
    return x
y = float(jax.jit(f)(jnp.float32(0.3)))
print(json.dumps(dict(y=y, hits=events.count("/jax/compilation_cache/cache_hits"),
                      misses=events.count("/jax/compilation_cache/cache_misses"),
                      dir=jax.config.jax_compilation_cache_dir)))
"""


def _run(env_extra, script=SCRIPT):
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "FTCJAX_CACHE_DIR",
                                                            "FTCJAX_NO_CACHE")}
    env.update(env_extra, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    out = subprocess.run([sys.executable, "-c", script], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def _entries(d):
    return [f for f in os.listdir(d) if not f.startswith(".")] if os.path.isdir(d) else []


def test_second_process_loads_what_the_first_compiled(tmp_path):
    cache = str(tmp_path / "cache")
    a, err_a = _run({"FTCJAX_CACHE_DIR": cache})
    assert a["dir"] == cache and a["misses"] >= 1 and a["hits"] == 0
    assert _entries(cache), "the first run wrote no entry"
    assert oct(os.stat(cache).st_mode & 0o777) == "0o700"       # private: JAX trusts what it loads
    b, err_b = _run({"FTCJAX_CACHE_DIR": cache})
    assert b["hits"] >= 1 and b["misses"] == 0
    assert b["y"] == a["y"]                                      # the same executable: bitwise
    assert "ftcjax:" not in err_a + err_b


def test_default_folder_is_per_user(tmp_path):
    home = tmp_path / "home"
    a, _ = _run({"HOME": str(home), "XDG_CACHE_HOME": ""})
    assert a["dir"] == str(home / ".cache" / "ftcjax" / "jax") and _entries(a["dir"])


def test_no_cache_by_environment_writes_nothing(tmp_path):
    cache = str(tmp_path / "cache")
    a, _ = _run({"FTCJAX_CACHE_DIR": cache, "FTCJAX_NO_CACHE": "1"})
    assert a["hits"] == 0 and not _entries(cache)


def test_unwritable_folder_is_one_line_and_the_run_goes_on(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    a, err = _run({"FTCJAX_CACHE_DIR": str(blocker / "cache")})
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("ftcjax: compilation cache") and "without it" in lines[0], err
    assert abs(a["y"]) < 10 and a["hits"] == 0


def test_damaged_entries_are_one_line_and_recompiled(tmp_path):
    cache = str(tmp_path / "cache")
    ref, _ = _run({"FTCJAX_CACHE_DIR": cache})
    for name in _entries(cache):                  # truncate every entry: zlib's stream ends early
        path = os.path.join(cache, name)
        with open(path, "r+b") as fh:
            fh.truncate(max(1, os.path.getsize(path) // 2))
    again, err = _run({"FTCJAX_CACHE_DIR": cache})
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "could not read an entry" in lines[0], err
    assert again["y"] == ref["y"]


def test_clear_command(tmp_path):
    cache = str(tmp_path / "cache")
    _run({"FTCJAX_CACHE_DIR": cache})
    env = dict(os.environ, FTCJAX_CACHE_DIR=cache)
    shown = subprocess.run([sys.executable, "-m", "ftcjax.compile_cache"], env=env, cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    assert shown.returncode == 0 and shown.stdout.startswith(cache) and "entries" in shown.stdout
    cleared = subprocess.run([sys.executable, "-m", "ftcjax.compile_cache", "--clear"], env=env, cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    assert cleared.returncode == 0 and not os.path.exists(cache)
