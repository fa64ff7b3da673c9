"""Damping control: the design against python-control's closed-loop poles, the sign the
sampled loop needs, and the step against its difference equation."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from studio.controllers.analysis import controller_ss, plant_ss
from studio.controllers.base import ControlContext
from studio.controllers.damping import (
    DampedTracking,
    design_damping,
    filter_coefficients,
    resonant_damping,
)
from studio.models.plant import LinearParams

TS_S = 4e-5
STAGE = LinearParams(24.46e-3, 118.07, 5.7e7, 9.95)
CTX = ControlContext(TS_S, -20.0, 100.0, plant_params=STAGE.as_dict(), delay_samples=1)
WN = STAGE.wn_rad_per_s


@pytest.fixture(scope="module")
def ctrl():
    return DampedTracking(CTX, with_feedforward=False)


def _mode_damping(poles):
    """Smallest damping ratio of the oscillatory z-plane poles above 0.3 wn, written out."""
    out = []
    for z in poles:
        if abs(z) < 1e-12 or abs(z.imag) < 1e-12:
            continue
        sigma, omega = math.log(abs(z)) / TS_S, math.atan2(z.imag, z.real) / TS_S
        if math.hypot(sigma, omega) > 0.3 * WN:
            out.append(-sigma / math.hypot(sigma, omega))
    return min(out)


def _loop_poles(ctrl, params=None):
    """Closed-loop poles from the CasADi step's own linearisation (python-control feedback)."""
    K = controller_ss(ctrl, p=ctrl.param_vector(params))
    Cy = -K[0, 1]
    return control.poles(control.feedback(plant_ss(STAGE, TS_S, 1), Cy))


def test_design_raises_the_damping_of_the_resonance(ctrl):
    d = ctrl.design
    assert d["zeta_open"] == pytest.approx(0.05, rel=1e-3)
    assert d["zeta_design"] > 2.5 * d["zeta_open"]
    # the filter alone (PI made negligible): python-control's poles give the designed damping
    alone = {"kp_V_per_m": 1e-9, "ti_s": 1e3}
    assert _mode_damping(_loop_poles(ctrl, alone)) == pytest.approx(d["zeta_design"], rel=1e-6)
    # with the outer PI the resonance stays well damped and the loop stable
    poles = _loop_poles(ctrl)
    assert np.max(np.abs(poles)) < 1
    assert _mode_damping(poles) > 1.5 * d["zeta_open"]
    # and the transfer-function path agrees with the linearised step
    P = plant_ss(STAGE, TS_S, 1)
    assert resonant_damping(P, ctrl.feedback_tf(), WN) == pytest.approx(_mode_damping(poles),
                                                                        rel=1e-6)


def test_classical_ppf_sign_removes_damping_on_this_sampled_loop(ctrl):
    # the hold and one sample of delay lag ~166 deg at 7.68 kHz: positive feedback with the
    # same filter (the continuous-time PPF sign) lowers the damping instead
    d = ctrl.design
    assert d["damp_gain_V_per_m"] > 0
    b, a = filter_coefficients(d["damp_f_Hz"], d["damp_zeta"], TS_S)
    P = plant_ss(STAGE, TS_S, 1)
    flipped = resonant_damping(P, -d["damp_gain_V_per_m"] * control.tf(b, a, TS_S), WN)
    assert flipped < d["zeta_open"]


def test_prewarped_filter_has_unit_gain_at_dc_and_minus_90_deg_at_wf():
    f = 5000.0
    b, a = filter_coefficients(f, 0.5, TS_S)
    F = control.tf(b, a, TS_S)
    assert abs(F(1.0)) == pytest.approx(1.0)
    v = F(np.exp(2j * np.pi * f * TS_S))
    assert np.degrees(np.angle(v)) == pytest.approx(-90.0, abs=1e-9)
    assert abs(v) == pytest.approx(1.0, rel=1e-9)  # 1/(2 zeta)


def test_step_matches_numpy_difference_equation(ctrl):
    p = ctrl.params
    kd, f, z, kp, ti, tt = (p[k] for k in ("damp_gain_V_per_m", "damp_f_Hz", "damp_zeta",
                                           "kp_V_per_m", "ti_s", "tt_s"))
    # bilinear map of w^2/(s^2 + 2 z w s + w^2), prewarped, written out by hand
    w = 2 / TS_S * math.tan(math.pi * f * TS_S)
    c = 2 / TS_S
    den = np.array([c * c + 2 * z * w * c + w * w, 2 * w * w - 2 * c * c,
                    c * c - 2 * z * w * c + w * w])
    num = w * w * np.array([1.0, 2.0, 1.0])
    num, den = num / den[0], den / den[0]
    rng = np.random.default_rng(4)
    n = 300
    r = 1e-5 * np.sin(np.arange(n) / 7.0)
    y = r + 2e-5 * rng.standard_normal(n)  # large enough to saturate now and then
    e_hist, f_hist = [0.0, 0.0], [0.0, 0.0]
    integ, u_prev, v_prev = 0.0, 0.0, 0.0
    u_ref = []
    for k in range(n):
        e = r[k] - y[k]
        fo = num[0] * e + num[1] * e_hist[0] + num[2] * e_hist[1] - den[1] * f_hist[0] \
            - den[2] * f_hist[1]
        integ = integ + (TS_S / tt) * (u_prev - v_prev) + kp * TS_S / ti * e
        v = kp * e + integ + kd * fo
        u = min(max(v, CTX.u_min_V), CTX.u_max_V)
        u_ref.append(u)
        e_hist, f_hist = [e, e_hist[0]], [fo, f_hist[0]]
        u_prev, v_prev = u, v
    x, u = ctrl.init(), []
    for k in range(n):
        uk, x = ctrl.step(x, r[k], y[k])
        u.append(uk)
    assert min(u) == CTX.u_min_V or max(u) == CTX.u_max_V
    np.testing.assert_allclose(u, u_ref, rtol=1e-9, atol=1e-9)


def test_design_on_another_stage_finds_the_damping_sign_itself():
    # at 250 kHz the loop lags little at 7.68 kHz: the classical positive feedback is right
    d = design_damping(STAGE, 4e-6, 1)
    assert d["damp_gain_V_per_m"] < 0 and d["zeta_design"] > 2 * d["zeta_open"]
