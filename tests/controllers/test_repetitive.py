"""Plug-in repetitive control: the period memory, the difference equation, the filters against
numpy's direct evaluation, the stability condition and the predicted per-period factor against
period-by-period decay on a linear loop, the steady-state measurement, memory, and the tuner."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from studio.controllers.analysis import plant_ss
from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.pid import FeedForwardPID
from studio.controllers.rc_filters import sinc_q_taps
from studio.controllers.repetitive import (
    C6713_L2_BYTES,
    RepetitiveController,
    default_base,
    memory_report,
    per_period_rms,
    period_samples,
    periods_to_learn,
    q_cutoff_Hz,
    q_response,
    rc_factor,
    rc_stability,
    resonance_pi_gains,
    settled_change,
    tune_rc,
)
from studio.errors import DesignError
from studio.models.plant import LinearParams

TS_S = 4e-5
STAGE = LinearParams(24.46e-3, 118.07, 5.7e7, 9.95)
CTX = ControlContext(TS_S, -20.0, 100.0, plant_params=STAGE.as_dict(), delay_samples=1)
SCAN = Path(__file__).resolve().parents[2] / "problems" / "scan.toml"
THESIS = Path(__file__).resolve().parents[2] / "problems" / "thesis.toml"
#: the one-tap lead, the binomial Q and the measurement injection of the first design
LEGACY = {"learning": "lead", "q_filter": "binomial", "inject": "measurement"}


class Proportional(Controller):
    """``u = sat(kp (r - y))``: a stateless base for checking the repetitive part alone."""

    name = "p-test"

    def default_params(self):
        return {"kp_V_per_m": 2e5}

    @property
    def n_state(self):
        return 0

    def _build(self, state, r, y, p):
        u = saturate(self.p(p, "kp_V_per_m") * (r - y), self.context.u_min_V, self.context.u_max_V)
        return u, ca.SX(0, 1)


def test_period_must_be_whole_samples():
    assert period_samples(0.01, TS_S) == 250
    with pytest.raises(DesignError, match="whole number.*Hz"):
        period_samples(0.0101, TS_S)
    with pytest.raises(DesignError, match="max_delay_samples"):
        period_samples(1.0, TS_S)
    with pytest.raises(DesignError, match="period_s="):
        RepetitiveController(CTX, base=Proportional(CTX))


def test_delay_line_output_is_input_n_samples_before():
    rc = RepetitiveController(CTX, {"rc_gain": 1.0}, period_s=20 * TS_S, lead_samples=0,
                              q_sections=0, base=Proportional(CTX), **LEGACY)
    line = rc.slices()["delay"]
    rng = np.random.default_rng(0)
    x = rc.init()
    pushed, oldest = [], []
    for _ in range(60):
        oldest.append(x[line][0])
        _, x = rc.step(x, rng.normal() * 1e-7, rng.normal() * 1e-7)
        pushed.append(x[line][-1])
    assert np.array_equal(np.array(oldest[20:]), np.array(pushed[:40]))
    assert np.any(np.array(pushed) != 0.0)


def _numpy_rc(r, y, N, m, L, a, g, kp, u_min, u_max):
    """The repetitive law written out: w_k = sum_j q_j (w_{k-N+j} + g e_{k-N+m+j})."""
    q = np.array([1.0])
    for _ in range(L):
        q = np.convolve(q, [a, 1 - 2 * a, a])
    n = len(r)
    w, e, u = np.zeros(n), np.zeros(n), np.zeros(n)
    at = lambda arr, i: arr[i] if i >= 0 else 0.0  # noqa: E731
    for k in range(n):
        w[k] = sum(q[j + L] * (at(w, k - N + j) + g * at(e, k - N + m + j))
                   for j in range(-L, L + 1))
        e[k] = r[k] - y[k]
        u[k] = min(max(kp * (r[k] - (y[k] - w[k])), u_min), u_max)
    return u, w


@pytest.mark.parametrize("m, L", [(0, 0), (2, 1), (3, 2)])
def test_step_matches_numpy_difference_equation(m, L):
    N, a, g, kp = 25, 0.2, 0.7, 2e5
    rc = RepetitiveController(CTX, {"rc_gain": g, "rc_q_a": a, "kp_V_per_m": kp},
                              period_s=N * TS_S, lead_samples=m, q_sections=L,
                              base=Proportional(CTX), **LEGACY)
    rng = np.random.default_rng(1)
    n = 4 * N
    r = 2e-5 * np.sin(2 * np.pi * np.arange(n) / N)
    y = r + 3e-6 * rng.standard_normal(n)
    u_ref, w_ref = _numpy_rc(r, y, N, m, L, a, g, kp, CTX.u_min_V, CTX.u_max_V)
    x, u = rc.init(), []
    for k in range(n):
        assert rc.correction(x) == pytest.approx(w_ref[k], rel=1e-12, abs=1e-21)
        uk, x = rc.step(x, r[k], y[k])
        u.append(uk)
    np.testing.assert_allclose(u, u_ref, rtol=1e-12, atol=1e-12)


def _linear_loop(ctrl, r_m):
    """The ZOH stage with the context's delay in closed loop with ``ctrl`` (a plain numpy
    recursion, independent of studio.simulate)."""
    P = plant_ss(STAGE, TS_S, CTX.delay_samples)
    A, B, C = (np.asarray(M) for M in (P.A, P.B, P.C))
    xp, xc, y = np.zeros(A.shape[0]), ctrl.init(), np.zeros(len(r_m))
    f = ctrl.function()
    p = ctrl.param_vector()
    for k in range(len(r_m)):
        y[k] = float((C @ xp)[0])
        u, xc = f(xc, r_m[k], y[k], p)
        xp = A @ xp + B[:, 0] * float(u)
        xc = np.array(xc).ravel()
    return y


def _triangle(N, periods, amplitude_m=1e-6):
    k = np.arange(N * periods)
    ph = (k % N) / N
    return amplitude_m * (1 - np.abs(2 * ph - 1)) * 2


@pytest.fixture(scope="module")
def pi_base():
    return FeedForwardPID(CTX, resonance_pi_gains(STAGE), with_feedforward=False)


def _period_rms(ctrl, N, periods):
    r = _triangle(N, periods)
    e = r - _linear_loop(ctrl, r)
    return np.sqrt(np.mean(e.reshape(periods, N) ** 2, axis=1))


def test_error_decays_period_by_period_when_the_condition_holds(pi_base):
    N = 50
    rc = RepetitiveController(CTX, {"rc_gain": 0.8}, period_s=N * TS_S, lead_samples=2,
                              q_sections=1, base=pi_base, **LEGACY)
    st = rc_stability(rc)
    assert st["stable"] and st["max_factor"] < 1
    rms = _period_rms(rc, N, 12)
    plain = _period_rms(pi_base, N, 12)
    assert np.all(np.diff(rms[1:]) < 0)
    assert rms[-1] < 0.25 * rms[1] and rms[-1] < 0.25 * plain[-1]


def test_error_grows_when_the_condition_is_violated(pi_base):
    N = 50
    rc = RepetitiveController(CTX, {"rc_gain": 2.5}, period_s=N * TS_S, lead_samples=0,
                              q_sections=0, base=pi_base, **LEGACY)
    st = rc_stability(rc)
    assert not st["stable"] and st["max_factor"] > 1.4  # |1 - 2.5 T| ~ 1.5 at low frequency
    rms = _period_rms(rc, N, 12)
    assert rms[-3:].min() > 3 * rms[1]


def test_q_filter_response_and_cutoff():
    f = np.array([0.0, 0.5 / TS_S])
    np.testing.assert_allclose(q_response(f, 0.25, 2, TS_S), [1.0, 0.0], atol=1e-15)
    fc = q_cutoff_Hz(0.25, 2, TS_S)
    assert q_response([fc], 0.25, 2, TS_S)[0] == pytest.approx(2 ** -0.5)


def test_memory_report():
    rc = RepetitiveController(CTX, period_s=0.01, base=Proportional(CTX), q_sections=2,
                              lead_samples=3, **LEGACY)
    mem = memory_report(rc)
    # s_i is formed 3 samples late (the lead), so the line spans N + L - m samples, plus the
    # three corrections waiting to be paired with their error
    assert mem["period_samples"] == 250 and mem["delay_line_floats"] == 250 + 2 - 3
    assert mem["correction_buffer_floats"] == 3 and mem["error_buffer_floats"] == 0
    assert mem["state_bytes"] == 4 * rc.n_state == 4 * (249 + 3) == 4 * len(rc.init())
    assert mem["c6713_l2_fraction"] == pytest.approx(mem["state_bytes"] / C6713_L2_BYTES)
    assert mem["fits_c6713_l2"] and mem["fits_stm32f407"]


def test_memory_report_inverse_learning_with_a_previewing_base():
    base = default_base(CTX)
    rc = RepetitiveController(CTX, period_s=0.01, base=base, q_sections=5, learning_taps=4)
    P = base.preview_samples
    mem = memory_report(rc)
    # the correction runs P samples ahead: the line is shortened by P + t1, the corrections
    # buffer holds P + t1, the error buffer the 2 n samples of the learning FIR's span
    assert mem["delay_line_floats"] == 250 + 5 - P - 4
    assert mem["correction_buffer_floats"] == P + 4 and mem["error_buffer_floats"] == 8
    assert rc.n_state == base.n_state + P + (P + 4) + 8 + (250 + 5 - P - 4) == len(rc.init())
    assert mem["learning_taps"] == 9 and mem["q_taps"] == 11


def _numpy_general_rc(rr, y, N, P, q, c, t0, g, base):
    """The law written out with the correction added to the base's previewed reference:
    w_{k+P} = sum_j q_j (w_{k+P-N+j} + g sum_t c_t e_{k+P-N+j+t}); u from the base's step."""
    L = (len(q) - 1) // 2
    n = len(rr) - P
    w = np.zeros(n + P)
    e = np.zeros(n)
    at = lambda arr, i: arr[i] if 0 <= i else 0.0  # noqa: E731
    xb, u = base.init(), np.zeros(n)
    for k in range(n):
        kk = k + P
        w[kk] = sum(q[j + L] * (at(w, kk - N + j) + g * sum(
            c[i] * at(e, kk - N + j + t0 + i) for i in range(len(c)))) for j in range(-L, L + 1))
        # the reference buffer starts at rest (r = 0) until the first previewed sample arrives
        e[k] = (rr[k] if k >= P else 0.0) - y[k]
        u[k], xb = base.step(xb, rr[kk] + w[kk], y[k])
    return u, w


