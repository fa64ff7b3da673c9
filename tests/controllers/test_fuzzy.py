"""Fuzzy controller: inference against scikit-fuzzy and scipy quadrature, controller structure.

The references build the same sets with scikit-fuzzy's own generators (``trimf``, ``trapmf``) and
run its Mamdani engine (``skfuzzy.control``), or integrate the clipped sets with ``scipy``; none
reuses the formulas under test.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.integrate as si

skfuzzy = pytest.importorskip("skfuzzy")
from skfuzzy import control as fctl  # noqa: E402

from studio.controllers.base import ControlContext, Controller  # noqa: E402
from studio.controllers.fuzzy import FuzzyController, fuzzy_inference  # noqa: E402
from studio.errors import DesignError  # noqa: E402

IN = ("NL", "NM", "Z", "PM", "PL")
OUT = ("nve", "nmed", "zero", "pmed", "pve")
CTX = ControlContext(Ts_s=1e-4, u_min_V=-30.0, u_max_V=130.0)


# -- independent reference ---------------------------------------------------------------
def random_design(rng, symmetric=False):
    """Ordered breakpoints (m) and centres (V) with random spacings."""
    if symmetric:
        e1, e2 = np.sort(rng.uniform(0.2e-6, 5e-6, 2))
        u1, u2 = np.sort(rng.uniform(0.5, 20.0, 2))
        return np.array([-e2, -e1, 0, e1, e2]), np.array([-u2, -u1, 0, u1, u2])
    bp = np.cumsum(rng.uniform(0.2e-6, 3e-6, 5)) - 4e-6
    cs = np.cumsum(rng.uniform(0.5, 10.0, 5)) - 15.0
    return bp, cs


def sk_input_universe(bp):
    span = bp[-1] - bp[0]
    return np.union1d(np.linspace(bp[0] - span, bp[-1] + span, 201), bp)


def sk_input_terms(x, bp):
    """NL/PL shoulders and inner triangles with scikit-fuzzy's generators."""
    lo, hi = x[0] - 1.0, x[-1] + 1.0
    return {
        "NL": skfuzzy.trapmf(x, [lo, lo, bp[0], bp[1]]),
        "NM": skfuzzy.trimf(x, [bp[0], bp[1], bp[2]]),
        "Z": skfuzzy.trimf(x, [bp[1], bp[2], bp[3]]),
        "PM": skfuzzy.trimf(x, [bp[2], bp[3], bp[4]]),
        "PL": skfuzzy.trapmf(x, [bp[3], bp[4], hi, hi]),
    }


def out_feet(cs):
    return np.r_[2 * cs[0] - cs[1], cs, 2 * cs[4] - cs[3]]


def firing(e, bp):
    x = sk_input_universe(bp)
    terms = sk_input_terms(x, bp)
    e = float(np.clip(e, x[0], x[-1]))
    return np.array([skfuzzy.interp_membership(x, terms[k], e) for k in IN])


def kink_universe(cs, w):
    """Output universe holding every corner of the aggregate, so that skfuzzy's trapezoidal
    centroid of the sampled aggregate is exact: set corners, the points where any set reaches
    any firing level, and the crossings of adjacent triangle edges (at half height here)."""
    f = out_feet(cs)
    pts = [np.linspace(f[0], f[-1], 101), f]
    for i in range(5):
        a, c, b = f[i], f[i + 1], f[i + 2]
        for lev in w:
            pts.append([a + lev * (c - a), b - lev * (b - c)])
    for i in range(4):
        pts.append([0.5 * (cs[i] + cs[i + 1])])
    return np.unique(np.concatenate([np.ravel(p) for p in pts]))


def skfuzzy_sim(bp, cs, e, method="centroid"):
    """scikit-fuzzy's Mamdani engine, same sets and the thesis' five rules."""
    w = firing(e, bp)
    xin = sk_input_universe(bp)
    xout = kink_universe(cs, w)
    err = fctl.Antecedent(xin, "e")
    u = fctl.Consequent(xout, "u", defuzzify_method=method)
    for k, mf in sk_input_terms(xin, bp).items():
        err[k] = mf
    f = out_feet(cs)
    for i, k in enumerate(OUT):
        u[k] = skfuzzy.trimf(xout, [f[i], f[i + 1], f[i + 2]])
    rules = [fctl.Rule(err[a], u[b]) for a, b in zip(IN, OUT)]
    sim = fctl.ControlSystemSimulation(fctl.ControlSystem(rules))
    sim.input["e"] = e
    sim.compute()
    return sim, u


