"""The project as a user installs it: a wheel built from the tree, installed into a fresh virtual
environment (its dependencies taken from this one), runs every console script from a folder
outside the checkout, and a small sweep writes its results there."""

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
    env.update(XLA_FLAGS="--xla_force_host_platform_device_count=1", FTCJAX_NO_CACHE="1")
    where = subprocess.run([py, "-c", "import ftcjax, tuning, experiments; print(ftcjax.__file__)"], cwd=foreign,
                           env=env, capture_output=True, text=True, timeout=300)
    assert where.returncode == 0 and where.stdout.startswith(str(venv)), (where.stdout, where.stderr[-500:])
    # the scripts the wheel declares, and those pyproject.toml names
    ep = subprocess.run([py, "-c", "from importlib.metadata import entry_points; print(' '.join(sorted(e.name for e in "
                         "entry_points(group='console_scripts') if e.value.startswith(('experiments', 'tuning')))))"],
                        cwd=foreign, env=env, capture_output=True, text=True, timeout=300)
    scripts = ep.stdout.split()
    toml = open(os.path.join(ROOT, "pyproject.toml")).read()
    declared = re.findall(r"^(ftcjax-[\w-]+) = ", toml.split("[project.scripts]")[1].split("\n[")[0], re.M)
    assert scripts == sorted(declared) and len(scripts) >= 7, (scripts, declared)
    for name in scripts:
        r = subprocess.run([str(venv / "bin" / name), "--help"], cwd=foreign, env=env, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0 and "usage" in r.stdout, (name, r.stderr[-1000:])
    r = subprocess.run([str(venv / "bin" / "ftcjax-mc"), "--controllers", "proposed", "--samples", "2", "--chunk", "2",
                        "--duration", "0.2", "--dt", "2e-3", "--log-every", "10", "--keep-worst", "0",
                        "--no-turbulence", "--out", "mc"], cwd=foreign, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((foreign / "mc" / "summary.json").read_text())
    assert summary["complete"] and summary["controllers"]["proposed"]["n"] == 2