def test_inverse_learning_step_matches_numpy_difference_equation():
    N = 40
    base = default_base(CTX)
    P = base.preview_samples
    rc = RepetitiveController(CTX, {"rc_gain": 0.7}, period_s=N * TS_S, q_sections=3,
                              learning_taps=2, lead_samples=1, base=base)
    t0, t1 = rc.tap_offsets
    assert (t0, t1) == (-1, 3)
    rng = np.random.default_rng(3)
    n = 4 * N
    rr = 3e-6 + 2e-6 * np.sin(2 * np.pi * np.arange(n + P) / N)
    y = rr[:n] + 3e-8 * rng.standard_normal(n)
    u_ref, w_ref = _numpy_general_rc(rr, y, N, P, rc.q_taps(), rc.learning_filter["taps"], t0,
                                     0.7, base)
    x, u = rc.init(), []
    for k in range(n):
        assert rc.correction(x) == pytest.approx(w_ref[k + P], rel=1e-9, abs=1e-20)
        uk, x = rc.step(x, rr[k + P], y[k])
        u.append(uk)
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)
    assert np.any(w_ref != 0.0)


def test_sinc_q_is_zero_phase_unit_dc_and_cuts_off():
    rc = RepetitiveController(CTX, period_s=0.01, base=Proportional(CTX), q_sections=16,
                              q_cutoff_Hz=6000.0)
    q = rc.q_taps()
    np.testing.assert_allclose(q, q[::-1], rtol=0, atol=1e-15)
    assert q.sum() == pytest.approx(1.0)
    f = np.array([0.0, 2000.0, 9000.0, 12000.0])
    # numpy's own polynomial evaluation of sum_j q_j z^j, z = e^{jw}, j = -L .. L
    z = np.exp(2j * np.pi * f * TS_S)
    direct = np.polyval(q[::-1], z) * z ** -16
    np.testing.assert_allclose(rc.q_response(f), direct.real, atol=1e-12)
    np.testing.assert_allclose(direct.imag, 0.0, atol=1e-12)
    assert abs(direct[1]) > 0.99 and abs(direct[2]) < 0.02
    fc = rc.q_half_power_Hz()
    z = np.exp(2j * np.pi * fc * TS_S)
    assert abs(np.polyval(q[::-1], z) * z ** -16) == pytest.approx(2 ** -0.5, abs=2e-3)
    np.testing.assert_allclose(sinc_q_taps(6000.0, 0, TS_S), [1.0])