def tri(v, a, c, b):
    return np.interp(v, [a, c, b], [0.0, 1.0, 0.0])


def quad_cos(bp, cs, e):
    """Centre of sums by adaptive quadrature of each clipped triangle."""
    w = firing(e, bp)
    f = out_feet(cs)
    num = den = 0.0
    for i in range(5):
        a, c, b = f[i], f[i + 1], f[i + 2]
        mu = lambda v, i=i: min(w[i], tri(v, a, c, b))  # noqa: E731
        pts = [a + w[i] * (c - a), b - w[i] * (b - c)]
        den += si.quad(mu, a, c, points=pts[:1], epsabs=0, epsrel=1e-13)[0]
        den += si.quad(mu, c, b, points=pts[1:], epsabs=0, epsrel=1e-13)[0]
        num += si.quad(lambda v: v * mu(v), a, c, points=pts[:1], epsabs=0, epsrel=1e-13)[0]
        num += si.quad(lambda v: v * mu(v), c, b, points=pts[1:], epsabs=0, epsrel=1e-13)[0]
    return num / den


def sample_errors(bp, n, seed):
    rng = np.random.default_rng(seed)
    span = bp[-1] - bp[0]
    return rng.uniform(bp[0] - 0.3 * span, bp[-1] + 0.3 * span, n)


# -- inference against scikit-fuzzy -------------------------------------------------------
@pytest.mark.parametrize("seed,symmetric", [(1, False), (2, True)])
def test_cog_matches_skfuzzy_control_system(seed, symmetric):
    rng = np.random.default_rng(seed)
    bp, cs = random_design(rng, symmetric)
    scale = np.max(np.abs(cs))
    for e in sample_errors(bp, 200, seed + 10):
        sim, _ = skfuzzy_sim(bp, cs, e)
        ref = sim.output["u"]
        got = fuzzy_inference(float(e), bp, cs, "cog")
        assert abs(got - ref) <= 1e-9 * scale, (e, got, ref)


def test_cog_symbolic_equals_numeric():
    rng = np.random.default_rng(3)
    bp, cs = random_design(rng)
    e = ca.SX.sym("e")
    fun = ca.Function("f", [e], [fuzzy_inference(e, bp, cs)])
    for ev in sample_errors(bp, 50, 4):
        sim, _ = skfuzzy_sim(bp, cs, ev)
        assert abs(float(fun(ev)) - sim.output["u"]) <= 1e-9 * np.max(np.abs(cs))
        assert float(fuzzy_inference(ca.DM(ev), bp, cs)) == pytest.approx(float(fun(ev)), abs=1e-12)


@pytest.mark.parametrize("n_grid", [11, 25, 101])
def test_grid_cog_matches_skfuzzy_defuzz_on_same_grid(n_grid):
    rng = np.random.default_rng(5)
    bp, cs = random_design(rng)
    f = out_feet(cs)
    x = np.linspace(f[0], f[-1], n_grid)
    terms = [skfuzzy.trimf(x, [f[i], f[i + 1], f[i + 2]]) for i in range(5)]
    for e in sample_errors(bp, 200, 6):
        w = firing(e, bp)
        agg = np.zeros_like(x)
        for wi, t in zip(w, terms):
            agg = np.fmax(agg, np.fmin(wi, t))
        ref = skfuzzy.defuzz(x, agg, "centroid")
        got = fuzzy_inference(float(e), bp, cs, "cog", n_grid=n_grid)
        assert abs(got - ref) <= 1e-9 * np.max(np.abs(cs)), (e, got, ref)


def test_grid_cog_converges_to_exact():
    rng = np.random.default_rng(7)
    bp, cs = random_design(rng)
    for e in sample_errors(bp, 20, 8):
        exact = fuzzy_inference(float(e), bp, cs)
        fine = fuzzy_inference(float(e), bp, cs, n_grid=4001)
        assert fine == pytest.approx(exact, abs=1e-5 * np.max(np.abs(cs)))


