"""Loop analysis: S and T against the thesis' formulas (eq. 35-36) built with python-control,
margins against ``control.stability_margins``, and the linearised loop against the simulator."""

from __future__ import annotations

import json
import math
from pathlib import Path

import control
import numpy as np
import pytest

from studio.controllers.analysis import (closed_loop_ss, controller_ss, is_stable, loop_analysis,
                                         plant_ss)
from studio.controllers.base import ControlContext
from studio.controllers.imc import IMC, IMC2DOF, ModifiedIMC
from studio.models.plant import LinearParams, Plant
from studio.problem import load_problem
from studio.simulate import IOChain, simulate

ROOT = Path(__file__).resolve().parents[2]
PROBLEM = load_problem(ROOT / "problems" / "thesis.toml")
LIN = PROBLEM.linear
M, D, K, T = LIN.M_kg, LIN.D_Ns_per_m, LIN.K_N_per_m, LIN.T_N_per_V
TS = PROBLEM.Ts_s
# up to 0.4 fs: at Nyquist T vanishes (~1e-19) and relative errors mean nothing
F_HZ = np.logspace(-1, math.log10(0.4 / TS), 40)


def context(delay=1):
    return ControlContext(Ts_s=TS, u_min_V=-20.0, u_max_V=100.0,
                          plant_params=PROBLEM.plant_params(), delay_samples=delay)


# independent references in state space (see test_imc.py for why not transfer functions)
def ref_q(lam, n):
    den = np.array([1.0])
    for _ in range(n):
        den = np.polymul(den, [lam, 1.0])
    return control.c2d(control.ss(control.tf([M, D, K], T * den)), TS, "tustin")


def ref_plant(lin, delay):
    g = control.c2d(control.ss(control.tf([lin.T_N_per_V],
                                          [lin.M_kg, lin.D_Ns_per_m, lin.K_N_per_m])), TS, "zoh")
    return g * control.ss(control.tf([1.0], [1.0] + [0.0] * delay, TS)) if delay else g


def freq(sys, f_hz):
    return np.array([complex(sys(np.exp(2j * np.pi * f * TS))) for f in f_hz])


def rel_err(a, b):
    return np.max(np.abs(a - b) / np.abs(b))


@pytest.mark.parametrize("n,lam", [(2, 1e-3), (3, 3e-4)])
def test_perfect_model_sensitivities_are_the_imc_formulas(n, lam):
    """eq. 35-36 with Gp = Gm: S = 1 - Q Gm, T = Q Gm (the controller appears linearly)."""
    a = loop_analysis(IMC(context(1), {"lambda_s": lam}, filter_order=n), f_Hz=F_HZ)
    QG = freq(ref_q(lam, n), F_HZ) * freq(ref_plant(LIN, 1), F_HZ)
    assert rel_err(a.T, QG) < 1e-8
    assert rel_err(a.S, 1.0 - QG) < 1e-7  # 1 - QG ~ 1e-4 at 0.1 Hz: cancellation costs digits
    assert np.max(np.abs(a.S + a.T - 1.0)) < 1e-12
    assert rel_err(a.T_ry, a.T) < 1e-8  # one degree of freedom


def test_mismatched_plant_sensitivity_is_eq_35():
    """S = (1 - Q Gm) / (1 + Q (Gp - Gm)) for a plant 2 % off the model."""
    lam = 5e-4
    ctrl = IMC(context(1), {"lambda_s": lam})
    true = LinearParams(1.02 * M, 0.98 * D, 1.02 * K, T)
    a = loop_analysis(ctrl, true, f_Hz=F_HZ)
    q = freq(ref_q(lam, 2), F_HZ)
    gm, gp = freq(ref_plant(LIN, 1), F_HZ), freq(ref_plant(true, 1), F_HZ)
    S_ref = (1 - q * gm) / (1 + q * (gp - gm))
    assert rel_err(a.S, S_ref) < 1e-7
    assert rel_err(a.T, 1 - S_ref) < 1e-7
    # a scenario dict (with hysteresis keys, ignored by the linear loop) gives the same
    b = loop_analysis(ctrl, {"M_kg": 1.02 * M, "D_Ns_per_m": 0.98 * D, "K_N_per_m": 1.02 * K,
                             "a1_per_m": 1.0}, f_Hz=F_HZ)
    assert np.allclose(a.S, b.S, rtol=1e-12)


def test_margins_match_python_control():
    ctrl = IMC(context(1), {"lambda_s": 3e-4})
    a = loop_analysis(ctrl)
    K_ss = controller_ss(ctrl)
    L = control.series(-K_ss[0, 1], plant_ss(LIN, TS, 1))
    with pytest.warns(UserWarning):  # python-control falls back to its frequency-grid method
        gm, pm, sm, wpc, wgc, _ = control.stability_margins(L)
    assert a.gain_margin == pytest.approx(gm, rel=1e-6)
    assert a.phase_margin_deg == pytest.approx(pm, rel=1e-6)
    assert a.f_phase_crossover_Hz == pytest.approx(wpc / (2 * np.pi), rel=1e-6)
    assert a.f_gain_crossover_Hz == pytest.approx(wgc / (2 * np.pi), rel=1e-6)
    assert a.stability_margin == pytest.approx(sm, rel=1e-4)  # both are minima on grids


def test_reasonable_lambda_gives_finite_positive_margins_and_a_stable_loop():
    for sc in PROBLEM.scenarios():
        a = loop_analysis(IMC(context(1), {"lambda_s": 1e-3}), sc)
        assert a.stable and a.spectral_radius < 1
        assert 1 < a.gain_margin < math.inf and a.gain_margin_dB > 6
        assert 30 < a.phase_margin_deg < 180
        assert 0 < a.f_gain_crossover_Hz < a.f_phase_crossover_Hz < 0.5 / TS
        assert 0 < a.f_bandwidth_Hz < 0.5 / TS