def test_learning_filter_response_and_fit_against_numpy():
    base = default_base(CTX)
    rc = RepetitiveController(CTX, period_s=0.01, base=base)
    c, (t0, t1) = rc.learning_filter["taps"], rc.tap_offsets
    f = np.linspace(10.0, 12000.0, 37)
    z = np.exp(2j * np.pi * f * TS_S)
    direct = np.polyval(c[::-1], z) * z ** t0  # sum_t c_t z^t, t = t0 .. t1
    np.testing.assert_allclose(rc.learning_response(f), direct, rtol=1e-12, atol=1e-12)
    # it inverts the nominal path where Q passes: C T ~ 1
    T, ok = rc.injection_T(None, f)
    Q = rc.q_response(f)
    passed = Q > 0.95
    assert ok and passed.sum() > 10
    assert np.max(np.abs(1.0 - direct[passed] * T[passed])) < 0.05


def test_predicted_factor_matches_the_decay_at_a_harmonic():
    """A sine at the 3rd harmonic of a 50-sample period on the linear loop (plain numpy): the
    error's DFT at that harmonic shrinks by rc_factor each period."""
    N, h, g = 50, 3, 0.3
    base = default_base(CTX)
    rc = RepetitiveController(CTX, {"rc_gain": g}, period_s=N * TS_S, q_sections=8,
                              learning_taps=4, base=base)
    f_h = h / (N * TS_S)
    fac, ok = rc_factor(rc, None, [f_h])
    assert ok and 0.3 < abs(fac[0]) < 0.95
    periods = 14
    k = np.arange(N * periods + base.preview_samples)
    r = 1e-6 * np.sin(2 * np.pi * h * k / N)
    P = base.preview_samples
    y = _linear_loop_preview(rc, r, P)
    e = (r[:N * periods] - y).reshape(periods, N)
    # period to period differences: the part the loop converges to (what Q leaves) cancels
    D = np.diff(np.fft.fft(e, axis=1)[:, h])
    ratios = D[4:] / D[3:-1]
    np.testing.assert_allclose(ratios, fac[0], rtol=0.05)


