"""ftcjax.stability: the gain conditions of Eq. (52) and (62) can hold, can fail, name what fails,
are differentiable, and agree with simulation where their hypotheses hold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from ftcjax import stability as st

HOVER = st.StabilityBounds.near_hover()

# A gain set every condition holds for under the near-hover bounds: the output of
# st.nearest_feasible(Gains.paper(), near_hover, target=0.05), rounded (rounding keeps every margin
# positive; test_feasible_base checks it).
FEASIBLE = dict(K_P=1.0145, K_V=5.1457, K_q=6.6339, K_omega=40.008, K_Vf=8.6873, K_gamma=26.901,
                K_omegaf=20.391, K_chit=1.6951, K_chitf=0.15359, K_chiM=1.5752, K_chiMf=0.15051)


def feasible():
    return ftcjax.Gains.paper().replace(**{k: jnp.asarray(v) for k, v in FEASIBLE.items()})


@pytest.fixture(scope="module")
def paper_report():
    return st.check(ftcjax.Gains.paper())


def test_paper_gains_report(paper_report):
    """Section V gains under the full-envelope bounds: every margin is computed and finite, and the
    known failures (docs/stability.md section 6) are named."""
    r = paper_report
    assert not r.ok and not bool(r)
    for s in st.STATES:
        for k in st.INNER + st.OUTER:
            assert np.isfinite(r.margins[s][k])
    # The K_q^2 term of dot(omega_d) against K_omegaf (inner loop) and the C_U K_Vf^2 term of
    # dot(R_3d) against K_gamma (outer loop) fail in either state.
    for name in ("C_qv[unsaturated]", "C_omega_f[unsaturated]", "C_gamma_e[unsaturated]",
                 "C_xi[saturating]", "C_xi_t[saturating]"):
        assert name in r.failing
    assert all(r.margins["saturating"][k] > 0 for k in st.OBSERVER)
    text = str(r)
    assert "C_qv" in text and "FAILS" in text


def test_feasible_base():
    r = st.check(feasible(), HOVER)
    assert r.ok, r.failing
    assert min(r.loops.values()) > 0.04  # found with target 0.05; rounding costs < 0.01


@pytest.mark.parametrize("name, value, condition", [
    ("K_q", 40.0, "C_qv"), ("K_omegaf", 0.5, "C_omega_f"), ("K_omega", 0.5, "C_omega_e"),
    ("K_chiM", 0.05, "C_xi"), ("K_P", 0.05, "C_Pe"), ("K_Vf", 0.3, "C_Vef"), ("K_V", 0.2, "C_Ve"),
    ("K_chit", 0.05, "C_xi_t"), ("K_gamma", 0.5, "C_gamma_e"),
])
def test_each_condition_can_fail(name, value, condition):
    """From a feasible set, one gain moved far enough breaks its condition and the report names it."""
    r = st.check(feasible().replace(**{name: jnp.asarray(value)}), HOVER)
    assert not r.ok
    assert any(f.startswith(condition + "[") for f in r.failing), r.failing


def test_observer_and_exponent_conditions_can_fail():
    r = st.check(feasible(), st.StabilityBounds.near_hover(c_dF=5.0))  # K_2d = 8 < 2 c_dF
    assert "obs_F_k2" in r.failing and "obs_M_k2" not in r.failing
    # alpha1 = 1 (BS) is allowed and holds its exponent conditions; alpha1 <= 2/3 makes alpha3 <= 0
    # (Eq. 33 singular), which Gains rejects at the boundary.
    m = st.margins(feasible().replace(alpha1=jnp.asarray(1.0)), HOVER)
    assert m["alpha1<=1"] == 0.0 and m["alpha3>0"] == 1.0
    with pytest.raises(ValueError, match="alpha3"):
        st.margins(feasible().replace(alpha1=jnp.asarray(0.6)))


@pytest.mark.parametrize("name, cond, loop", [("K_omega", "C_omega_e", "inner"),
                                               ("K_omegaf", "C_omega_f", "inner"),
                                               ("K_gamma", "C_gamma_e", "outer"),
                                               ("K_chiM", "C_xi", "inner"),
                                               ("K_chit", "C_xi_t", "outer")])
def test_linear_gains_do_not_lower_their_margin(name, cond, loop):
    """Gains that enter their condition linearly (K_omega, K_omegaf, K_gamma, the ratio
    K_chi/K_chi,f via K_chi): raising them never lowers that margin nor its loop's max-min.
    Tolerance 2e-3: the max-min is solved to a soft-min temperature of 1e-3."""
    base = feasible()
    vals = float(getattr(base, name)) * np.array([0.5, 1.0, 2.0, 4.0])
    cs, ls = [], []
    for v in vals:
        m = st.margins(base.replace(**{name: jnp.asarray(v)}), HOVER)
        cs.append(float(m[cond + "/gain"]))
        ls.append(float(m[loop + "_smallest"]))
    assert np.all(np.diff(ls) >= -2e-3), ls
    assert np.all(np.diff(cs) >= -2e-3), cs


def test_squared_gain_is_not_monotone():
    """K_q enters C_qv once linearly and once squared (via dot(omega_d)): from the feasible base,
    raising K_q ninefold lowers C_qv and breaks the inner loop - the reason monotonicity is never
    assumed."""
    base = feasible()
    lo, hi = (st.margins(base.replace(K_q=jnp.asarray(k)), HOVER) for k in (6.6339, 60.0))
    assert float(hi["C_qv"]) < float(lo["C_qv"])
    assert float(hi["inner_smallest"]) < 0 < float(lo["inner_smallest"])


def test_weights_are_shared_within_a_loop():
    """One weight per cross term: C_qv and C_omega_e use the same weight w1, so their gammas obey
    Young's exact trade-off gamma_omegae1 = a/(1+a) (w1)^(-1/a) for the w1 that gives gamma_q1."""
    m = st.margins(feasible(), HOVER)
    a = 0.9
    w = np.asarray(m["inner_weights"])
    assert np.isclose(m["inner:gamma_q1"], (w[0] + w[1]) / (1 + a), rtol=1e-12)
    assert np.isclose(m["inner:gamma_omegaf1"], a / (1 + a) * w[1] ** (-1 / a), rtol=1e-12)


