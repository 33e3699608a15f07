"""Reference derivatives (forward-mode autodiff) against hand-derived closed forms."""
import jax.numpy as jnp
import numpy as np
import pytest

from ftcjax.references import Reference, ref_eval, ref_position

TOL = 1e-12  # both sides are closed forms evaluated in float64


@pytest.mark.parametrize("t", [5.0, 7.3, 13.9, 27.0])
def test_figure8_derivatives(t):
    r = ref_eval(Reference.figure8(), t)
    w1, w2 = 2 * np.pi / 12, 2 * np.pi / 6
    tau = t - 4
    np.testing.assert_allclose(r.pos, [8 - 8 * np.cos(w1 * tau), 4 * np.sin(w2 * tau), -4 * (1 - np.exp(-0.3 * t))], atol=TOL)
    np.testing.assert_allclose(r.vel, [8 * w1 * np.sin(w1 * tau), 4 * w2 * np.cos(w2 * tau), -1.2 * np.exp(-0.3 * t)], atol=TOL)
    np.testing.assert_allclose(r.acc, [8 * w1 ** 2 * np.cos(w1 * tau), -4 * w2 ** 2 * np.sin(w2 * tau), 0.36 * np.exp(-0.3 * t)], atol=TOL)
    np.testing.assert_allclose(r.jerk, [-8 * w1 ** 3 * np.sin(w1 * tau), -4 * w2 ** 3 * np.cos(w2 * tau), -0.108 * np.exp(-0.3 * t)], atol=TOL)


def test_figure8_take_off_and_switch():
    r = ref_eval(Reference.figure8(), 2.0)
    np.testing.assert_allclose(r.vel[:2], 0.0)
    # continuity of position at 4 s; the y velocity jumps from 0 to 4 * 4 pi / 12 (equations.md)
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
    from ftcjax.references import ref_eval_autodiff
    ref = getattr(Reference, kind)()
    for t in [0.0, 0.5, 2.0, 3.9, 4.0, 4.0 + 1e-9, 5.5, 6.0, 6.0 + 1e-9, 9.1, 17.3]:
        a, b = ref_eval(ref, t), ref_eval_autodiff(ref, t)
        for f in ("pos", "vel", "acc", "jerk", "yaw_rate"):
            np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), atol=TOL,
                                       err_msg=f"{kind} {f} at t={t}")