def _linear_loop_preview(ctrl, r_m, P):
    """As _linear_loop, the controller fed the reference P samples ahead."""
    Pp = plant_ss(STAGE, TS_S, CTX.delay_samples)
    A, B, C = (np.asarray(M) for M in (Pp.A, Pp.B, Pp.C))
    n = len(r_m) - P
    xp, xc, y = np.zeros(A.shape[0]), ctrl.init(), np.zeros(n)
    f, p = ctrl.function(), ctrl.param_vector()
    for k in range(n):
        y[k] = float((C @ xp)[0])
        u, xc = f(xc, r_m[k + P], y[k], p)
        xp = A @ xp + B[:, 0] * float(u)
        xc = np.array(xc).ravel()
    return y


def test_steady_state_helpers():
    class Res:
        pass

    res = Res()
    res.r_m = np.zeros(7)
    res.x_m = np.array([[9.0, 1, 1, 2, 2, 3, 3], [9.0, 0, 0, 0, 0, 0, 0]])
    # whole periods ending at the last sample: the first sample is left out
    np.testing.assert_allclose(per_period_rms(res, 2), [[1, 2, 3], [0, 0, 0]])
    assert periods_to_learn(0.1) == 3 and periods_to_learn(0.5) == 10
    assert settled_change([5.0, 3.0, 3.0, 3.0]) == 0.0
    # flat tail but above the best period: drifting away, not settled
    assert settled_change([5.0, 1.0, 2.0, 2.0, 2.0]) == pytest.approx(0.5)


def test_default_rc_is_stable_on_the_thesis_problem_or_refused():
    from studio.controllers.registry import build_controller
    from studio.problem import load_problem

    pr = load_problem(THESIS)
    rc = build_controller(pr, "rc")
    assert rc_stability(rc, pr.scenarios())["stable"]
    with pytest.raises(DesignError, match="max_delay_samples"):
        build_controller(load_problem(SCAN.parent / "p841.toml"), "rc")


def test_tuner_on_scan_reaches_a_settled_steady_state_below_its_base():
    from studio.problem import load_problem
    from studio.simulate import simulate

    pr = load_problem(SCAN)
    scen = pr.scenarios()[:3]
    out = tune_rc(pr, gains=(1.0,), cutoffs=(0.5,), scenarios=scen, n_simulate=1)
    assert out["stability"]["stable"] and all(out["stability"]["base_stable"])
    assert len(out["stability"]["per_scenario"]) == 3
    assert out["steady_settled"] and out["steady_periods"] > pr.reference.duration_s / 0.01
    curve = out["per_period_worst_rms_m"]
    assert len(curve) == out["steady_periods"] and curve[-1] < 0.1 * curve[0]
    # the reported steady state re-derives from the run's own samples
    run = out["steady_run"]["result"]
    last = np.sqrt(np.mean((run.x_m - run.r_m[None, :])[:, -250:] ** 2, axis=1))
    assert out["worst_last_period_rms_m"] == pytest.approx(last.max())
    base = out["controller"].base
    e = simulate(pr, base, scenarios=scen).e_m[:, -250:]
    assert out["worst_last_period_rms_m"] < 0.1 * np.sqrt(np.mean(e ** 2, axis=1)).max()