@pytest.mark.parametrize("seed,symmetric", [(11, False), (12, True)])
def test_mom_matches_skfuzzy_maximiser_interval(seed, symmetric):
    """Mean of maxima = centre of the interval where scikit-fuzzy's aggregate is maximal (its
    'som' and 'lom'); its discrete 'mom' averages universe samples, which are not uniform."""
    rng = np.random.default_rng(seed)
    bp, cs = random_design(rng, symmetric)
    for e in sample_errors(bp, 200, seed + 10):
        sim, u = skfuzzy_sim(bp, cs, e)
        xs, agg, _ = fctl.controlsystem.CrispValueCalculator(u, sim).find_memberships()
        top = xs[agg >= agg.max() - 1e-12]
        ref = 0.5 * (top.min() + top.max())
        got = fuzzy_inference(float(e), bp, cs, "mom")
        assert abs(got - ref) <= 1e-9 * np.max(np.abs(cs)), (e, got, ref)


def test_mom_close_to_skfuzzy_mom_on_fine_uniform_grid():
    rng = np.random.default_rng(13)
    bp, cs = random_design(rng)
    f = out_feet(cs)
    x = np.linspace(f[0], f[-1], 20001)
    terms = [skfuzzy.trimf(x, [f[i], f[i + 1], f[i + 2]]) for i in range(5)]
    for e in sample_errors(bp, 50, 14):
        w = firing(e, bp)
        agg = np.zeros_like(x)
        for wi, t in zip(w, terms):
            agg = np.fmax(agg, np.fmin(wi, t))
        if np.sort(w)[-1] - np.sort(w)[-2] < 1e-3:
            continue  # near the tie the mean of maxima jumps; grid noise decides the side
        ref = skfuzzy.defuzz(x, agg, "mom")
        assert fuzzy_inference(float(e), bp, cs, "mom") == pytest.approx(ref, abs=2 * (x[1] - x[0]))


@pytest.mark.parametrize("seed,symmetric", [(21, False), (22, True)])
def test_centre_of_sums_matches_quadrature(seed, symmetric):
    rng = np.random.default_rng(seed)
    bp, cs = random_design(rng, symmetric)
    for e in sample_errors(bp, 200, seed + 10):
        ref = quad_cos(bp, cs, e)
        got = fuzzy_inference(float(e), bp, cs, "cos")
        assert abs(got - ref) <= 1e-9 * np.max(np.abs(cs)), (e, got, ref)


def test_saturated_error_gives_end_centres():
    bp, cs = random_design(np.random.default_rng(30))
    for m in ("cog", "cos", "mom"):
        assert fuzzy_inference(bp[0] - 1.0, bp, cs, m) == pytest.approx(cs[0], abs=1e-12)
        assert fuzzy_inference(bp[4] + 1.0, bp, cs, m) == pytest.approx(cs[4], abs=1e-12)


def test_zero_area_fallback_is_finite():
    """Degenerate output sets (all centres equal) have zero area: fall back to the Z centre."""
    bp = np.array([-2e-6, -1e-6, 0.0, 1e-6, 2e-6])
    cs = np.full(5, 3.0)
    e = ca.SX.sym("e")
    for m in ("cog", "cos", "mom"):
        fun = ca.Function("f", [e], [fuzzy_inference(e, bp, cs, m)])
        for ev in (-5e-6, -0.5e-6, 0.0, 0.3e-6, 1e-5):
            assert float(fun(ev)) == 3.0


def test_bad_options_raise():
    bp, cs = random_design(np.random.default_rng(31))
    with pytest.raises(DesignError):
        fuzzy_inference(0.0, bp, cs, "bisector")
    with pytest.raises(DesignError):
        fuzzy_inference(0.0, bp, cs, "mom", n_grid=11)
    with pytest.raises(DesignError):
        FuzzyController(CTX, mode="pid")
    with pytest.raises(DesignError):
        FuzzyController(CTX, params={"e_z_m": 1.0})


