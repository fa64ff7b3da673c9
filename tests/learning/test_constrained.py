"""The learning step within the voltage range (studio/learning/constrained.py), checked against
cvxpy's QP solver, and ILC on a clip-limited scan against each scenario's own optimal
feedforward (IPOPT on the nonlinear model)."""

import tomllib

import cvxpy as cp
import numpy as np
import pytest

from studio.errors import DesignError
from studio.learning import lifted as lifted_module
from studio.learning.constrained import box_step, normal_inverse
from studio.learning.ilc import run_ilc
from studio.problem import parse_problem


def _box_problem(seed, n=70):
    rng = np.random.default_rng(seed)
    J = np.tril(rng.standard_normal((n, n))) + 3 * np.eye(n)
    e = 5 * rng.standard_normal(n)
    lo = -0.3 * np.abs(rng.standard_normal(n))
    hi = 0.3 * np.abs(rng.standard_normal(n))
    return J, e, lo, hi


@pytest.mark.parametrize("seed", range(6))
def test_box_step_is_the_qp_minimiser(seed):
    J, e, lo, hi = _box_problem(seed)
    rho = 1e-3
    Hinv = normal_inverse(J, rho)
    s = np.linalg.norm(J, 2)
    H = J.T @ J + rho * s * s * np.eye(J.shape[1])
    np.testing.assert_allclose(Hinv @ H, np.eye(J.shape[1]), atol=1e-9)
    d, active = box_step(Hinv, Hinv @ (J.T @ e), lo, hi)
    assert active > 0 and np.all(d >= lo) and np.all(d <= hi)
    # the same QP (predicted next error plus regularisation) by an interior-point solver
    z = cp.Variable(J.shape[1])
    cp.Problem(cp.Minimize(cp.sum_squares(e - J @ z) + rho * s * s * cp.sum_squares(z)),
               [z >= lo, z <= hi]).solve(solver=cp.CLARABEL, tol_gap_abs=1e-13,
                                         tol_gap_rel=1e-13, tol_feas=1e-13)
    np.testing.assert_allclose(d, z.value, atol=1e-8)


def test_a_feasible_step_is_left_alone_and_an_empty_range_refused():
    J, e, lo, hi = _box_problem(0)
    Hinv = normal_inverse(J, 1e-3)
    d_free = Hinv @ (J.T @ e)
    d, active = box_step(Hinv, d_free, d_free - 1, d_free + 1)
    assert active == 0 and np.array_equal(d, d_free)
    with pytest.raises(DesignError, match="empty"):
        box_step(Hinv, d_free, hi, lo)


def _fast_clip():
    """problems/clip.toml on a 20 Hz triangle over 0-10 um: the lower corner at 50 ms needs
    below -20 V (the same 400 um/s as the problem's), 601 samples."""
    with open("problems/clip.toml", "rb") as fh:
        data = tomllib.load(fh)
    data["reference"].update(frequency_Hz=20.0, amplitude_m=5e-6, offset_m=5e-6,
                             duration_s=0.06)
    return parse_problem(data, "problems/clip.toml")


def test_ilc_within_the_range_reaches_each_scenarios_own_optimum():
    from studio.bench.clip import _free_inverse_min_V, open_loop_rms
    from studio.tune.optimal_ff import optimal_feedforward, voltage_bounds

    prob = _fast_clip()
    lo, hi = voltage_bounds(prob)
    assert _free_inverse_min_V(prob) < lo - 3   # the range binds
    sc = prob.scenarios()
    sc = [sc[0], sc[2]]
    res = run_ilc(prob, "ff", trials=6, scenarios=sc)
    assert res.bounded_steps and res.voltage_range_V == (lo, hi)
    assert np.all(res.tables_V >= lo) and np.all(res.tables_V <= hi)
    assert np.all(res.last.u_V >= lo - 1e-9)
    for i, s in enumerate(sc):
        own = optimal_feedforward(prob, scenarios=[s], objective="mean", max_iter=300)
        own_rms = float(open_loop_rms(prob, own.u_cmd_V, [s])[0])
        # the learned table carries the sensor noise (1 nm) and the quantisers the optimum
        # does not see; the own optimum is tens of nm on this corner
        assert own_rms > 5e-9
        assert res.rms_m[-1, i] < 1.05 * own_rms + 1e-9, (i, res.rms_m[-1, i], own_rms)
    # clipping the unconstrained step instead stalls well above it
    clipped = run_ilc(prob, "ff", trials=6, scenarios=sc, design=res.design,
                      constrained=False)
    assert clipped.rms_m[-1].max() > 1.2 * res.rms_m[-1].max()


def test_a_trial_too_large_for_the_memory_is_refused(monkeypatch):
    prob = _fast_clip()
    monkeypatch.setattr(lifted_module, "physical_memory_bytes", lambda: 10 ** 7)
    with pytest.raises(DesignError, match="GB of dense lifted matrices"):
        run_ilc(prob, "ff", trials=1, scenarios=[{}])
