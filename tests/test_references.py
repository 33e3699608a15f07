"""Reference derivatives (forward-mode autodiff) against hand-derived closed forms."""
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from ftcjax.references import Reference, ref_eval, ref_eval_autodiff, ref_position
from ftcjax.simulate import _rollout_jit

TOL = 1e-12  # both sides are closed forms evaluated in float64


@pytest.mark.parametrize("t", [5.0, 7.3, 13.9, 27.0])
def test_figure8_derivatives(t):
    r = ref_eval(Reference.figure8(), t)
    w1, w2 = 2 * np.pi / 12, 2 * np.pi / 6
    tau = t - 4
    np.testing.assert_allclose(
        r.pos, [8 - 8 * np.cos(w1 * tau), 4 * np.sin(w2 * tau), -4 * (1 - np.exp(-0.3 * t))], atol=TOL
    )
    np.testing.assert_allclose(
        r.vel, [8 * w1 * np.sin(w1 * tau), 4 * w2 * np.cos(w2 * tau), -1.2 * np.exp(-0.3 * t)], atol=TOL
    )
    np.testing.assert_allclose(
        r.acc, [8 * w1**2 * np.cos(w1 * tau), -4 * w2**2 * np.sin(w2 * tau), 0.36 * np.exp(-0.3 * t)], atol=TOL
    )
    np.testing.assert_allclose(
        r.jerk, [-8 * w1**3 * np.sin(w1 * tau), -4 * w2**3 * np.cos(w2 * tau), -0.108 * np.exp(-0.3 * t)], atol=TOL
    )
    np.testing.assert_allclose(
        r.snap, [-8 * w1**4 * np.cos(w1 * tau), 4 * w2**4 * np.sin(w2 * tau), 0.0324 * np.exp(-0.3 * t)], atol=TOL
    )


def test_figure8_take_off_and_switch():
    r = ref_eval(Reference.figure8(), 2.0)
    np.testing.assert_allclose(r.vel[:2], 0.0)
    # continuity of position at 4 s; the y velocity jumps from 0 to 4 * 4 pi / 12
    # (docs/readings.md, the experiment's circle and Case 2)
    a, b = ref_position(Reference.figure8(), 4.0), ref_position(Reference.figure8(), 4.0 + 1e-9)
    np.testing.assert_allclose(a, b, atol=1e-8)
    np.testing.assert_allclose(ref_eval(Reference.figure8(), 4.0 + 1e-9).vel[1], 4 * 4 * np.pi / 12, rtol=1e-9)


def test_circle_phases():
    c = Reference.circle()
    r = ref_eval(c, 1.0)
    np.testing.assert_allclose([r.pos[2], r.vel[2], r.acc[2]], [-0.2, -0.4, -0.4], atol=TOL)
    r = ref_eval(c, 4.0)
    np.testing.assert_allclose(r.pos, [0, 0, -0.8], atol=TOL)
    np.testing.assert_allclose(r.vel, 0.0, atol=TOL)
    for t in np.linspace(6.01, 26, 50):
        p = np.asarray(ref_position(c, t))
        assert abs(np.hypot(p[0] - 0.75, p[1]) - 0.75) < 1e-12 and p[2] == -0.8
    v = np.asarray(ref_eval(c, 7.0).vel)
    np.testing.assert_allclose(np.linalg.norm(v[:2]), 0.75 * 2 * np.pi / 5, rtol=1e-12)


def test_step_is_constant():
    r = ref_eval(Reference.step(), 3.0)
    np.testing.assert_array_equal(r.pos, [10, 10, -5])
    np.testing.assert_array_equal(r.vel, 0.0)


@pytest.mark.parametrize("kind", ["step", "figure8", "circle"])
def test_hand_derivatives_match_autodiff(kind):
    # ref_eval differentiates Eq. (69)/(70) by hand; nested forward-mode autodiff of the position
    # is the independent check. Both are float64 closed forms: 1e-12 absolute (jerk up to ~1).
    ref = getattr(Reference, kind)()
    for t in [0.0, 0.5, 2.0, 3.9, 4.0, 4.0 + 1e-9, 5.5, 6.0, 6.0 + 1e-9, 9.1, 17.3]:
        a, b = ref_eval(ref, t), ref_eval_autodiff(ref, t)
        for f in ("pos", "vel", "acc", "jerk", "snap", "yaw_rate"):
            np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), atol=TOL,
                                       err_msg=f"{kind} {f} at t={t}")


# ---- user-defined references and waypoints -----------------------------------------------------

def figure8_fn(p, t):
    """Eq. (69) written as a user would, with its shape numbers as a params dict."""
    tau = t - p["ts"]
    after = t > p["ts"]
    x = jnp.where(after, p["a"] - p["a"] * jnp.cos(2 * jnp.pi * tau / p["Tx"]), 0.0 * t)
    y = jnp.where(after, p["b"] * jnp.sin(2 * jnp.pi * tau / p["Ty"]), 0.0 * t)
    return jnp.stack([x, y, -p["h"] * (1 - jnp.exp(-p["r"] * t))])


FIG8 = dict(h=4.0, r=0.3, ts=4.0, a=8.0, Tx=12.0, b=4.0, Ty=6.0)


