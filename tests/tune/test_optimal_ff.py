"""The optimal feedforward against independent optima: a cvxpy QP on the exact ZOH model of a
linear stage, a second start on the hysteretic stage, the studio's own simulation of the
voltage, and the actuator range on a reference the range cannot follow."""

import copy
import dataclasses

import numpy as np
import pytest

from studio.problem import parse_problem
from studio.tune.lifted_qp import lifted_qp
from studio.tune.optimal_ff import optimal_feedforward, start_voltage, voltage_bounds

#: the thesis stage at 1 kHz on a 2 Hz triangle over 0-100 um (coming down at 400 um/s, the
#: inverse asks for about -26 V before the lower corner at 0.5 s), 0.6 s: 601 samples
STAGE = {
    "name": "optff-small",
    "seed": 11,
    "plant": {"mass_kg": 0.1828, "damping_Ns_per_m": 2597.3, "stiffness_N_per_m": 26065.0,
              "gain_N_per_V": 0.0468},
    "hysteresis": {"model": "dahl2", "a1_per_m": 121.9874, "a2_per_m2": 1.1773e6,
                   "b1_N_per_m": 1.8485e6, "b0_N": 0.0},
    "reference": {"signal": "triangle", "amplitude_m": 50e-6, "offset_m": 50e-6,
                  "frequency_Hz": 2.0, "phase_rad": -np.pi / 2, "duration_s": 0.6},
    "control": {"period_s": 1e-3},
    "actuator": {"dac_bits": 16, "dac_min_V": -10.0, "dac_max_V": 10.0, "amplifier_gain": 10.0,
                 "u_min_V": -20.0, "u_max_V": 100.0},
    "sensor": {"noise_rms_m": 1e-9, "delay_samples": 1},
    "variation": {"parameters": ["gain_N_per_V", "stiffness_N_per_m", "b1_N_per_m"],
                  "relative": 0.05},
}


def _problem(hysteresis=True, **reference):
    d = copy.deepcopy(STAGE)
    if not hysteresis:
        d["hysteresis"] = {"model": "none"}
        d["variation"]["parameters"] = ["gain_N_per_V", "stiffness_N_per_m"]
    d["reference"].update(reference)
    return parse_problem(d, "optff-small.toml")


def _qp(problem, extra_V=None):
    """The range-constrained QP on the exact ZOH model (:func:`studio.tune.lifted_qp.lifted_qp`)."""
    return lifted_qp(problem, extra_V)


@pytest.fixture(scope="module")
def linear_problem():
    # 4 Hz over 0-80 um: the damping force alone asks for about -35 V coming down
    return _problem(hysteresis=False, frequency_Hz=4.0, amplitude_m=40e-6, offset_m=40e-6)


@pytest.fixture(scope="module")
def hysteretic_problem():
    return _problem()


def test_linear_stage_equals_the_qp(linear_problem):
    res = optimal_feedforward(linear_problem, scenarios=[{}], objective="mean")
    v_qp, rms_qp = _qp(linear_problem)
    n = len(v_qp)
    assert res.hessian == "gauss-newton"
    assert abs(res.rms_m[0] - rms_qp) <= 1e-4 * rms_qp
    assert np.max(np.abs(res.u_cmd_V[:n] - v_qp)) <= 1e-3 * (res.u_max_V - res.u_min_V)
    assert res.at_bounds["lower"] > 0  # the range is active on this reference


def test_hysteretic_stage_second_start(hysteretic_problem):
    a = optimal_feedforward(hysteretic_problem, scenarios=[{}], objective="mean")
    lp = hysteretic_problem.linear
    t = hysteretic_problem.time_s() + hysteretic_problem.Ts_s
    static = lp.K_N_per_m * hysteretic_problem.reference_m(t) / lp.T_N_per_V
    b = optimal_feedforward(hysteretic_problem, scenarios=[{}], objective="mean",
                            start_V=static)
    assert b.start == "given" and a.start == "ff"
    # measured 1.4e-3 apart (the optimum of a hysteretic stage is not unique to rounding)
    assert abs(a.rms_m[0] - b.rms_m[0]) <= 3e-3 * a.rms_m[0]
    assert a.rms_m[0] < 0.5 * a.start_rms_m[0]


def test_prediction_equals_simulation(hysteretic_problem):
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.simulate import IOChain, control_context, simulate

    pr = hysteretic_problem
    scen = pr.scenarios()[:3]
    res = optimal_feedforward(pr, scenarios=scen, objective="worst", max_iter=15)
    io = IOChain(delay_samples=pr.sensor.delay_samples)
    sim = simulate(pr, OpenLoopVoltage(control_context(pr, io)), r_ctrl=res.u_cmd_V,
                   scenarios=scen, io=io, plant=pr.plant())
    r = pr.reference_m(pr.time_s())
    rms = np.sqrt(np.mean((sim.x_m - r[None, :]) ** 2, axis=1))
    np.testing.assert_allclose(res.rms_m, rms, rtol=1e-2)
    assert res.worst_rms_m <= np.max(res.start_rms_m)


def test_clip_limited_optimum_on_the_bound(hysteretic_problem):
    from studio.controllers.feedforward import FeedForward
    from studio.simulate import IOChain, control_context, simulate

    pr = hysteretic_problem
    ctx = dataclasses.replace(control_context(pr), u_min_V=-1e6, u_max_V=1e6)
    free = simulate(pr, FeedForward(ctx), io=IOChain(delay_samples=1), plant=pr.plant(),
                    converge=False).u_cmd_V[0]
    assert free.min() < -20.0  # the inverse asks for more than the range
    res = optimal_feedforward(pr, scenarios=[{}], objective="mean")
    lo, hi = voltage_bounds(pr)
    assert (lo, hi) == (-20.0, 100.0)
    assert np.all(res.u_cmd_V >= lo) and np.all(res.u_cmd_V <= hi)
    assert res.at_bounds["lower"] >= 3
    u0, kind = start_voltage(pr)
    assert kind == "ff" and u0.min() >= -20.0 - 1e-9  # the ff saturates itself
