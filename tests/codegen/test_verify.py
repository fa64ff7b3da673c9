"""The compiled C equals its model, step by step, and verify() runs the whole list."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from studio.codegen.export import export_controller
from studio.codegen.sil import CController, ModelController
from studio.codegen.verify import (
    DOUBLE_REL_TOL,
    FLOAT_ULP_TOL,
    compare_open_loop,
    verify,
    with_faults,
)

U_MIN_V, U_MAX_V = -20.0, 100.0  # as in conftest.py


@pytest.fixture(scope="module")
def controllers(exports, tmp_path_factory):
    build = tmp_path_factory.mktemp("sil")
    return {k: CController.from_export(ex, build) for k, ex in exports.items()}


@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
def test_double_agrees_with_casadi(exports, controllers, inputs, name):
    cmp = compare_open_loop(exports[name, "double"], *inputs, controllers[name, "double"])
    assert cmp.max_rel_du <= DOUBLE_REL_TOL and cmp.passed
    assert cmp.max_abs_dx <= 1e-12 * max(1.0, np.max(np.abs(controllers[name, "double"].state)))


@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
def test_float_agrees_with_float32_evaluator(exports, controllers, inputs, name):
    cmp = compare_open_loop(exports[name, "float"], *inputs, controllers[name, "float"])
    assert cmp.max_ulp <= FLOAT_ULP_TOL and cmp.passed, cmp.to_dict()


@pytest.mark.parametrize("name", ["pi", "nonlinear"])
def test_float_is_close_to_double(exports, controllers, inputs, name):
    # Sanity check of the float build against the double model: single precision over 400 steps
    # of an integrating controller stays within ~1e-5 of the output scale.
    controllers[name, "float"].init()
    u_f = controllers[name, "float"].run(*inputs)
    cmp = compare_open_loop(exports[name, "double"], *inputs, controllers[name, "double"])
    assert np.max(np.abs(u_f - cmp.u_ref_V)) <= 1e-5 * np.max(np.abs(cmp.u_ref_V))


def test_pi_exercises_saturation(exports, controllers, inputs):
    u = compare_open_loop(exports["pi", "double"], *inputs, controllers["pi", "double"]).u_c_V
    assert np.any(u == U_MIN_V)


@pytest.mark.parametrize("prec", ["float", "double"])
@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
def test_non_finite_inputs_keep_output_within_limits(exports, controllers, inputs, prec, name):
    r, y = with_faults(*inputs, every=11)
    ctl = controllers[name, prec]
    cmp = compare_open_loop(exports[name, prec], r, y, ctl)
    assert cmp.passed, cmp.to_dict()
    n_bad = int(np.sum(~np.isfinite(r) | ~np.isfinite(y)))
    assert ctl.n_rejected == n_bad > 0
    assert np.all(np.isfinite(cmp.u_c_V))
    assert np.all((cmp.u_c_V >= U_MIN_V) & (cmp.u_c_V <= U_MAX_V))
    assert np.all(np.isfinite(ctl.state))
    # A rejected step holds the previous output.
    k = int(np.flatnonzero(~np.isfinite(r) | ~np.isfinite(y))[0])
    assert cmp.u_c_V[k] == cmp.u_c_V[k - 1]


def _square_case():
    x = ca.SX.sym("state", 1)
    r, y, p = ca.SX.sym("r"), ca.SX.sym("y"), ca.SX.sym("p", 1)
    e = r - y
    return ca.Function("sq_step", [x, r, y, p], [ca.fmin(ca.fmax(x[0], -20.0), 100.0),
                                                  x + p[0] * e * e],
                       ["state", "r", "y", "p"], ["u", "state_next"])


@pytest.mark.parametrize("prec, huge_m", [("float", 1e30), ("double", 1e200)])
def test_overflow_inside_the_kernel_is_rejected(tmp_path, prec, huge_m):
    # A finite but huge measurement makes e*e overflow to inf in the state update: the step
    # must be rejected like a non-finite input, and the state must stay finite.  The input limit
    # is set above the measurement so that the kernel, not the input check, meets it.
    f = _square_case()
    ex = export_controller(f, [1e12], [0.5], "sq", tmp_path, prec, U_MIN_V, U_MAX_V,
                           input_limit_m=10 * huge_m)
    ctl = CController.from_export(ex, tmp_path / "build")
    u0 = ctl.step(1e-6, 0.0)
    x0 = ctl.state
    u1 = ctl.step(0.0, huge_m)
    assert u1 == u0 == 0.5 and ctl.n_rejected == 1
    np.testing.assert_array_equal(ctl.state, x0)
    assert np.all(np.isfinite(ctl.state))
    model = ModelController(ex)
    np.testing.assert_array_equal(model.run([1e-6, 0.0], [0.0, huge_m]), [u0, u1])
    assert model.n_rejected == 1
    # the same measurement beyond the default limit of 1 m is rejected before the kernel
    ex1 = export_controller(f, [1e12], [0.5], "sq1", tmp_path / "lim", prec, U_MIN_V, U_MAX_V)
    ctl1 = CController.from_export(ex1, tmp_path / "lim" / "build")
    assert ctl1.run([1e-6, 0.0, 0.0], [0.0, 1.5, 1.0]).tolist() == [0.5, 0.5, 1.5]
    assert ctl1.n_rejected == 1 and ctl1.n_reset == 0
    assert ctl1.state[0] > 1e12 * 0.99  # 1 m is accepted: 1e12 * 1 m^2 added


@pytest.mark.parametrize("prec", ["float", "double"])
def test_state_that_keeps_overflowing_is_reset(tmp_path, prec):
    # x_next = g x + e with a huge g: the state overflows after a few steps whatever the input;
    # after RESET_AFTER rejected results in a row it restarts from state0.  The model agrees.
    x = ca.SX.sym("state", 1)
    r, y, p = ca.SX.sym("r"), ca.SX.sym("y"), ca.SX.sym("p", 1)
    f = ca.Function("grow_step", [x, r, y, p], [ca.fmin(ca.fmax(1e6 * x[0], -20.0), 100.0),
                                                 p[0] * x + (r - y)],
                    ["state", "r", "y", "p"], ["u", "state_next"])
    ex = export_controller(f, [1e18], [0.0], "grow", tmp_path, prec, U_MIN_V, U_MAX_V)
    ctl = CController.from_export(ex, tmp_path / "build")
    rs = np.full(60, 1e-6)
    u = ctl.run(rs, np.zeros_like(rs))
    assert ctl.n_reset > 0 and ctl.n_rejected == ctl.n_reset * ex.reset_after
    assert np.all(np.isfinite(u)) and np.all((u >= U_MIN_V) & (u <= U_MAX_V))
    assert np.all(np.isfinite(ctl.state))
    cmp = compare_open_loop(ex, rs, np.zeros_like(rs), ctl)
    assert cmp.passed and cmp.n_rejected_c == cmp.n_rejected_ref, cmp.to_dict()


@pytest.mark.parametrize("prec", ["float", "double"])
@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
def test_model_follows_the_c_on_hostile_inputs(exports, controllers, inputs, prec, name):
    # Out-of-range, huge and subnormal samples: the Python model applies the C's rules.
    r, y = (np.array(a, dtype=float) for a in inputs)
    hostile = [1.5, -3.0, 1e30, 1e-40, -1e-45, 1e-310, 1.0, -1.0, np.nan]
    for j, k in enumerate(range(5, r.size, 13)):
        (r if j % 2 == 0 else y)[k] = hostile[j % len(hostile)]
    cmp = compare_open_loop(exports[name, prec], r, y, controllers[name, prec])
    assert cmp.passed, cmp.to_dict()
    assert cmp.n_rejected_c == cmp.n_rejected_ref > 0


def test_comparison_can_fail(controllers, inputs, cases, tmp_path):
    # The C of one parameter set against the model of another must be caught.
    case = cases["pi"]
    other = export_controller(case.fun, case.p * 1.0001, case.state0, "pi_d", tmp_path,
                              "double", U_MIN_V, U_MAX_V)
    cmp = compare_open_loop(other, *inputs, controllers["pi", "double"])
    assert not cmp.passed and cmp.max_rel_du > 1e-6


@pytest.mark.parametrize("prec", ["float", "double"])
def test_verify_runs_everything(exports, inputs, tmp_path, prec):
    res = verify(exports["nonlinear", prec], *inputs, build_dir=tmp_path)
    assert res.ok, res.problems
    assert len(res.compiles) >= 3
    assert res.comparison is not None and res.comparison.passed
    assert res.harness_max_abs_du_V == 0.0
    assert res.sanitizer is not None and (res.sanitizer.ok or res.sanitizer.skipped)
    assert res.to_dict()["ok"]


def test_output_agreement_criteria():
    from studio.codegen.verify import output_agreement

    u = np.array([1.0, -2.0])
    same = output_agreement(u, u, "double")
    assert same.max_abs_du_V == 0.0 and same.max_rel_du == 0.0 and same.within_tol
    assert np.isnan(same.max_ulp)
    two_ulp = output_agreement(np.array([1.0 + 2.0 ** -22]), np.array([1.0]), "float")
    assert two_ulp.max_ulp == 2.0 and two_ulp.within_tol  # float32 spacing at 1 is 2**-23
    assert not output_agreement(np.array([1.0 + 2.0 ** -20]), np.array([1.0]), "float").within_tol
    off_zero = output_agreement(np.array([1e-9]), np.array([0.0]), "double")
    assert off_zero.max_rel_du == np.inf and not off_zero.within_tol
    empty = output_agreement(np.array([]), np.array([]), "float")
    assert empty.max_abs_du_V == 0.0 and empty.max_ulp == 0.0 and empty.within_tol