@pytest.mark.parametrize("t", [0.0, 2.0, 4.0, 5.0, 13.9])
def test_from_fn_derivatives_equal_the_built_in(t):
    """Nested forward-mode autodiff of a user's function gives the hand-derived derivatives of
    the built-in figure-eight (both exact; float64 round-off of a few sines: 1e-12)."""
    a, b = ref_eval(Reference.from_fn(figure8_fn, FIG8), t), ref_eval(Reference.figure8(), t)
    for f in ("pos", "vel", "acc", "jerk", "snap"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-12)


def test_from_fn_rollout_equals_the_built_in_and_does_not_recompile():
    """Case 2 flown with the figure-eight defined through from_fn: the same rollout as the
    built-in reference to round-off (the two references agree to 1e-15 and the observers' sign
    amplifies round-off to ~1e-9 m in 6 s); new parameter values of the same shapes reuse the
    compiled program; the yaw rate may be a function of time."""
    cfg = ftcjax.SimConfig(dt=2e-3, duration=6.0, log_every=50)
    sc = ftcjax.Scenario.case2()
    a = ftcjax.rollout(cfg, ftcjax.Gains.paper(), sc)
    ref = Reference.from_fn(figure8_fn, FIG8)
    b = ftcjax.rollout(cfg, ftcjax.Gains.paper(), sc.replace(ref=ref))
    assert float(jnp.max(jnp.abs(a.state.pos_w - b.state.pos_w))) < 1e-6
    n = _rollout_jit._cache_size()
    c = ftcjax.rollout(cfg, ftcjax.Gains.paper(), sc.replace(ref=Reference.from_fn(figure8_fn, dict(FIG8, a=6.0))))
    assert _rollout_jit._cache_size() == n
    assert float(jnp.max(jnp.abs(c.ref_pos[-1] - b.ref_pos[-1]))) > 0.1
    spin = Reference.from_fn(figure8_fn, FIG8, yaw_rate=lambda p, t: 0.1 * jnp.sin(t))
    assert abs(float(ref_eval(spin, 1.0).yaw_rate) - 0.1 * np.sin(1.0)) < 1e-15


def test_from_fn_params_vary_per_sample():
    """A batch whose reference params differ per sample (the same function): vmapped like any
    leaf; sample i's rollout equals the single rollout with sample i's params."""
    cfg = ftcjax.SimConfig(dt=2e-3, duration=1.0, log_every=50)
    base = ftcjax.Scenario.case1()
    refs = [
        Reference.from_fn(lambda p, t: p["c"] + 0.0 * t, dict(c=jnp.asarray([float(i), 0.0, -1.0]))) for i in range(2)
    ]
    fn = refs[0].fn
    refs = [r.replace(fn=fn) for r in refs]
    batch = ftcjax.stack([base.replace(ref=r) for r in refs])
    logs = ftcjax.rollout_batch(cfg, ftcjax.Gains.paper(), batch, micro_batch=0, shard=False)
    one = ftcjax.rollout(cfg, ftcjax.Gains.paper(), base.replace(ref=refs[1]))
    np.testing.assert_allclose(np.asarray(logs.ref_pos[1, -1]), [1.0, 0.0, -1.0], atol=0)
    np.testing.assert_allclose(np.asarray(logs.state.pos_w[1]), np.asarray(one.state.pos_w), atol=1e-9)


def test_from_fn_refuses_bad_functions():
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        Reference.from_fn(lambda p, t: jnp.zeros(2) + t, None)
    with pytest.raises(TypeError, match="callable"):
        Reference.from_fn(3.0)
    with pytest.raises(ValueError, match="scalar"):
        Reference.from_fn(figure8_fn, FIG8, yaw_rate=lambda p, t: jnp.zeros(3))


def test_waypoints_pass_through_with_continuous_derivatives():
    """Minimum snap through 5 timed waypoints: exact at every waypoint, at rest at both ends, and
    position to jerk continuous at the interior waypoints (one-sided values 1e-7 s apart differ by
    at most (next derivative) x 2e-7 plus round-off: 1e-5 relative to each derivative's scale);
    the derivatives equal autodiff of the position to 1e-9."""
    times = np.array([0.0, 1.5, 3.0, 5.0, 6.0])
    pts = np.array([[0, 0, 0], [2, 1, -1], [3, -1, -2], [5, 0, -2], [5, 2, -1.0]])
    r = Reference.waypoints(times, pts)
    for t, p in zip(times, pts, strict=True):
        np.testing.assert_allclose(ref_eval(r, t).pos, p, atol=1e-9)
    for t in (times[0], times[-1]):
        s = ref_eval(r, t)
        for f in ("vel", "acc", "jerk"):
            np.testing.assert_allclose(getattr(s, f), 0.0, atol=1e-9)
    d = 1e-7
    for t in times[1:-1]:
        lo, hi = ref_eval(r, t - d), ref_eval(r, t + d)
        for f in ("pos", "vel", "acc", "jerk", "snap"):
            scale = max(1.0, float(np.max(np.abs(np.asarray(getattr(lo, f))))))
            assert float(np.max(np.abs(np.asarray(getattr(lo, f)) - np.asarray(getattr(hi, f))))) < 1e-5 * scale, (t, f)
    for t in (0.7, 2.2, 4.1, 5.9):
        a, b = ref_eval(r, t), ref_eval_autodiff(r, t)
        for f in ("vel", "acc", "jerk", "snap"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-9)
    with pytest.raises(ValueError, match="increasing"):
        Reference.waypoints([0.0, 1.0, 1.0], np.zeros((3, 3)))
