"""The end-to-end flow: every controller exported, compiled, checked and run in the loop.

The closed-loop checks use a short horizon of the thesis problem (the start-up ramp, where the
feedforward, the feedback and the saturation-free tracking all act); the whole 10 s benchmark
runs in the tests marked slow.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from studio.codegen import build as _build
from studio.codegen.export import export_controller
from studio.codegen.flow import BUDGET_CYCLES, codegen
from studio.codegen.verify import DOUBLE_REL_TOL, FLOAT_ULP_TOL, compare_open_loop
from studio.errors import StudioError
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]
THESIS = ROOT / "problems" / "thesis.toml"
CONTROLLERS = ["ff", "ff-pid", "imc", "imc2dof", "mimc", "fuzzy", "pid"]
PRECISIONS = ["float", "double"]
#: Short closed-loop horizon of the fast tests, s (1001 samples at 10 kHz).
SHORT_S = 0.1


@pytest.fixture(scope="module")
def problem():
    return load_problem(THESIS)


@pytest.fixture(scope="module")
def verified(problem, tmp_path_factory):
    """Every controller in both precisions through ``codegen(verify=True)`` on the short horizon.

    The compiler runs dominate and are subprocesses, so two flows overlap.
    """
    root = tmp_path_factory.mktemp("flow")

    def one(key):
        name, prec = key
        return key, codegen(problem, name, precision=prec, out_dir=root / f"{name}_{prec}",
                            verify=True, sil_horizon_s=SHORT_S, callgrind_steps=500)

    keys = [(n, p) for n in CONTROLLERS for p in PRECISIONS]
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, keys))


@pytest.mark.parametrize("prec", PRECISIONS)
@pytest.mark.parametrize("name", CONTROLLERS)
def test_generated_c_is_verified(verified, name, prec):
    res = verified[name, prec]
    assert res.ok, res.problems
    vr = res.verify_result
    hosts = set(_build.find_host_compilers())
    cross = _build.find_cross_compiler() is not None
    if hosts == {"gcc", "clang"} and cross:
        assert not vr.skipped, vr.skipped  # every compiler, the sanitizers and callgrind ran
    assert hosts <= set(res.compilers)
    assert all(rec.ok for rec in vr.compiles)
    assert vr.sanitizer.ok and vr.sanitizer.n_steps == 400
    if cross:
        assert vr.cross.compile.ok
        if prec == "float":
            assert vr.cross.ok
    assert not vr.double_uses
    assert vr.harness_max_abs_du_V == 0.0
    assert vr.comparison.passed


@pytest.mark.parametrize("prec", PRECISIONS)
@pytest.mark.parametrize("name", CONTROLLERS)
def test_sil_matches_python(verified, name, prec):
    sil = verified[name, prec].sil
    assert sil.n_samples == 1001 and sil.n_rejected == 0
    if prec == "double":
        assert sil.max_rel_du <= DOUBLE_REL_TOL
        # Double C and CasADi perform the same IEEE operations: the loops do not part at all.
        assert sil.closed_loop_max_abs_du_V <= DOUBLE_REL_TOL * 100
        assert sil.sil_rms_m == pytest.approx(sil.python_rms_m, rel=1e-9)
    else:
        assert sil.max_ulp <= FLOAT_ULP_TOL
    assert sil.rms_rel_diff <= 0.01
    assert sil.passed
    # The C loop's own record: the C drove the plant, the model only followed.
    tr = sil.sil
    np.testing.assert_allclose(tr.u_cmd_V, tr.u_twin_V, rtol=0, atol=sil.max_abs_du_V)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_result_summary(verified, name):
    res = verified[name, "float"]
    d = res.to_dict()
    for key in ("controller", "precision", "files", "compilers", "max_abs_du_V", "sil_rms_m",
                "python_rms_m", "instructions_per_step"):
        assert key in d
    assert d["controller"] == name and d["precision"] == "float"
    # named relative to the output directory, which holds them
    assert d["files"] == [
        f"{res.export.prefix}.h", f"{res.export.prefix}.c", "main.c", "dsk6713_main.c"]
    assert all((res.out_dir / f).is_file() for f in d["files"])
    assert 0 < d["instructions_per_step"] < BUDGET_CYCLES
    assert d["loop_check"]["max_abs_dx_m"] <= 1e-15 * d["loop_check"]["x_scale_m"]
    text = (res.out_dir / "codegen.json").read_text()
    saved = json.loads(text)
    assert saved["controller"] == name and saved["ok"] is True
    assert saved["instructions_per_step"] == d["instructions_per_step"]
    assert saved["files"] == d["files"] and "out_dir" not in saved


@pytest.mark.parametrize("name", ["ff", "imc"])
def test_records_carry_no_machine_path(verified, name):
    """The output and its temporary sibling live in one directory: none of it is named."""
    res = verified[name, "double"]
    where = str(res.out_dir.parent)
    vd = res.verify_result.to_dict()
    for d in (res.to_dict(), vd, json.loads((res.out_dir / "codegen.json").read_text())):
        assert where not in json.dumps(d)
    assert vd["library"].startswith("build/lib") and vd["export"]["files"][1] == f"{name}.c"
    gcc = vd["compiles"][0]["command"].split()
    assert gcc[gcc.index("-I") + 1] == "." and gcc[gcc.index("-c") + 1] == f"{name}.c"
    assert gcc[gcc.index("-o") + 1].startswith("build/")
    # the records moved with the directory: what they name exists
    vr = res.verify_result
    assert vr.export.out_dir == res.export.out_dir == res.out_dir
    assert vr.library.is_file() and vr.library.parent == res.out_dir / "build"


def test_output_written_atomically(problem, tmp_path):
    out = tmp_path / "ff"
    res = codegen(problem, "ff", out_dir=out)
    assert res.export.out_dir == out and res.export.header.parent == out
    assert sorted(p.name for p in out.iterdir()) == [
        ".studio-files", "codegen.json", "dsk6713_main.c", "ff.c", "ff.h", "main.c"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no leftovers
    assert json.loads((out / "codegen.json").read_text())["files"] == [
        "ff.h", "ff.c", "main.c", "dsk6713_main.c"]
    before = (out / "ff.c").read_text()
    with pytest.raises(StudioError, match="not empty; pass --force"):
        codegen(problem, "ff", out_dir=out, precision="double")
    assert (out / "ff.c").read_text() == before
    codegen(problem, "ff", out_dir=out, precision="double", force=True)
    assert "double" in (out / "ff.c").read_text() and (out / "ff.c").read_text() != before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_failed_export_leaves_nothing(problem, tmp_path):
    out = tmp_path / "bad"
    with pytest.raises(StudioError, match="prefix"):
        codegen(problem, "ff", out_dir=out, prefix="9bad")
    assert not out.exists() and not list(tmp_path.iterdir())


def _prose(text: str) -> str:
    """A C comment block as one line of words (independent of the wrapping)."""
    return " ".join(" ".join(ln.strip().lstrip("/*").strip() for ln in text.splitlines()).split())


def test_header_documents_the_preview(problem, tmp_path):
    res = codegen(problem, "ff-pid", out_dir=tmp_path / "x")
    head = _prose(res.export.header.read_text())
    P = res.preview_samples
    assert P > 0
    assert f"r(t_{{k+{P}}})" in head
    assert "computes the reference velocity and acceleration online" in head
    assert "no limit on the trajectory's length" in head
    assert "very function that was simulated and tuned" in head
    assert "lambda" not in head  # no IMC parameters in an ff-pid
    res = codegen(problem, "imc", out_dir=tmp_path / "y")
    head = _prose(res.export.header.read_text())
    assert "r_m = r(t_k)" in head and "preview" not in head


def test_params_and_options(problem, tmp_path):
    res = codegen(problem, "imc", params={"lambda_s": 2e-3}, filter_order=3,
                  out_dir=tmp_path / "imc3")
    assert res.options == {"filter_order": 3} and res.params["lambda_s"] == 2e-3
    assert res.export.n_state == 3 + 2 + 1
    assert res.export.p.tolist() == [2e-3]
    with pytest.raises(StudioError, match="unknown parameter"):
        codegen(problem, "imc", params={"nope": 1.0}, out_dir=tmp_path / "z")
    with pytest.raises(StudioError, match="unknown controller"):
        codegen(problem, "nope", out_dir=tmp_path / "z")
    with pytest.raises(StudioError, match="precision"):
        codegen(problem, "imc", precision="half", out_dir=tmp_path / "z")
    assert not (tmp_path / "z").exists()


def test_truth_tests_compile_under_clang(tmp_path):
    """CasADi writes if_else and the logical operations with a real as the condition; the module
    must spell them as comparisons or clang's -Wfloat-conversion fails the strict build."""
    x = ca.SX.sym("state", 1)
    r, y = ca.SX.sym("r"), ca.SX.sym("y")
    p = ca.SX.sym("p", 1)
    e = r - y
    c_and = ca.logic_and(e > 0, x[0] < 1)
    c_or = ca.logic_or(e < -1e-6, ca.logic_not(x[0] > 0))
    u = ca.if_else(c_and, p[0] * e, -p[0] * e) + ca.if_else(c_or, 1.0, 0.0)
    fun = ca.Function("logic_step", [x, r, y, p], [ca.fmin(ca.fmax(u, -20), 100), x + e],
                      ["state", "r", "y", "p"], ["u", "state_next"])
    r_in, y_in = np.linspace(-2e-6, 2e-6, 50), np.zeros(50)
    for prec in PRECISIONS:
        ex = export_controller(fun, [1e6], [0.0], f"logic_{prec[0]}", tmp_path / prec, prec,
                               -20.0, 100.0)
        text = ex.source.read_text()
        assert "&&" in text and "!=0" in text
        for cc in _build.find_host_compilers():
            assert _build.compile_module(ex, tmp_path / "b", cc, "-O2").ok
        assert compare_open_loop(ex, r_in, y_in, build_dir=tmp_path / "b").passed


@pytest.mark.slow
@pytest.mark.parametrize("prec", PRECISIONS)
def test_full_benchmark_sil(problem, tmp_path, prec):
    """The whole 10 s benchmark in the loop (ff-pid: feedforward and feedback)."""
    res = codegen(problem, "ff-pid", precision=prec, out_dir=tmp_path / "full", verify=True)
    assert res.ok, res.problems
    assert res.sil.n_samples == problem.time_s().size
    assert res.loop_check["max_abs_dx_m"] <= 1e-19
    assert res.sil.rms_rel_diff <= 0.01


@pytest.mark.slow
def test_bench_codegen(tmp_path):
    from studio.bench.codegen import BENCH_CONTROLLERS, run_bench_codegen

    out = tmp_path / "bench.json"
    res = run_bench_codegen(out, problem_path=THESIS, n_steps=2000)
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert set(res["controllers"]) == set(BENCH_CONTROLLERS) and not res["failed"]
    assert res["budget_cycles"] == 9000 and res["target_instructions"] == 2000
    assert res["within_target"], res["max_instructions_per_step"]
    with pytest.raises(StudioError, match="--force"):
        run_bench_codegen(out, problem_path=THESIS)
