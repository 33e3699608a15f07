"""ftcjax.stability: the gain conditions of Eq. (52) and (62) can hold, can fail, name what fails,
are differentiable, and agree with simulation where their hypotheses hold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftcjax
from experiments.stability_map import random_check
from ftcjax import stability as st
from ftcjax.stability.solver import relative, softmin, solve_weights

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
    """Section V gains under the full-envelope bounds: every margin is computed and finite; the
    verdict is the unsaturated state's; what fails is the outer loop (the C_U K_V^2, C_U K_Vf^2
    terms of dot(R_3d) against K_gamma, docs/stability.md 6), named; the inner loop holds; the
    saturating state is reported beside the verdict."""
    r = paper_report
    assert not r.ok and not bool(r)
    for s in st.STATES:
        for k in st.INNER + st.OUTER:
            assert np.isfinite(r.margins[s][k])
    assert r.loops["inner[unsaturated]"] > 0 > r.loops["outer[unsaturated]"]
    assert r.failing and all(f.endswith("[unsaturated]") and f[:-len("[unsaturated]")] in st.OUTER
                             for f in r.failing)
    assert "C_gamma_e[unsaturated]" in r.failing
    assert not r.saturating_ok and "C_xi[saturating]" in r.saturating_failing
    assert all(r.margins["unsaturated"][k] > 0 for k in st.OBSERVER)
    text = str(r)
    assert "C_qv" in text and "FAILS" in text and "saturating state" in text


def test_paper_gains_by_bound_set():
    """The verdicts of docs/stability.md 6: the paper's gains hold every unsaturated-state condition
    at the hover point, and the outer loop fails over the +-20 % band and the full envelope (whose
    bounds are larger: F_max 11.8 and 20 against 9.81, C_U 0.127 and 1 against 0.102)."""
    g = ftcjax.Gains.paper()
    assert st.check(g, HOVER).ok
    for name in ("band20", "full_envelope"):
        r = st.check(g, st.StabilityBounds.named(name, g))
        assert not r.ok and r.loops["inner[unsaturated]"] > 0 > r.loops["outer[unsaturated]"]


def test_feasible_base():
    r = st.check(feasible(), HOVER)
    assert r.ok, r.failing
    assert min(r.loops.values()) > 0.04  # found with target 0.05; rounding costs < 0.01


@pytest.fixture(scope="module")
def thresholds():
    """Every crossing of each loop's max-min margin along one gain, from the feasible base."""
    inner = st.feasible_intervals(feasible(), ("K_q", "K_omegaf", "K_omega", "K_chiM"), "inner", HOVER, span=1e4)
    outer = st.feasible_intervals(feasible(), ("K_P", "K_Vf", "K_V", "K_chit", "K_gamma"), "outer", HOVER)
    return {**inner, **outer}


@pytest.mark.xdist_group("thresholds")  # one worker builds the module fixture
@pytest.mark.parametrize("name, condition", [
    ("K_q", "C_qv"), ("K_omegaf", "C_omega_f"), ("K_omega", "C_omega_e"), ("K_chiM", "C_xi"),
    ("K_P", "C_Pe"), ("K_Vf", "C_Vef"), ("K_V", "C_Ve"), ("K_chit", "C_xi_t"), ("K_gamma", "C_gamma_e"),
])
def test_each_condition_can_fail(thresholds, name, condition):
    """From a feasible set, each gain moved 5 % past a threshold of its loop (found by
    ``feasible_intervals``, not hard-coded) breaks the loop, and the report names the condition
    the gain leads; 5 % on the feasible side of the threshold, the check passes."""
    r = thresholds[name]
    assert r["feasible_at_value"] and r["thresholds"], r
    (lo, hi), = r["intervals"]           # one feasible interval around the base value
    named = False
    for edge, out in ((lo, 0.95), (hi, 1.05)):
        if edge is None:
            continue
        bad = st.check(feasible().replace(**{name: jnp.asarray(edge * out)}), HOVER)
        good = st.check(feasible().replace(**{name: jnp.asarray(edge / out)}), HOVER)
        assert not bad.ok and good.ok
        named |= condition + "[unsaturated]" in bad.failing
    assert named, (name, r)


