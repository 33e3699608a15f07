"""The measurement model (noise, bias, delay) and the motor faults of the true plant."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import ftcjax
from ftcjax.faults import FaultParams, effective_throttles
from ftcjax.sampling import ScenarioRanges, sample_scenarios
from ftcjax.scenarios import pad_rows
from ftcjax.sensors import SensorParams, measure, sensor_init, sensor_update

CFG = ftcjax.SimConfig(dt=2e-3, duration=1.0, log_every=25)


def test_zero_sensor_model_is_bitwise_the_true_state():
    """A sensor model with zero noise, bias and delay (and a longer buffer) measures the true
    state bit for bit, and the closed loop then flies the same flight: to round-off, since the two
    loops are different programs, which XLA's CPU multi-output fusion may group differently (an
    ulp, amplified by the observers' sliding-mode sign terms: measured 2e-7 of the largest value
    over 1 s; tolerance 1e-5, far below what a measurement error of the sensor model's size, 5 mm
    or 0.2 deg, does to the flight)."""
    sc = ftcjax.Scenario.case2()
    for s in (SensorParams.make(), SensorParams.make(buffer=3)):
        buf = sensor_init(s, sc.x0)
        for k in range(3):
            buf, meas = sensor_update(s, buf, sc.x0, jnp.asarray(k, jnp.int32))
            for x, y in zip(jax.tree_util.tree_leaves(meas), jax.tree_util.tree_leaves(sc.x0), strict=True):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    a = ftcjax.rollout(CFG, ftcjax.Gains.paper(), sc)
    for s in (SensorParams.make(), SensorParams.make(buffer=3)):
        b = ftcjax.rollout(CFG, ftcjax.Gains.paper(), sc.replace(sensors=s))
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
            x, y = np.asarray(x), np.asarray(y)
            if np.issubdtype(y.dtype, np.floating):
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-5 * max(1.0, float(np.max(np.abs(y)))))
            else:
                np.testing.assert_array_equal(x, y)


def test_noise_and_bias_statistics():
    """Over 4000 steps the measured-minus-true errors have the set standard deviations (the
    relative error of a sample std from 4000 Gaussian draws is ~1/sqrt(8000) = 1.1 %: tolerance
    5 %) and means equal to the biases (within 4 standard errors); the attitude error is a
    rotation of the set size (its rotation vector)."""
    s = SensorParams.make(pos_std=0.01, vel_std=0.02, att_std=0.003, rate_std=0.05, pos_bias=0.002,
                          rate_bias=-0.01, seed=4)
    x = ftcjax.hover_state(ftcjax.PlantParams.paper())
    m = jax.vmap(lambda k: measure(s, x, k))(jnp.arange(4000))
    for field, std, bias in (("pos_w", 0.01, 0.002), ("vel_w", 0.02, 0.0), ("omega_b", 0.05, -0.01)):
        e = np.asarray(getattr(m, field)) - np.asarray(getattr(x, field))
        np.testing.assert_allclose(e.std(0), std, rtol=0.05)
        assert np.all(np.abs(e.mean(0) - bias) < 4 * std / np.sqrt(4000))
    rv = 2 * np.asarray(m.quat[:, 1:])            # small rotations: q ~ (1, v/2)
    np.testing.assert_allclose(rv.std(0), 0.003, rtol=0.05)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(m.quat), axis=1), 1.0, atol=1e-12)


def test_delay_gives_the_state_of_d_steps_ago():
    s = SensorParams.make(delay=3, buffer=5)
    x0 = ftcjax.hover_state(ftcjax.PlantParams.paper())
    buf = sensor_init(s, x0)
    seen = []
    for k in range(1, 9):
        xk = x0.replace(pos_w=jnp.asarray([float(k), 0.0, 0.0]))
        buf, m = sensor_update(s, buf, xk, k)
        seen.append(float(m.pos_w[0]))
    assert seen == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0]     # until 3 steps are in: the initial state


def test_sampled_sensors_reproducible_per_sample_and_faults_act():
    """Sampled sensor models and faults: sample 2 of a batch of 4 equals sample 2 drawn alone
    (noise from the sample's own key); noise and delay change the flight but keep it finite; a
    motor that loses half its effectiveness at 0.5 s costs the vehicle altitude right after."""
    r = dataclasses.replace(ScenarioRanges.sensing(2.0, delay=(1, 4)), fault_prob=1.0, fault_eff=(0.5, 0.5),
                            fault_onset=(0.5, 0.5))
    batch, P = sample_scenarios(5, 4, ftcjax.Scenario.case1(), r)
    alone, P2 = sample_scenarios(5, 1, ftcjax.Scenario.case1(), r, start=2)
    np.testing.assert_array_equal(np.asarray(P[2]), np.asarray(P2[0]))
    logs = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), batch, micro_batch=1)
    # the lone sample padded with copies of itself to the batch's size: with groups of one sample
    # its flight cannot depend on the others, and it runs the batch's compiled program
    one = ftcjax.rollout_batch(CFG, ftcjax.Gains.paper(), pad_rows(alone, 4), micro_batch=1)
    np.testing.assert_array_equal(np.asarray(logs.state.pos_w[2]), np.asarray(one.state.pos_w[0]))
    assert np.all(np.isfinite(np.asarray(logs.state.pos_w)))
    f = FaultParams.motor(0, 0.5, 0.5)
    u = jnp.full(4, 0.27)
    np.testing.assert_array_equal(np.asarray(effective_throttles(f, 0.4, u)), np.asarray(u))
    np.testing.assert_allclose(np.asarray(effective_throttles(f, 0.6, u)), [0.135, 0.27, 0.27, 0.27])
    sc = ftcjax.Scenario.case1().replace(
        dist=ftcjax.DisturbanceParams.none(), ref=ftcjax.Reference.step((0.0, 0.0, 0.0))
    )
    cfg = ftcjax.SimConfig(dt=2e-3, duration=1.0, log_every=5, controller="open_loop")
    hold = ftcjax.OpenLoopGains.hover(sc.plant)
    healthy = ftcjax.rollout(cfg, hold, sc)
    faulty = ftcjax.rollout(cfg, hold, sc.replace(faults=f))
    after = np.asarray(faulty.t) > 0.6
    assert np.all(np.asarray(faulty.state.vel_w[after, 2]) > np.asarray(healthy.state.vel_w[after, 2]) + 1e-3)
