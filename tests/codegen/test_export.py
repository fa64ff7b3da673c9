"""The generated C module: files, interface, C89 rules, no double in float."""

from __future__ import annotations

import re
import subprocess

import casadi as ca
import numpy as np
import pytest

from studio.codegen.errors import CodegenError
from studio.codegen.export import export_controller
from studio.codegen.floatify import find_double_usage, strip_comments_and_strings

U_MIN_V, U_MAX_V = -20.0, 100.0  # as in conftest.py


@pytest.mark.parametrize("prec", ["float", "double"])
def test_files_and_interface(exports, prec):
    ex = exports["pi", prec]
    for f in (ex.header, ex.source, ex.harness, ex.dsk_main):
        assert f.is_file()
    h, c = ex.header.read_text(), ex.source.read_text()
    assert f"void pi_{prec[0]}_init(pi_{prec[0]}_state *s);" in h
    assert f"{prec} pi_{prec[0]}_step(pi_{prec[0]}_state *s, {prec} r_m, {prec} y_m);" in h
    assert f"#define PI_{prec[0].upper()}_N_STATE 2" in h
    assert re.search(rf"static const {prec} pi_{prec[0]}_p\[4\]", c)
    assert re.search(rf"static const {prec} pi_{prec[0]}_state0\[2\]", c)
    assert "casadi_f0" in c  # the CasADi kernel is embedded
    assert ex.to_dict()["n_param"] == 4
    # the hostile-input rules: the default fixed input limit, with its reason, and the reset
    P = f"PI_{prec[0].upper()}"
    one = "1.0f" if prec == "float" else "1.0"
    assert f"#define {P}_INPUT_LIMIT_M {one}\n" in h and "no piezo stage travels a metre" in h
    assert f"#define {P}_RESET_AFTER {ex.reset_after}\n" in h
    assert ex.to_dict()["input_limit_m"] == 1.0


@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
@pytest.mark.parametrize("prec", ["float", "double"])
def test_c89_rules(exports, name, prec):
    ex = exports[name, prec]
    text = strip_comments_and_strings(ex.source.read_text() + ex.header.read_text())
    for banned in ("malloc", "calloc", "free(", "long long", "//", "alloca"):
        assert banned not in text
    assert "casadi_int int" in text


@pytest.mark.parametrize("name", ["pi", "nonlinear", "ss10"])
def test_float_module_has_no_double(exports, name):
    ex = exports[name, "float"]
    for f in ex.module_files:
        assert find_double_usage(f.read_text()) == [], f.name
    c = ex.source.read_text()
    if name == "nonlinear":
        for fn in ("sqrtf(", "tanhf(", "expf(", "powf("):
            assert fn in c
    assert not re.search(r"\b(sqrt|tanh|exp|pow)\s*\(", c)


@pytest.mark.parametrize("prec", ["float", "double"])
def test_every_external_symbol_is_prefixed(exports, tmp_path, prec):
    ex = exports["nonlinear", prec]
    obj = tmp_path / "m.o"
    subprocess.run(["gcc", "-std=c89", "-O2", "-I", str(ex.out_dir), "-c", str(ex.source), "-o",
                    str(obj)], check=True)
    out = subprocess.run(["nm", "-g", "--defined-only", str(obj)], capture_output=True,
                         text=True, check=True).stdout
    names = [ln.split()[-1] for ln in out.splitlines() if ln.strip()]
    assert sorted(names) == sorted([f"{ex.prefix}_init", f"{ex.prefix}_step"])


def test_dsk_skeleton_says_it_is_not_compiled(exports):
    text = exports["pi", "float"].dsk_main.read_text()
    assert "NOT COMPILED" in text and "Code Composer Studio" in text
    assert "pi_f_init(&controller)" in text and "pi_f_step(&controller" in text
    assert "AIC23" in text and "interrupt void timer0_isr" in text
    assert "10000UL" in text  # 1/Ts from Ts_s = 1e-4 s