def test_intervals_run_one_program_whatever_the_crossing_count():
    """The scan, the value at the gains and every bisection (one row per crossing, a count that
    differs from gain to gain) are padded to one row count, so a call compiles one program:
    counted in the jitted margin scan's own cache, not timed."""
    from ftcjax.stability import search  # noqa: PLC0415  (the module's private program)
    before = search._scan_margins._cache_size()
    r = st.feasible_intervals(feasible(), "K_q", "inner", HOVER, span=1e4, n=5, bisect=3)["K_q"]
    assert r["thresholds"] and r["feasible_at_value"], r        # bisections ran, at the value it holds
    assert search._scan_margins._cache_size() - before <= 1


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
    """One Young weight per cross term, shared by the two conditions it feeds, and charges scaled by
    the ratio of the Lyapunov part weights: with w_1, w_2 the weights of q_v.omega_e, q_v.omega_ef,
    gamma_q1 = (w_1 + w_2)/(1 + a) and gamma_omegaf1 = (lambda_q/lambda_omega_f) a/(1+a) w_2^(-1/a)."""
    m = st.margins(feasible(), HOVER)
    a = 0.9
    w = np.asarray(m["inner_young_weights"])
    lam = np.asarray(m["inner_part_weights"])   # (q, omega_f, omega_e+xi_M), the first fixed to 1
    assert lam[0] == 1.0
    assert np.isclose(m["inner:gamma_q1"], (w[0] + w[1]) / (1 + a), rtol=1e-12)
    assert np.isclose(m["inner:gamma_omegaf1"], lam[0] / lam[1] * a / (1 + a) * w[1] ** (-1 / a), rtol=1e-12)


def test_weights_are_the_max_min():
    """The solved log-weights maximise the smooth minimum: the objective is concave along random
    lines (midpoint >= mean of the ends, up to round-off), and no random perturbation of the
    solution raises it by more than the solver's tolerance (1e-6 of a relative margin)."""
    rng = np.random.default_rng(3)
    for gains, b in ((ftcjax.Gains.paper(), HOVER), (feasible(), st.StabilityBounds.named("band20"))):
        for loop in st.LOOPS.values():
            f = jax.jit(lambda z, loop=loop, gains=gains, b=b: softmin(relative(loop, gains, b, z, False)))
            z = solve_weights(loop, gains, b, False)
            f0 = float(f(z))
            for _ in range(20):
                d = jnp.asarray(rng.standard_normal(z.shape)) * 10 ** rng.uniform(-3, -1)
                assert float(f(z + d)) <= f0 + 1e-6
                z1 = z + 10 * d
                assert float(f(0.5 * (z + z1))) >= 0.5 * (float(f(z)) + float(f(z1))) - 1e-9


def test_margins_fall_as_the_bounds_grow():
    """Larger F_max or C_U only add to the gammas, so no loop's max-min margin rises (near hover,
    +-20 % band, full envelope are nested)."""
    g = ftcjax.Gains.paper()
    vals = [float(st.margins(g, st.StabilityBounds.named(n, g))["outer_smallest"])
            for n in ("near_hover", "band20", "full_envelope")]
    assert vals[0] >= vals[1] >= vals[2], vals
    assert st.StabilityBounds.band(9.81, 9.81).to_dict() == HOVER.to_dict()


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
    fd = np.array(
        [
            (float(fj(x0.at[i].add(1e-5 * x0[i]))) - float(fj(x0.at[i].add(-1e-5 * x0[i])))) / (2e-5 * float(x0[i]))
            for i in range(len(names))
        ]
    )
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
    with pytest.raises(ValueError, match="U_lo"):
        st.StabilityBounds.band(12.0, 8.0)
    with pytest.raises(ValueError, match="U_hi"):
        st.StabilityBounds.band(1.0, float("nan"))
    with pytest.raises(ValueError, match="what"):
        st.feasible_intervals(ftcjax.Gains.paper(), "K_q", "loop")


