"""Plug-in repetitive control: the period memory, the difference equation, the stability
condition against period-by-period decay on a linear loop, memory, and the tuner."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from studio.controllers.analysis import plant_ss
from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.pid import FeedForwardPID
from studio.controllers.repetitive import (
    C6713_L2_BYTES,
    RepetitiveController,
    memory_report,
    period_samples,
    q_cutoff_Hz,
    q_response,
    rc_stability,
    resonance_pi_gains,
    tune_rc,
)
from studio.errors import DesignError
from studio.models.plant import LinearParams

TS_S = 4e-5
STAGE = LinearParams(24.46e-3, 118.07, 5.7e7, 9.95)
CTX = ControlContext(TS_S, -20.0, 100.0, plant_params=STAGE.as_dict(), delay_samples=1)
SCAN = Path(__file__).resolve().parents[2] / "problems" / "scan.toml"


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
                              q_sections=0, base=Proportional(CTX))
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
                              base=Proportional(CTX))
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
                              q_sections=1, base=pi_base)
    st = rc_stability(rc)
    assert st["stable"] and st["max_factor"] < 1
    rms = _period_rms(rc, N, 12)
    plain = _period_rms(pi_base, N, 12)
    assert np.all(np.diff(rms[1:]) < 0)
    assert rms[-1] < 0.25 * rms[1] and rms[-1] < 0.25 * plain[-1]


def test_error_grows_when_the_condition_is_violated(pi_base):
    N = 50
    rc = RepetitiveController(CTX, {"rc_gain": 2.5}, period_s=N * TS_S, lead_samples=0,
                              q_sections=0, base=pi_base)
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
                              lead_samples=3)
    mem = memory_report(rc)
    assert mem["period_samples"] == 250 and mem["delay_line_floats"] == 252
    assert mem["state_bytes"] == 4 * rc.n_state == 4 * (252 + 3)
    assert mem["c6713_l2_fraction"] == pytest.approx(mem["state_bytes"] / C6713_L2_BYTES)
    assert mem["fits_c6713_l2"] and mem["fits_stm32f407"]


def test_tuner_on_scan_beats_its_base():
    from studio.problem import load_problem
    from studio.simulate import simulate

    pr = load_problem(SCAN)
    scen = pr.scenarios()[:3]
    out = tune_rc(pr, gains=(0.6, 1.2), leads=(2,), sections=(1,), scenarios=scen,
                  n_simulate=1)
    assert out["stability"]["stable"]
    base = out["controller"].base
    e = simulate(pr, base, scenarios=scen).e_m[:, -250:]
    assert out["worst_last_period_rms_m"] < 0.5 * np.sqrt(np.mean(e ** 2, axis=1)).max()
