"""The tuning objective: its value equals an independent simulation, its exact derivatives match
finite differences, and the parameter scaling round-trips."""

import numpy as np
import pytest

from studio.simulate import simulate
from studio.tune.objective import Scaling, TuningObjective


def test_scaling_round_trip():
    sc = Scaling.from_bounds({"a": (1e-3, 1e3), "b": (-1.0, 2.0)})
    assert list(sc.log) == [True, False]
    params = {"a": 0.5, "b": -0.25}
    back = sc.to_params(sc.to_z(params))
    assert back["a"] == pytest.approx(0.5, rel=1e-14) and back["b"] == pytest.approx(-0.25)
    assert np.allclose(sc.z_lower, [-3, -1]) and np.allclose(sc.z_upper, [3, 2])


def test_reversed_bounds_are_refused():
    from studio.errors import DesignError

    with pytest.raises(DesignError, match="reversed"):
        Scaling.from_bounds({"a": (2.0, 1.0)})


def test_objective_equals_simulation_rms(small_problem, pi_controller):
    """With exact quantisers the objective is the RMS of the simulated nominal error."""
    sc = Scaling.from_bounds(pi_controller.tunable())
    obj = TuningObjective(small_problem, pi_controller, sc, small_problem.scenarios(),
                          quantize="exact", jit=False)
    J = obj.value(sc.to_z(pi_controller.params))
    res = simulate(small_problem, pi_controller, scenarios=small_problem.scenarios())
    rms = np.sqrt(np.mean((res.r_m[None, :] - res.x_m) ** 2, axis=1))
    assert J.shape == (len(small_problem.scenarios()),)
    np.testing.assert_allclose(J, rms, rtol=1e-10)


@pytest.mark.parametrize("tuned", [["kp_V_per_m", "ki_V_per_m_s"], ["ki_V_per_m_s"]])
def test_sensitivities_match_finite_differences(small_problem, pi_controller, tuned):
    """Exact sensitivities (all or a subset of the parameters tuned) against central differences."""
    sc = Scaling.from_bounds({k: pi_controller.tunable()[k] for k in tuned})
    obj = TuningObjective(small_problem, pi_controller, sc, small_problem.scenarios(), jit=False)
    z = sc.to_z(pi_controller.params)
    J, dJ = obj.value_and_jacobian(z)
    np.testing.assert_allclose(J, obj.value(z), rtol=1e-12)
    h = 1e-6
    for i in range(len(z)):
        dz = np.zeros_like(z)
        dz[i] = h
        fd = (obj.value(z + dz) - obj.value(z - dz)) / (2 * h)
        np.testing.assert_allclose(dJ[:, i], fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


def test_batch_equals_single_evaluations(small_problem, pi_controller):
    sc = Scaling.from_bounds(pi_controller.tunable())
    obj = TuningObjective(small_problem, pi_controller, sc, small_problem.scenarios(), jit=False)
    Z = np.array([sc.to_z(pi_controller.params), sc.to_z(pi_controller.params) + 0.3])
    B = obj.batch(Z)
    for k in range(2):
        np.testing.assert_allclose(B[k], obj.value(Z[k]), rtol=1e-12)


def test_zero_lower_bound_is_optimised_in_log_scale():
    """An integral gain in [0, 1e10] must not be stepped linearly (one step would reach 1e9)."""
    sc = Scaling.from_bounds({"ki": (0.0, 1e10)})
    assert sc.log[0] and sc.z_lower[0] == pytest.approx(1.0) and sc.z_upper[0] == pytest.approx(10)
    # the floor stands for 0 exactly; just above it the gain is positive
    assert sc.to_params(sc.to_z({"ki": 0.0}))["ki"] == 0.0
    assert sc.to_params(sc.z_lower + 0.005)["ki"] == 0.0
    assert sc.to_params(sc.z_lower + 0.05)["ki"] == pytest.approx(10 ** 1.05)


def test_a_negative_range_is_optimised_in_log_of_its_magnitude():
    import casadi as ca

    from studio.tune.objective import Scaling

    s = Scaling.from_bounds({"k": (-1e6, -1e4), "t": (1e-3, 1.0), "c": (-1.0, 1.0)})
    assert list(s.z_lower) == [4.0, -3.0, -1.0] and list(s.z_upper) == [6.0, 0.0, 1.0]
    z = s.to_z({"k": -3e5, "t": 0.1, "c": 0.25})
    assert z[0] == pytest.approx(np.log10(3e5)) and z[2] == 0.25
    back = s.to_params(z)
    assert back["k"] == pytest.approx(-3e5, rel=1e-14) and back["c"] == 0.25
    zz = ca.MX.sym("z", 3)
    sym = ca.Function("f", [zz], [ca.vertcat(*s.symbolic(zz))])
    assert np.allclose(np.array(sym(z)).ravel(), [back["k"], back["t"], back["c"]], rtol=1e-14)


def test_the_chain_rule_of_a_negative_range_matches_a_difference():
    from types import SimpleNamespace

    from studio.tune.objective import Scaling

    s = Scaling.from_bounds({"k": (-1e6, -1e4), "t": (1e-3, 1.0)})
    ctrl = SimpleNamespace(param_names=["k", "t"], param_vector=lambda: np.array([-1e5, 0.1]))
    obj = SimpleNamespace(controller=ctrl, scaling=s)
    z = s.to_z({"k": -3e5, "t": 0.1})
    _, d = TuningObjective._pc_and_dpc(obj, z)
    h = 1e-7
    for i in range(2):
        dz = np.zeros(2)
        dz[i] = h
        fd = (TuningObjective._pc_and_dpc(obj, z + dz)[0] - TuningObjective._pc_and_dpc(
            obj, z - dz)[0]) / (2 * h)
        assert fd[i] == pytest.approx(d[i, i], rel=1e-6)