def test_grad_smallest_margin_matches_finite_differences():
    """Danskin: the weights are a stop-gradient argmax, so grad of the smooth max-min equals its
    total derivative. Central differences with h = 1e-5 relative (float64): truncation ~1e-10,
    the inner Newton solve's residual ~1e-12; relative tolerance 1e-4."""
    names = ("K_P", "K_V", "K_q", "K_omega", "K_Vf", "K_gamma", "K_omegaf", "K_chit", "K_chiMf")
    base = feasible()

    def f(x):
        return st.smallest_margin(base.replace(**{n: x[i] for i, n in enumerate(names)}), HOVER)

    x0 = jnp.asarray([float(getattr(base, n)) for n in names])
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    assert np.all(np.isfinite(g))
    fj = jax.jit(f)
    fd = np.array([(float(fj(x0.at[i].add(1e-5 * x0[i]))) - float(fj(x0.at[i].add(-1e-5 * x0[i])))) / (2e-5 * float(x0[i]))
                   for i in range(len(names))])
    scale = np.max(np.abs(fd))
    assert np.allclose(g, fd, rtol=1e-4, atol=1e-4 * scale), (g, fd)
    assert scale > 0


def test_grad_finite_at_paper_gains_float32():
    g = jax.grad(lambda k: st.smallest_margin(ftcjax.Gains.paper(jnp.float32).replace(K_q=k)))(jnp.float32(15.0))
    assert np.isfinite(float(g))


def test_bad_inputs():
    with pytest.raises(ValueError, match="alpha1"):
        st.margins(ftcjax.Gains.paper().replace(alpha1=jnp.asarray(1.2)))
    with pytest.raises(ValueError, match="state"):
        st.margins(ftcjax.Gains.paper(), state="sat")
    with pytest.raises(ValueError, match="C_U"):
        st.margins(ftcjax.Gains.paper(), st.StabilityBounds.near_hover().replace(C_U=jnp.asarray(-1.0)))
    with pytest.raises(ValueError, match="shape"):
        st.margins(ftcjax.Gains.paper().replace(K_P=jnp.ones(3)))
    with pytest.raises(ValueError, match="f_chi_t_sign"):
        st.check(ftcjax.Gains.paper(), f_chi_t_sign=0)
    with pytest.raises(ValueError, match="target"):
        st.nearest_feasible(ftcjax.Gains.paper(), target=2.0)


def test_printed_sign_is_reported():
    r = st.check(feasible(), HOVER, f_chi_t_sign=1)
    assert not r.ok and "f_chi_t_sign=+1[saturating]" in r.failing


def test_theory_meets_simulation():
    """Gain sets drawn log-normally (spread 0.35) around the feasible base, kept where every margin
    is positive, all converge (|P_e| < 1 cm over the last second of 10 s) on the closed loop the
    proofs assume (exact coefficients, no motor lag, no disturbance, no saturation)."""
    from experiments.stability_map import random_check
    r = random_check(feasible(), 6, "near_hover", jnp.float64, seed=1)
    assert r["n_feasible"] == 6
    assert r["n_converged"] == 6, r["counterexamples"]


def test_nearest_feasible_restores():
    """Breaking the inner loop by a large K_q, the search restores it by moving K_q and K_omegaf
    only (the outer loop is untouched and already feasible)."""
    g, info = st.nearest_feasible(feasible().replace(K_q=jnp.asarray(12.0)), HOVER, target=0.02,
                                  free=("K_q", "K_omegaf"))
    assert info["feasible"] and st.check(g, HOVER).ok
    assert info["ratio"]["K_q"] < 1.0 or info["ratio"]["K_omegaf"] > 1.0
