"""The float32 evaluator: an independent single-precision reading of the CasADi algorithm."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from studio.codegen.errors import CodegenError
from studio.codegen.float32_eval import Float32Evaluator, evaluate_float32


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
def test_agrees_with_casadi_double(cases, name):
    # Single steps from random states: float32 rounding of inputs and operations gives about
    # 1e-7 relative; 2e-6 leaves room for the condition of the expressions, not for a wrong op.
    # Errors of 1e-6 m keep the PI out of saturation, where its back-calculation cancels terms
    # of 100 V to a state of 0.1 V and the relative error of the state grows accordingly.
    case = cases[name]
    ev = Float32Evaluator(case.fun)
    rng = np.random.default_rng(0)
    p32 = case.p.astype(np.float32).astype(float)
    for _ in range(50):
        x = (case.state0 + rng.standard_normal(case.state0.size) * 1e-6)
        x = x.astype(np.float32).astype(float)
        r, y = (np.float32(v) for v in rng.standard_normal(2) * 1e-6)
        u32, xn32 = ev(x, float(r), float(y), p32)
        u64, xn64 = case.fun(x, float(r), float(y), p32)
        assert _rel(u32, np.array(u64).ravel()) < 2e-6
        assert _rel(xn32, np.array(xn64).ravel()) < 2e-6
        assert u32.dtype == np.float32


def test_every_supported_operation_matches_casadi():
    x = ca.SX.sym("x", 3)
    a, b, c = x[0], x[1], x[2]
    exprs = [a + b, a - b, a * b, a / b, -a, a**2, 2 * a, 1 / a, ca.sqrt(a), ca.exp(b),
             ca.log(a), ca.sin(b), ca.cos(b), ca.tan(b), ca.asin(c), ca.acos(c), ca.atan(b),
             ca.sinh(b), ca.cosh(b), ca.tanh(b), ca.asinh(b), ca.acosh(a + 1), ca.atanh(c),
             ca.log1p(a), ca.expm1(b), ca.floor(b), ca.ceil(b), ca.erf(b), ca.fabs(b),
             ca.sign(b), ca.fmin(a, b), ca.fmax(a, b), ca.fmod(a, b), ca.atan2(a, b),
             ca.hypot(a, b), ca.copysign(a, b), a**b, a**2.5, a < b, a <= b, a == b, a != b,
             ca.logic_and(a, b), ca.logic_or(a, c), ca.logic_not(c), ca.if_else(a < b, a, c),
             ca.remainder(a, b)]
    f = ca.Function("ops", [x], [ca.vertcat(*exprs)])
    for v in ([1.7, -0.6, 0.3], [0.4, 2.2, -0.9], [3.0, 0.0 + 1e-3, 0.0]):
        got = evaluate_float32(f, v)[0]
        ref = np.array(f(np.float32(v).astype(float))).ravel()
        np.testing.assert_allclose(got, ref, rtol=2e-6, atol=2e-7)


def test_fmax_follows_the_c89_ternary_for_nan():
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.fmax(x[0], x[1]), ca.fmin(x[0], x[1])])
    hi, lo = evaluate_float32(f, [np.nan, 1.0])
    assert hi[0] == 1.0 and lo[0] == 1.0  # x>y ? x : y with x = NaN yields y


def test_rejects_wrong_sizes_and_free_symbols():
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [x * 2])
    with pytest.raises(CodegenError, match="needs 2 values"):
        evaluate_float32(f, [1.0])
    z = ca.SX.sym("z")
    with pytest.raises(Exception):
        Float32Evaluator(ca.Function("g", [x], [x * z], {"allow_free": True}))


def test_mx_function_is_expanded():
    x = ca.MX.sym("x", 2)
    f = ca.Function("f", [x], [ca.sqrt(x) * 0.5])
    np.testing.assert_allclose(evaluate_float32(f, [4.0, 9.0])[0], [1.0, 1.5])
