"""The project as a user installs it: a wheel built from the tree, installed into a fresh virtual
environment (its dependencies taken from this one), runs every console script's main from a folder
outside the checkout, and a small sweep, run by its console script, writes its results there."""

import glob
import json
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _build_wheel(dist):
    """pip wheel without build isolation (offline), or with it where this environment's setuptools
    cannot build wheels by itself (it then needs the package index)."""
    for extra in (["--no-build-isolation"], []):
        r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", dist, *extra, ROOT],
                           capture_output=True, text=True, timeout=600)
        wheels = glob.glob(os.path.join(dist, "ftcjax-*.whl"))
        if r.returncode == 0 and wheels:
            return wheels[0]
    pytest.skip(f"no wheel could be built here (pip wheel: {r.stderr.strip().splitlines()[-1:]})")


HELP_PROBE = r"""
import contextlib, io, json
from importlib.metadata import entry_points
import ftcjax
helps = {}
for e in entry_points(group="console_scripts"):
    if not e.value.startswith(("experiments", "tuning")):
        continue
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            e.load()(["--help"])
            code = None
        except SystemExit as stop:
            code = stop.code
    helps[e.name] = (code, out.getvalue())
print(json.dumps({"file": ftcjax.__file__, "help": helps}))
"""


@pytest.mark.xdist_group("wheel")
def test_a_wheel_runs_every_console_script_from_a_foreign_folder(tmp_path):
    wheel = _build_wheel(str(tmp_path / "dist"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=300)
    py = str(venv / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", wheel], check=True, timeout=300,
                   capture_output=True)
    foreign = tmp_path / "elsewhere"
    foreign.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    # The suite's compilation cache (JAX_COMPILATION_CACHE_DIR, inherited): the installed copy's
    # source is the tree's, so the sweep below finds the programs tests/test_sweep.py's sweeps of
    # the same settings compiled (or compiles them for those).
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    # One fresh Python from the foreign folder: where ftcjax is imported from, the console scripts
    # the wheel declares, and each one's main with --help (what the script file pip wrote runs:
    # ``from <module> import main; sys.exit(main())``), so that the seven parsers cost one start of
    # JAX, not seven; the script files themselves are checked below and one is run as a program.
    probe = subprocess.run([py, "-c", HELP_PROBE], cwd=foreign, env=env, capture_output=True, text=True, timeout=600)
    assert probe.returncode == 0, probe.stderr[-2000:]
    found = json.loads(probe.stdout.strip().splitlines()[-1])
    assert found["file"].startswith(str(venv)), found["file"]
    scripts = sorted(found["help"])
    toml = open(os.path.join(ROOT, "pyproject.toml")).read()
    declared = re.findall(r"^(ftcjax-[\w-]+) = ", toml.split("[project.scripts]")[1].split("\n[")[0], re.M)
    assert scripts == sorted(declared) and len(scripts) >= 7, (scripts, declared)
    for name in scripts:
        code, out = found["help"][name]
        assert code == 0 and "usage" in out, (name, code, out[-1000:])
        exe = venv / "bin" / name
        assert os.access(exe, os.X_OK), exe
        # the venv's Python, on the shebang line (or, for a path too long for one, pip's /bin/sh
        # trampoline just below it)
        head = "\n".join(exe.read_text().splitlines()[:3])
        assert head.startswith("#!") and py in head, (name, head)
    r = subprocess.run([str(venv / "bin" / "ftcjax-mc"), "--controllers", "proposed", "--samples", "2", "--chunk", "2",
                        "--duration", "0.5", "--dt", "2.5e-3", "--log-every", "10", "--keep-worst", "0",
                        "--no-turbulence", "--out", "mc"], cwd=foreign, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((foreign / "mc" / "summary.json").read_text())
    assert summary["complete"] and summary["controllers"]["proposed"]["n"] == 2
