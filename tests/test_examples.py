"""The README's example controller: registered by one call, flown by the engine, and printed in the
README exactly as it is in examples/pd_controller.py."""

import os

import jax.numpy as jnp
import numpy as np

import ftcjax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_example_controller_flies_and_is_the_readme_text():
    """A 2 m / 1 m / 3 m step without disturbances on a plant whose thrust coefficient is the
    nominal one: the PD cascade (no integral action) settles to < 1 cm in 10 s; the README shows
    this very file."""
    from examples.pd_controller import PDGains
    assert "pd_example" in ftcjax.CONTROLLERS
    sc = ftcjax.Scenario.case1()
    plant = sc.plant.replace(kf=sc.coeffs.kt0 * sc.plant.m)          # k_f/m = k_t0: no thrust bias
    sc = sc.replace(plant=plant, x0=ftcjax.hover_state(plant), dist=ftcjax.DisturbanceParams.none(),
                    ref=ftcjax.Reference.step((2.0, -1.0, -3.0)))
    log = ftcjax.rollout(ftcjax.SimConfig(dt=2e-3, duration=10.0, controller="pd_example"), PDGains.default(), sc)
    assert float(ftcjax.metrics.final_error(log)) < 0.01
    assert np.all(np.isfinite(np.asarray(log.u_cmd)))
    src = open(os.path.join(ROOT, "examples", "pd_controller.py")).read()
    readme = open(os.path.join(ROOT, "README.md")).read()
    body = src[src.index("@pytree"):src.index('if __name__')].strip()
    assert body in readme
