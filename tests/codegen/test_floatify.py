"""Single-precision rewrite of CasADi's C and the double-usage scan."""

from __future__ import annotations

import numpy as np
import pytest

from studio.codegen.floatify import (
    c_float_literal,
    find_double_usage,
    floatify,
    math_declarations,
    strip_comments_and_strings,
)


def test_literals_become_float_rounded_once():
    src = "a3=1.0000000000000001e-01;\na3=-2.;\na0=(2.*a1);\nx=3e+00;\ny=.5;\nz=a12;\n"
    out = floatify(src).source
    assert "a3=0.1f;" in out and "a3=-2.0f;" in out and "(2.0f*a1)" in out
    assert "x=3.0f;" in out and "y=0.5f;" in out and "z=a12;" in out
    assert find_double_usage(out) == []


def test_calls_become_float_functions_but_helpers_stay():
    src = "a=sqrt(b); c=casadi_fabs(d); e=tanh (f); g=pow(a,b); h=atan2(a,b);\n"
    out = floatify(src).source
    assert "sqrtf(b)" in out and "casadi_fabs(d)" in out and "tanhf (f)" in out
    assert "powf(a,b)" in out and "atan2f(a,b)" in out


def test_comments_and_strings_are_untouched():
    src = '/* sqrt(2.5) */ const char *s = "1.5 exp(x)"; a=1.5;\n'
    out = floatify(src).source
    assert "/* sqrt(2.5) */" in out and '"1.5 exp(x)"' in out and "a=1.5f;" in out
    assert strip_comments_and_strings(src).count("\n") == src.count("\n")


def test_out_of_range_constants_are_reported():
    res = floatify("a=1.0000000000000000e-300; b=1.0e+300;\n")
    assert "a=0.0f;" in res.source and "b=((float)HUGE_VAL);" in res.source
    assert len(res.warnings) == 2
    assert find_double_usage(res.source) == []


@pytest.mark.parametrize("value", [0.1, -20.0, 1e-5, 2.0 / 3.0, 3.4e38, 1e-40, 123456789.0])
def test_float_literal_round_trips(value):
    lit = c_float_literal(value)
    assert lit.endswith("f")
    assert np.float32(float(lit[:-1])) == np.float32(value)


def test_scan_finds_every_kind_of_double():
    src = "double a; float b = 1.5; c = sqrt(b); d = HUGE_VAL; e = (float)HUGE_VAL; f = 2.0f;\n"
    kinds = sorted(u.kind for u in find_double_usage(src))
    assert kinds == ["HUGE_VAL", "call", "keyword", "literal"]


def test_math_declarations_cover_c99_functions_only_where_needed():
    dec_f = math_declarations("a=sqrtf(b); c=powf(a,b);", "float", "X_HAVE_C99_MATH")
    assert "extern float sqrtf(float);" in dec_f and "extern float powf(float, float);" in dec_f
    assert "X_HAVE_C99_MATH" in dec_f
    assert math_declarations("a=sqrt(b); c=tanh(d);", "double", "X") == ""
    assert "extern double erf(double);" in math_declarations("a=erf(b);", "double", "X")