# -- shape properties ---------------------------------------------------------------------
@pytest.mark.parametrize("method,n_grid", [("cog", None), ("cos", None), ("cog", 25)])
def test_monotone_for_symmetric_design(method, n_grid):
    rng = np.random.default_rng(40)
    e = ca.SX.sym("e")
    for _ in range(5):
        bp, cs = random_design(rng, symmetric=True)
        fun = ca.Function("f", [e], [fuzzy_inference(e, bp, cs, method, n_grid)])
        ev = np.linspace(1.5 * bp[0], 1.5 * bp[4], 4001)
        u = np.array(fun.map(ev.size)(ev)).ravel()
        assert np.all(np.diff(u) >= -1e-12 * np.max(np.abs(cs)))
        assert u[-1] - u[0] > 0


@pytest.mark.parametrize("method,n_grid", [("cog", None), ("cos", None), ("mom", None), ("cog", 25)])
def test_odd_symmetry(method, n_grid):
    rng = np.random.default_rng(41)
    for _ in range(5):
        bp, cs = random_design(rng, symmetric=True)
        for ev in sample_errors(bp, 40, 42):
            up = fuzzy_inference(float(ev), bp, cs, method, n_grid)
            um = fuzzy_inference(float(-ev), bp, cs, method, n_grid)
            assert up == pytest.approx(-um, abs=1e-12 * np.max(np.abs(cs)))


# -- controller ---------------------------------------------------------------------------
class GainFeedforward(Controller):
    """Minimal feedforward for the hook: ``u_ff = g r`` with a one-sample memory of r."""

    name = "gain-ff"

    def __init__(self, context, params=None, preview=0):
        self.preview_samples = preview
        super().__init__(context, params)

    def default_params(self):
        return {"g_V_per_m": 5.6e5}

    @property
    def n_state(self):
        return 1

    def _build(self, state, r, y, p):
        return self.p(p, "g_V_per_m") * r, r


def sk_design(ctrl):
    v = dict(zip(ctrl.param_names, ctrl.param_vector()))
    e1, e2 = v["e_pm_m"], v["e_pm_m"] + v["de_pl_m"]
    u1 = v.get("u_pm_V", v.get("udot_pm_V_per_s"))
    u2 = u1 + v.get("du_pl_V", v.get("dudot_pl_V_per_s"))
    return np.array([-e2, -e1, 0, e1, e2]), np.array([-u2, -u1, 0, u1, u2])


def test_controller_absolute_matches_skfuzzy_and_saturates():
    ff = GainFeedforward(CTX)
    ctrl = FuzzyController(CTX, feedforward=ff)
    assert ctrl.name == "fuzzy"
    assert ctrl.param_names == ["e_pm_m", "de_pl_m", "u_pm_V", "du_pl_V", "ki_V_per_m_s", "ff_g_V_per_m"]
    assert ctrl.n_state == 2
    bp, cs = sk_design(ctrl)
    rng = np.random.default_rng(50)
    hit_hi = hit_lo = False
    for _ in range(100):
        r = rng.uniform(-80e-6, 260e-6)
        y = r - rng.uniform(-8e-6, 8e-6)
        u, s = ctrl.step(ctrl.init(), r, y)
        sim, _ = skfuzzy_sim(bp, cs, r - y)
        raw = 5.6e5 * r + sim.output["u"]
        assert u == pytest.approx(np.clip(raw, CTX.u_min_V, CTX.u_max_V), abs=1e-9)
        assert s[0] == r  # feedforward state passes through
        hit_hi |= raw > CTX.u_max_V
        hit_lo |= raw < CTX.u_min_V
    assert hit_hi and hit_lo


def test_conditional_integration():
    ctrl = FuzzyController(CTX, params={"ki_V_per_m_s": 1e8})
    x0 = np.array([10.0])
    # Inside the limits: integrates Ts ki e.
    u, s = ctrl.step(x0, 1e-6, 0.0)
    assert s[0] == pytest.approx(10.0 + CTX.Ts_s * 1e8 * 1e-6)
    # At the upper limit with a positive error: frozen, output clipped.
    hi = np.array([125.0])
    u, s = ctrl.step(hi, 1e-5, 0.0)
    assert s[0] == 125.0 and u == CTX.u_max_V
    # Same state, negative error: unwinds.
    u, s = ctrl.step(hi, -1e-5, 0.0)
    assert s[0] < 125.0
    lo = np.array([-28.0])
    u, s = ctrl.step(lo, -1e-5, 0.0)
    assert s[0] == -28.0 and u == CTX.u_min_V


