"""A small problem and a small controller for the tuning tests."""

import casadi as ca
import pytest

from studio.controllers.base import Controller, saturate
from studio.problem import parse_problem

SMALL = {
    "name": "small",
    "seed": 7,
    "plant": {"mass_kg": 0.1828, "damping_Ns_per_m": 2597.3, "stiffness_N_per_m": 26065.0,
              "gain_N_per_V": 0.0468},
    "hysteresis": {"model": "dahl2", "a1_per_m": 121.9874, "a2_per_m2": 1.1773e6,
                   "b1_N_per_m": 1.8485e6, "b0_N": 0.0},
    "reference": {"signal": "rectified_sine", "amplitude_m": 50e-6, "frequency_Hz": 2.0,
                  "duration_s": 0.5},
    "control": {"period_s": 1e-3},
    "actuator": {"dac_bits": 16},
    "sensor": {"noise_rms_m": 1e-9, "delay_samples": 1},
    "variation": {"parameters": ["mass_kg", "stiffness_N_per_m"], "relative": 0.02},
}


class ProportionalIntegral(Controller):
    """u = kp e + ki sum(e) Ts, saturated; a test controller with two positive gains."""

    name = "pi-test"

    def default_params(self):
        return {"kp_V_per_m": 1e5, "ki_V_per_m_s": 1e7}

    @property
    def n_state(self):
        return 1

    def tunable(self):
        return {"kp_V_per_m": (1e3, 1e7), "ki_V_per_m_s": (1e4, 1e9)}

    def _build(self, state, r, y, p):
        e = r - y
        integral = state[0] + self.context.Ts_s * e
        u = self.p(p, "kp_V_per_m") * e + self.p(p, "ki_V_per_m_s") * integral
        return saturate(u, self.context.u_min_V, self.context.u_max_V), ca.vertcat(integral)


@pytest.fixture(scope="session")
def small_problem():
    return parse_problem(SMALL, "small.toml")


@pytest.fixture
def pi_controller(small_problem):
    from studio.simulate import control_context

    return ProportionalIntegral(control_context(small_problem))


@pytest.fixture
def pi_factory():
    """``factory(problem) -> (params=None) -> ProportionalIntegral``."""
    from studio.simulate import control_context

    def make(problem):
        ctx = control_context(problem)
        return lambda params=None: ProportionalIntegral(ctx, params)

    return make
