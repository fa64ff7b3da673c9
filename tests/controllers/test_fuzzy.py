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

# scikit-fuzzy 0.5 calls np.maximum with an output argument positionally.
pytestmark = pytest.mark.filterwarnings("ignore:Passing more than 2 positional:DeprecationWarning")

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


def half_widths(cs, given=None):
    """Symmetric output triangles reaching at most the nearer neighbouring centre."""
    d = np.diff(cs)
    near = np.r_[d[0], np.minimum(d[:-1], d[1:]), d[-1]]
    return near if given is None else np.minimum(given, near)


def out_terms(x, cs, given=None):
    h = half_widths(cs, given)
    return [skfuzzy.trimf(x, [c - hi, c, c + hi]) for c, hi in zip(cs, h)]


def out_universe_ends(cs, given=None):
    h = half_widths(cs, given)
    return cs[0] - h[0], cs[-1] + h[-1]


def firing(e, bp):
    x = sk_input_universe(bp)
    terms = sk_input_terms(x, bp)
    e = float(np.clip(e, x[0], x[-1]))
    return np.array([skfuzzy.interp_membership(x, terms[k], e) for k in IN])


def kink_universe(cs, w, given=None):
    """Output universe holding every corner of the aggregate, so that skfuzzy's trapezoidal
    centroid of the sampled aggregate is exact: set corners, the points where any set reaches
    any firing level, and the crossings of facing edges of adjacent sets."""
    h = half_widths(cs, given)
    lo, hi = out_universe_ends(cs, given)
    pts = [np.linspace(lo, hi, 101), cs - h, cs, cs + h]
    for lev in w:
        pts += [cs - h * (1 - lev), cs + h * (1 - lev)]
    for i in range(4):
        # falling edge (c_i + h_i - v) / h_i meets rising edge (v - c_{i+1} + h_{i+1}) / h_{i+1}
        q1, q2 = cs[i] + h[i], cs[i + 1] - h[i + 1]
        pts.append([(q1 * h[i + 1] + q2 * h[i]) / (h[i] + h[i + 1])])
    x = np.unique(np.concatenate([np.ravel(p) for p in pts]))
    return x[(x >= lo) & (x <= hi)]


def skfuzzy_sim(bp, cs, e, method="centroid", given=None):
    """scikit-fuzzy's Mamdani engine, same sets and the thesis' five rules."""
    w = firing(e, bp)
    xin = sk_input_universe(bp)
    xout = kink_universe(cs, w, given)
    err = fctl.Antecedent(xin, "e")
    u = fctl.Consequent(xout, "u", defuzzify_method=method)
    for k, mf in sk_input_terms(xin, bp).items():
        err[k] = mf
    for k, mf in zip(OUT, out_terms(xout, cs, given)):
        u[k] = mf
    rules = [fctl.Rule(err[a], u[b]) for a, b in zip(IN, OUT)]
    sim = fctl.ControlSystemSimulation(fctl.ControlSystem(rules))
    sim.input["e"] = e
    sim.compute()
    return sim, u


def quad_cos(bp, cs, e):
    """Centre of sums by adaptive quadrature of each clipped triangle."""
    w = firing(e, bp)
    h = half_widths(cs)
    num = den = 0.0
    for wi, c, hi in zip(w, cs, h):
        if wi == 0:
            continue
        mu = lambda v, wi=wi, c=c, hi=hi: min(wi, np.interp(v, [c - hi, c, c + hi], [0, 1, 0]))  # noqa: E731
        # Split at the corners so that each piece is linear and the quadrature converges at once.
        knots = [c - hi, c - hi * (1 - wi), c, c + hi * (1 - wi), c + hi]
        for a, b in zip(knots[:-1], knots[1:]):
            den += si.quad(mu, a, b, epsabs=0, epsrel=1e-12)[0]
            num += si.quad(lambda v: v * mu(v), a, b, epsabs=0, epsrel=1e-12)[0]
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