def test_incremental_mode_accumulates_fuzzy_rate():
    ctrl = FuzzyController(CTX, mode="incremental")
    bp, cs = sk_design(ctrl)
    x = ctrl.init()
    acc = 0.0
    for e in sample_errors(bp, 30, 60):
        sim, _ = skfuzzy_sim(bp, cs, e)
        acc += CTX.Ts_s * sim.output["u"]
        u, x = ctrl.step(x, float(e), 0.0)
        assert x[-1] == pytest.approx(acc, abs=1e-12)
        assert u == pytest.approx(acc, abs=1e-12)


def test_preview_feedforward_delays_reference_for_the_error():
    ff = GainFeedforward(CTX, params={"g_V_per_m": 0.0}, preview=2)
    ctrl = FuzzyController(CTX, feedforward=ff)
    assert ctrl.preview_samples == 2 and ctrl.n_state == 1 + 2 + 1
    bp, cs = sk_design(ctrl)
    refs = [1e-6, 3e-6, -2e-6, 0.5e-6, 4e-6]
    x = ctrl.init()
    for k, r in enumerate(refs):
        u, x = ctrl.step(x, r, 0.0)
        r_now = refs[k - 2] if k >= 2 else 0.0
        sim, _ = skfuzzy_sim(bp, cs, r_now)
        assert u == pytest.approx(sim.output["u"], abs=1e-9)


def test_any_positive_parameters_give_ordered_design():
    ctrl = FuzzyController(CTX)
    rng = np.random.default_rng(70)
    bounds = ctrl.tunable()
    for _ in range(100):
        p = ctrl.param_vector({k: np.exp(rng.uniform(np.log(max(lo, 1e-12)), np.log(hi)))
                               for k, (lo, hi) in bounds.items()})
        bp, cs = ctrl.design(p)
        assert np.all(np.diff(bp) > 0) and np.all(np.diff(cs) > 0)
        u, _ = ctrl.step(ctrl.init(), 1e-6, 0.0, p)
        assert np.isfinite(u)


@pytest.mark.parametrize("kw", [{}, {"defuzzify": "cos"}, {"n_grid": 25}, {"mode": "incremental"}])
def test_gradient_wrt_p_matches_finite_differences(kw):
    ff = GainFeedforward(CTX, params={"g_V_per_m": 1e5})
    ctrl = FuzzyController(CTX, feedforward=ff, params={"ki_V_per_m_s": 3e7}, **kw)
    f = ctrl.function()
    p_sym = ca.SX.sym("p", len(ctrl.param_names))
    st = ca.SX.sym("s", ctrl.n_state)
    r, y = ca.SX.sym("r"), ca.SX.sym("y")
    u, sn = f(st, r, y, p_sym)
    jac = ca.Function("j", [st, r, y, p_sym], [ca.jacobian(ca.vertcat(u, sn), p_sym)])
    rng = np.random.default_rng(80)
    p0 = ctrl.param_vector()
    for _ in range(20):
        p = p0 * rng.uniform(0.7, 1.3, p0.size)
        s0 = np.array([0.0, rng.uniform(-1.0, 1.0)])
        rv = rng.uniform(1e-6, 20e-6)
        yv = rv - rng.uniform(-6e-6, 6e-6)
        J = np.array(jac(s0, rv, yv, p))
        for j in range(p.size):
            h = 1e-6 * abs(p[j])
            pp, pm = p.copy(), p.copy()
            pp[j] += h
            pm[j] -= h
            up, sp = f(s0, rv, yv, pp)
            um, sm = f(s0, rv, yv, pm)
            fd = (np.r_[float(up), np.array(sp).ravel()] - np.r_[float(um), np.array(sm).ravel()]) / (2 * h)
            scale = np.abs(J[:, j]) + np.abs(fd) + 1e-12
            assert np.all(np.abs(J[:, j] - fd) <= 1e-5 * scale + 1e-9), (kw, j, J[:, j], fd)


def test_step_fits_the_dsp_budget():
    """The exact centroid keeps the step well below ~1500 operations (a sampled universe would
    need n_grid of about 25 to stay under it)."""
    assert FuzzyController(CTX).function().n_instructions() < 1500
    assert FuzzyController(CTX, n_grid=25).function().n_instructions() < 1500