def test_stability_agrees_with_python_control_poles_and_can_fail():
    ctrl = IMC(context(1), {"lambda_s": 1e-4})  # gain margin about 3
    for gain, expected in ((1.0, True), (2.5, True), (3.5, False)):
        true = LinearParams(M, D, K, gain * T)
        K_ss = controller_ss(ctrl)
        cl = control.feedback(plant_ss(true, TS, 1), K_ss[0, 1], sign=+1)  # u = ... + (du/dy) y
        radius = np.max(np.abs(cl.poles()))
        assert (radius < 1) == expected
        assert is_stable(ctrl, true) == expected
        assert loop_analysis(ctrl, true).stable == expected


def test_modified_imc_loop_halves_at_dc():
    a = loop_analysis(ModifiedIMC(context(1), {"lambda_s": 1e-3}), f_Hz=F_HZ)
    assert a.T[0] == pytest.approx(0.5, abs=1e-3) and a.S[0] == pytest.approx(0.5, abs=1e-3)
    assert rel_err(a.T_ry, 2 * a.T) < 1e-10  # the doubled reference
    assert a.stable
    # |L| = |f| <= 1 with a perfect model: no gain crossover, an infinite phase margin
    assert a.phase_margin_deg == math.inf


def test_imc2dof_reference_response_is_the_setpoint_filter():
    """T_ry = Q_r Gm with a perfect model, whatever the disturbance filter."""
    ctrl = IMC2DOF(context(1), {"lambda_r_s": 1e-3, "lambda_d_s": 2e-4})
    a = loop_analysis(ctrl, f_Hz=F_HZ)
    ref = freq(ref_q(1e-3, 2), F_HZ) * freq(ref_plant(LIN, 1), F_HZ)
    assert rel_err(a.T_ry, ref) < 1e-8
    assert rel_err(a.T, freq(ref_q(2e-4, 2), F_HZ) * freq(ref_plant(LIN, 1), F_HZ)) < 1e-8


def test_linearised_loop_matches_the_simulator():
    """The plant-with-delay convention of the analysis is the simulator's (linear plant, delay 1)."""
    io = IOChain(delay_samples=1)
    ctrl = IMC(context(1), {"lambda_s": 1e-3})
    true = LinearParams(1.02 * M, D, 0.98 * K, T)
    t = np.arange(0, 0.2, TS)
    # slow and small enough to stay inside the voltage limits (the analysis is linear)
    r = 5e-6 * np.sin(2 * np.pi * 2 * t) ** 2
    res = simulate(PROBLEM, ctrl, io=io, plant=Plant(true, None), r_ctrl=r, t_s=t)
    assert -20 < res.u_cmd_V.min() and res.u_cmd_V.max() < 100
    cl = closed_loop_ss(ctrl, true)
    y = np.asarray(control.forced_response(cl, T=t, U=r).outputs)
    assert np.max(np.abs(res.x_m[0] - y[0])) < 1e-12  # RK4 sub-steps vs the exact ZOH: < 1 pm
    assert np.max(np.abs(res.u_cmd_V[0] - y[1])) < 1e-6


def test_to_dict_is_json_and_arrays_plot():
    a = loop_analysis(ModifiedIMC(context(1)), n_freq=50)
    d = a.to_dict()
    json.dumps(d, allow_nan=False)
    assert len(d["f_Hz"]) == len(d["S_mag"]) == len(d["T_mag"]) == 50
    assert d["phase_margin_deg"] is None  # infinite: no gain crossover
    assert d["f_Hz"][-1] == pytest.approx(0.5 / TS)
    assert a.S_dB.shape == a.T_dB.shape == (50,)


def test_feedforward_states_are_not_loop_modes():
    """A feedforward composed into the IMC adds reference-only states (an eigenvalue at 1 when
    linearised at rest); stability is judged on the feedback loop, which can still fail."""
    from studio.controllers.feedforward import FeedForward
    from studio.problem import load_problem
    from studio.simulate import control_context

    ctx = control_context(load_problem("problems/thesis.toml"))
    ctrl = IMC(ctx, {"lambda_s": 1e-4}, feedforward=FeedForward(ctx))
    lin = LinearParams(**{k: ctx.plant_params[k] for k in ("M_kg", "D_Ns_per_m", "K_N_per_m",
                                                           "T_N_per_V")})
    assert loop_analysis(ctrl).stable
    high_gain = LinearParams(lin.M_kg, lin.D_Ns_per_m, lin.K_N_per_m, 3.5 * lin.T_N_per_V)
    assert not loop_analysis(ctrl, high_gain).stable


def test_a_table_host_is_linearised_with_its_voltage_row_held():
    """A controller with a voltage table (two reference rows) is analysed on its reference row
    alone: its loop is the plain controller's.  A scalar r given to the two-row input used to be
    broadcast into the voltage row as well (r in m read as a voltage), adding du/dv = 1 to the
    reference path."""
    from studio.controllers.registry import build_controller, with_table_feedforward
    from studio.simulate import control_context

    prob = load_problem("problems/tiny.toml")
    plain = loop_analysis(build_controller(prob, "pid"))
    host = with_table_feedforward("pid", control_context(prob))
    assert host.n_reference == 2
    hosted = loop_analysis(host)
    np.testing.assert_allclose(hosted.L, plain.L, rtol=1e-12, atol=0)
    np.testing.assert_allclose(hosted.T_ry, plain.T_ry, rtol=1e-12, atol=0)
    K = controller_ss(host)
    assert np.asarray(K.D).shape == (1, 2)