def test_cog_with_given_half_widths_matches_skfuzzy():
    """Narrower output sets (gaps between them) and an over-wide one, clipped to its neighbour."""
    rng = np.random.default_rng(9)
    bp, cs = random_design(rng)
    near = half_widths(cs)
    given = near * np.array([0.5, 0.3, 1.0, 0.7, 3.0])
    for e in sample_errors(bp, 100, 10):
        sim, _ = skfuzzy_sim(bp, cs, e, given=given)
        got = fuzzy_inference(float(e), bp, cs, "cog", half_widths=given)
        assert abs(got - sim.output["u"]) <= 1e-9 * np.max(np.abs(cs)), (e, got)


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
    x = np.linspace(*out_universe_ends(cs), n_grid)
    terms = out_terms(x, cs)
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
        fine = fuzzy_inference(float(e), bp, cs, n_grid=801)
        assert fine == pytest.approx(exact, abs=2e-4 * np.max(np.abs(cs)))


@pytest.mark.parametrize("seed,symmetric", [(11, False), (12, True)])
def test_mom_matches_skfuzzy_maximiser_set(seed, symmetric):
    """Mean of maxima = centroid of the set where scikit-fuzzy's aggregate is maximal (the
    continuous limit of its 'mom', which averages universe samples, here not uniform)."""
    rng = np.random.default_rng(seed)
    bp, cs = random_design(rng, symmetric)
    for e in sample_errors(bp, 200, seed + 10):
        sim, u = skfuzzy_sim(bp, cs, e)
        xs, agg, _ = fctl.controlsystem.CrispValueCalculator(u, sim).find_memberships()
        at_max = agg >= agg.max() - 1e-12
        # Between two samples both at the maximum the interpolant stays there: the maximiser set
        # is the union of those sample intervals.
        both = at_max[:-1] & at_max[1:]
        dx = np.diff(xs)[both]
        mid = 0.5 * (xs[:-1] + xs[1:])[both]
        ref = np.sum(dx * mid) / np.sum(dx) if dx.sum() > 0 else xs[at_max].mean()
        got = fuzzy_inference(float(e), bp, cs, "mom")
        assert abs(got - ref) <= 1e-9 * np.max(np.abs(cs)), (e, got, ref)


def test_mom_at_equal_firing_uses_both_plateaus():
    """Where two rules fire equally (1/2 each, exactly representable here) the maximiser set is
    the union of both plateaus; compare with scikit-fuzzy's aggregate."""
    q = 2.0**-20  # about 0.95 um; dyadic breakpoints make the memberships exact
    bp = q * np.array([-4.0, -2.0, 0.0, 1.0, 3.0])
    cs = np.array([-12.0, -4.0, 0.0, 2.0, 10.0])
    for e in 0.5 * (bp[:-1] + bp[1:]):
        w = firing(e, bp)
        assert np.sort(w)[-2:].tolist() == [0.5, 0.5]
        sim, u = skfuzzy_sim(bp, cs, e)
        xs, agg, _ = fctl.controlsystem.CrispValueCalculator(u, sim).find_memberships()
        at_max = agg >= agg.max() - 1e-12
        both = at_max[:-1] & at_max[1:]
        dx = np.diff(xs)[both]
        ref = np.sum(dx * 0.5 * (xs[:-1] + xs[1:])[both]) / np.sum(dx)
        assert fuzzy_inference(float(e), bp, cs, "mom") == pytest.approx(ref, abs=1e-9)


def test_mom_close_to_skfuzzy_mom_on_fine_uniform_grid():
    rng = np.random.default_rng(13)
    bp, cs = random_design(rng)
    x = np.linspace(*out_universe_ends(cs), 20001)
    terms = out_terms(x, cs)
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
@pytest.mark.parametrize("method,n_grid", [("cog", None), ("cos", None)])
def test_monotone_for_symmetric_design(method, n_grid):
    """(A sampled universe is not exactly monotone: its centroid ripples with the grid.)"""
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
