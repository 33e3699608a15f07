"""The user guide's example controller: registered by one call, flown by the engine, and printed in
docs/guide/controllers.md exactly as it is in examples/pd_controller.py."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import ftcjax
from experiments import monte_carlo

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_example_controller_flies_and_is_the_readme_text():
    """A 2 m / 1 m / 3 m step without disturbances on a plant whose thrust coefficient is the
    nominal one: the PD cascade (no integral action) settles to < 1 cm in 10 s; the user guide shows
    this very file."""
    from examples.pd_controller import PDGains  # noqa: PLC0415  (registers pd_example: in this test only)
    assert "pd_example" in ftcjax.CONTROLLERS
    sc = ftcjax.Scenario.case1()
    plant = sc.plant.replace(kf=sc.coeffs.kt0 * sc.plant.m)          # k_f/m = k_t0: no thrust bias
    sc = sc.replace(plant=plant, x0=ftcjax.hover_state(plant), dist=ftcjax.DisturbanceParams.none(),
                    ref=ftcjax.Reference.step((2.0, -1.0, -3.0)))
    log = ftcjax.rollout(ftcjax.SimConfig(dt=2e-3, duration=10.0, controller="pd_example"), PDGains.default(), sc)
    assert float(ftcjax.metrics.final_error(log)) < 0.01
    assert np.all(np.isfinite(np.asarray(log.u_cmd)))
    src = open(os.path.join(ROOT, "examples", "pd_controller.py")).read()
    readme = open(os.path.join(ROOT, "docs", "guide", "controllers.md")).read()
    body = src[src.index("@pytree"):src.index('if __name__')].strip()
    assert body in readme


def test_tuning_example_se3_waypoints_with_lion():
    """examples/tune_se3_waypoints.py on tiny settings (2 flights of 0.6 s, 2 steps): a waypoint
    reference with sensor noise, Lion instead of Adam; every accepted step keeps the training loss
    within the descent check's 0.5 %, the tuned gains differ from the defaults and are SE3Gains."""
    from examples import tune_se3_waypoints as ex  # noqa: PLC0415  (the example as a user runs it)
    gains, before, after = ex.main(["--samples", "2", "--steps", "2", "--duration", "0.6", "--dt", "2.5e-3"])
    g0 = ftcjax.get_controller("se3").default_gains()
    assert isinstance(gains, type(g0)) and float(gains.k_x) != float(g0.k_x)
    assert np.isfinite(after[0]) and after[1] == 0
    assert len(open(os.path.join(ROOT, "examples", "tune_se3_waypoints.py")).read().splitlines()) <= 60


def test_tuning_example_paper_cvar_full_envelope():
    """examples/tune_paper_cvar.py on tiny settings (2 flights of 0.5 s, 1 step): the paper's
    gains restored onto the full-envelope set, then a CVaR step; the tuned gains pass
    every full-envelope condition (``ftcjax.stability.smallest_margin``, an evaluation of Eq. 17, 52
    and 62 on the gains, independent of the tuner's theta)."""
    from examples import tune_paper_cvar as ex  # noqa: PLC0415  (the example as a user runs it)
    gains, m = ex.main(["--samples", "2", "--steps", "1", "--duration", "0.5", "--dt", "2.5e-3"])
    assert float(m["smallest"]) > 0 and float(ftcjax.stability.smallest_margin(gains, None)) > 0
    assert len(open(os.path.join(ROOT, "examples", "tune_paper_cvar.py")).read().splitlines()) <= 60


def test_command_line_tools_take_a_plugin_controller(tmp_path, capsys):
    """--plugin imports the user's module before any name is checked: the README's command runs
    a sweep of the example controller registered in examples/pd_controller.py (in a fresh
    process, where nothing has imported it); a module that does not import is refused in one
    line naming it."""


    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_ENABLE_X64="1")
    out = tmp_path / "mc"
    r = subprocess.run([sys.executable, "-m", "experiments.monte_carlo", "--plugin", "examples.pd_controller",
                        "--controllers", "pd_example", "--samples", "2", "--chunk", "2", "--duration", "0.5",
                        "--dt", "2.5e-3", "--log-every", "10", "--keep-worst", "0", "--no-turbulence",
                        "--out", str(out)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["controllers"]["pd_example"]["n"] == 2
    with pytest.raises(SystemExit):
        monte_carlo.main(["--plugin", "no_such_module_xyz", "--out", str(tmp_path / "x")])
    assert "--plugin no_such_module_xyz: could not import it" in capsys.readouterr().err


def test_every_input_file_the_readme_commands_name_is_in_the_tree():
    """A command copied from the README must not fail for want of a file: every .json or .py
    argument of a command in its code blocks that is not an output (results/...) exists."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    readme = open(os.path.join(root, "README.md")).read()
    blocks = re.findall(r"```bash\n(.*?)```", readme, re.S)
    named = set()
    for line in "\n".join(blocks).splitlines():
        cmd = line.split("#", 1)[0]
        for tok in re.split(r"[\s,=:]+", cmd):
            if tok.endswith((".json", ".py")) and not tok.startswith("results/"):
                named.add(tok)
    missing = sorted(t for t in named if not os.path.isfile(os.path.join(root, t)))
    assert named and not missing, missing