def test_printed_sign_is_reported():
    r = st.check(feasible(), HOVER, f_chi_t_sign=1)
    assert r.ok and not r.saturating_ok and "f_chi_t_sign=+1[saturating]" in r.saturating_failing


def test_theory_meets_simulation():
    """Gain sets drawn log-normally (spread 0.35) around the feasible base, kept where every margin
    is positive, all converge (|P_e| < 1 cm over the last second of 10 s) on the closed loop the
    proofs assume (exact coefficients, no motor lag, no disturbance, no saturation)."""
    r = random_check(feasible(), 6, "near_hover", jnp.float64, seed=1)
    assert r["n_feasible"] == 6
    assert r["n_converged"] == 6, r["counterexamples"]


def test_nearest_feasible_restores():
    """Breaking the inner loop by a large K_q (above its threshold of about 31), the search restores it
    by moving K_q and K_omegaf
    only (the outer loop is untouched and already feasible)."""
    g, info = st.nearest_feasible(feasible().replace(K_q=jnp.asarray(40.0)), HOVER, target=0.02,
                                  free=("K_q", "K_omegaf"))
    assert info["feasible"] and st.check(g, HOVER).ok
    assert info["ratio"]["K_q"] < 1.0 or info["ratio"]["K_omegaf"] > 1.0


def test_any_whole_percent_band_is_a_named_bound_set_and_the_bands_nest():
    """``bandNN`` is the band (1 -+ NN/100) g: band20 by its general name is the band of its
    definition, widening a band only lowers the smallest margin (the conditions are monotone in
    F_max and C_U), and names outside 1..99 or with a leading zero are refused."""
    g = ftcjax.Gains.paper()
    for name, lo, hi in (("band20", 0.8, 1.2), ("band65", 0.35, 1.65)):
        assert st.StabilityBounds.named(name, g).to_dict() == st.StabilityBounds.band(lo * 9.81, hi * 9.81).to_dict()
    vals = [float(st.smallest_margin(g, st.StabilityBounds.named(f"band{n}", g))) for n in (5, 20, 45, 70, 95)]
    assert all(a >= b for a, b in zip(vals[:-1], vals[1:], strict=True)), vals
    for bad in ("band0", "band100", "band05", "band", "band20x", 20):
        assert not st.is_bound_set(bad)
        if isinstance(bad, str):
            with pytest.raises(ValueError, match="bandNN"):
                st.StabilityBounds.named(bad, g)
    assert all(st.is_bound_set(n) for n in st.BOUND_SETS)


def test_margin_bounds_and_margin_on_are_the_named_set_or_the_gains_own_full_envelope():
    """``margin_bounds``: a band is ``StabilityBounds.named``; the full envelope is None, so that
    the margins read T_bar from the gains they evaluate: at gains whose T_bar differs from the
    paper's, it gives the margins of ``StabilityBounds.full_envelope`` of those gains, not of the
    paper's (exact: the same arithmetic on the same numbers)."""
    g = ftcjax.Gains.paper().replace(T_bar=jnp.asarray(2.0))
    assert st.margin_bounds("band20", g).to_dict() == st.StabilityBounds.named("band20", g).to_dict()
    assert st.margin_bounds("full_envelope", g) is None
    own = float(st.smallest_margin(g, st.StabilityBounds.full_envelope(g)))
    assert float(st.smallest_margin(g, st.margin_bounds("full_envelope", g))) == own
    assert own != float(st.smallest_margin(g, st.StabilityBounds.full_envelope()))
    # margin_on(gains, name) is that margin as a float, for a band and for the full envelope
    assert st.margin_on(g, "full_envelope") == own
    assert st.margin_on(g, "band20") == float(st.smallest_margin(g, st.StabilityBounds.named("band20", g)))