def test_sparse_outputs_are_densified(tmp_path):
    x = ca.SX.sym("state", 2)
    r, y, p = ca.SX.sym("r"), ca.SX.sym("y"), ca.SX.sym("p", 1)
    xn = ca.SX(2, 1)
    xn[0] = x[0] + p[0] * (r - y)  # entry 1 structurally zero
    f = ca.Function("f", [x, r, y, p], [x[0], xn], ["state", "r", "y", "p"], ["u", "state_next"])
    ex = export_controller(f, [1.0], [0.5, 7.0], "sp", tmp_path, "double", -1, 1)
    assert ex.fun.sparsity_out(1).is_dense()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"prefix": "9bad"}, "not a C identifier"),
        ({"prefix": "casadi_x"}, "clash"),
        ({"precision": "half"}, "precision"),
        ({"u_min_V": 5.0, "u_max_V": 1.0}, "u_min_V < u_max_V"),
        ({"p": [1.0, 2.0]}, "p has 2 entries"),
        ({"state0": [0.0]}, "state0 has 1"),
        ({"p": [np.nan, 1.0, 1.0, 1.0]}, "not finite"),
        ({"p": [1e39, 1.0, 1.0, 1.0], "precision": "float"}, "overflows single"),
        ({"input_limit_m": 0.0}, "input_limit_m"),
        ({"input_limit_m": np.inf}, "input_limit_m"),
        ({"input_limit_m": 1e39, "precision": "float"}, "at most"),
    ],
)
def test_bad_arguments_are_one_line_errors(cases, tmp_path, kwargs, match):
    case = cases["pi"]
    args = dict(fun=case.fun, p=case.p, state0=case.state0, prefix="ok", out_dir=tmp_path,
                precision="double", u_min_V=U_MIN_V, u_max_V=U_MAX_V)
    args.update(kwargs)
    with pytest.raises(CodegenError, match=match) as err:
        export_controller(**args)
    assert "\n" not in str(err.value)


def test_wrong_signature_is_refused(tmp_path):
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [x])
    with pytest.raises(CodegenError, match="inputs"):
        export_controller(f, [], [], "bad", tmp_path, "double", -1, 1)


_CSL_STUBS = {
    "csl.h": "typedef short Int16; typedef unsigned int Uint32; void CSL_init(void);\n",
    "csl_irq.h": "void IRQ_map(Uint32 e, int n); void IRQ_reset(Uint32 e);\n"
                 "void IRQ_enable(Uint32 e); void IRQ_nmiEnable(void);\n"
                 "Uint32 IRQ_globalEnable(void);\n",
    "csl_timer.h": "typedef void *TIMER_Handle;\n"
                   "typedef struct { Uint32 ctl; Uint32 prd; Uint32 cnt; } TIMER_Config;\n"
                   "#define TIMER_DEV0 0\n#define TIMER_OPEN_RESET 1u\n"
                   "#define TIMER_FMKS(reg, field, sym) 0u\n"
                   "TIMER_Handle TIMER_open(int dev, Uint32 flags);\n"
                   "void TIMER_config(TIMER_Handle h, TIMER_Config *c);\n"
                   "Uint32 TIMER_getEventId(TIMER_Handle h); void TIMER_start(TIMER_Handle h);\n",
    "dsk6713.h": "void DSK6713_init(void);\n",
    "dsk6713_aic23.h": "typedef int DSK6713_AIC23_CodecHandle;\n",
}


@pytest.mark.parametrize("prec", ["float", "double"])
def test_dsk_skeleton_parses_against_stub_headers(exports, tmp_path, prec):
    # TI's headers are not available; stubs of the few declarations used catch typos in the
    # skeleton (it is not a build: the real CSL and the TI compiler decide).
    for name, text in _CSL_STUBS.items():
        (tmp_path / name).write_text(text)
    ex = exports["pi", prec]
    proc = subprocess.run(["gcc", "-std=c89", "-fsyntax-only", "-Dinterrupt=", "-I",
                           str(tmp_path), "-I", str(ex.out_dir), str(ex.dsk_main)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "error" not in proc.stderr


def test_stateless_controller(tmp_path):
    # A static map (feedforward without memory): empty state and parameter vectors.
    x, p = ca.SX.sym("state", 0), ca.SX.sym("p", 0)
    r, y = ca.SX.sym("r"), ca.SX.sym("y")
    u = ca.fmin(ca.fmax(r * 1e6 + 2 * ca.tanh(r / 1e-6), U_MIN_V), U_MAX_V)
    f = ca.Function("ff_step", [x, r, y, p], [u, ca.SX(0, 1)], ["state", "r", "y", "p"],
                    ["u", "state_next"])
    from studio.codegen.verify import verify

    for prec in ("float", "double"):
        ex = export_controller(f, [], [], "ff", tmp_path / prec, prec, U_MIN_V, U_MAX_V)
        assert "#define FF_N_STATE 0" in ex.header.read_text()
        res = verify(ex, compilers=["gcc"], sanitize=False, cross=False)
        assert res.ok, res.problems
