"""A wave table exported to C (studio/codegen/table_export.py, ``studio codegen table``): built
with gcc and compared, sample by sample, with the Python ``TableFeedForward`` playing it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.codegen.build import build_harness, build_shared_library, run_harness, write_inputs
from studio.codegen.errors import CodegenError
from studio.codegen.table_export import TableCController, TableModel, export_table
from studio.controllers.registry import with_table_feedforward
from studio.controllers.table_file import write_table_file

ROOT = Path(__file__).resolve().parents[2]
SCAN = ROOT / "problems" / "scan.toml"

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not on PATH")


@pytest.fixture(scope="module")
def scan():
    from studio.problem import load_problem

    return load_problem(SCAN)


@pytest.fixture(scope="module")
def table_ctrl(scan):
    from studio.simulate import control_context

    return with_table_feedforward("ff", control_context(scan))


def _table(n=400, seed=5):
    """A table that crosses both voltage limits, with values that are no float32 numbers."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    return 40.0 + 75.0 * np.sin(2 * np.pi * k / 61) + rng.standard_normal(n) / 3.0


def _python_commands(ctrl, table_V, n_steps):
    """The commands of the Python TableFeedForward, its CasADi step called sample by sample with
    the reference input [r_k, v_k], v_k the table's sample k (its last one after the table)."""
    fun = ctrl.function()
    p, x = ctrl.param_vector(), ctrl.init()
    out = []
    for k in range(n_steps):
        v = table_V[min(k, table_V.size - 1)]
        u, x = fun(x, np.array([1e-6 * k, v]), 0.0, p)
        out.append(float(u))
    return np.array(out)


@pytest.mark.parametrize("prec", ["double", "float"])
def test_gcc_build_plays_exactly_the_python_table(scan, table_ctrl, tmp_path, prec):
    v = _table()
    ex = export_table(v, "wt", tmp_path / prec, prec, scan.actuator.u_min_V,
                      scan.actuator.u_max_V, "test table", Ts_s=scan.Ts_s)
    source = ex.source.read_text()
    assert f"static const {prec} wt_table_V[{v.size}]" in source
    assert any("clamped" in w for w in ex.warnings)
    c = TableCController(build_shared_library(ex, tmp_path / "build", "gcc"), "wt", prec)
    n = v.size + 25      # past the end: the last sample is held
    r, y = 1e-6 * np.arange(n), np.zeros(n)
    u_c = c.run(r, y)
    u_py = _python_commands(table_ctrl, v, n)
    assert c.index == v.size and c.n_held == 25
    if prec == "double":
        assert np.array_equal(u_c, u_py)                       # bitwise
    else:
        assert np.array_equal(u_c, u_py.astype(np.float32))    # the float rounding of each
        assert np.all(np.abs(u_c - u_py) <= 0.5 * np.spacing(np.float32(np.abs(u_py))))
    assert np.all((u_c >= scan.actuator.u_min_V) & (u_c <= scan.actuator.u_max_V))
    assert np.array_equal(u_c[v.size:], np.full(25, u_c[v.size - 1]))
    # the model the flow verifies against is the same Python controller
    assert np.array_equal(TableModel(table_ctrl, v, prec).run(r, y), u_c)
    # reset: the table again from its first sample
    c.reset()
    assert c.index == 0 and c.n_held == 0
    assert np.array_equal(c.run(r[:10], y[:10]), u_c[:10])
    # the host harness prints what the library returns
    exe = build_harness(ex, tmp_path / "build", "gcc")
    run = run_harness(exe, write_inputs(tmp_path / "in.txt", r, y))
    assert np.array_equal(run.u_V.astype(np.float32 if prec == "float" else float),
                          u_c.astype(np.float32 if prec == "float" else float))


def test_one_sample_table_and_export_refusals(scan, table_ctrl, tmp_path):
    ex = export_table([12.5], "one", tmp_path / "one", "double", -20.0, 100.0)
    c = TableCController(build_shared_library(ex, tmp_path / "b", "gcc"), "one", "double")
    assert c.run(np.zeros(4), np.zeros(4)).tolist() == [12.5] * 4 and c.n_held == 3
    for bad in ([], [1.0, np.nan]):
        with pytest.raises(CodegenError):
            export_table(bad, "t", tmp_path / "bad", "float", -20.0, 100.0)
    with pytest.raises(CodegenError, match="single precision"):
        export_table([1e39], "t", tmp_path / "bad", "float", -20.0, 100.0)
    with pytest.raises(CodegenError, match="prefix"):
        export_table([1.0], "1t", tmp_path / "bad", "float", -20.0, 100.0)


@pytest.mark.parametrize("prec", ["float", "double"])
def test_codegen_table_verify_covers_comparison_sil_and_loop_check(scan, tmp_path, prec):
    from studio.codegen.flow import codegen

    v = _table(n=len(scan.time_s()))
    path = write_table_file(tmp_path / "t.json", v, scan, period_s=scan.Ts_s, source="ilc")
    res = codegen(scan, "table", table=path, precision=prec, out_dir=tmp_path / "c",
                  verify=True, sil_horizon_s=0.01, callgrind_steps=200)
    assert res.ok, res.problems
    assert res.verify_result.comparison.passed and res.verify_result.comparison.max_abs_du_V == 0
    assert res.sil is not None and res.sil.max_abs_du_V == 0 and res.sil.passed
    assert res.loop_check is not None and res.loop_check["max_abs_du_cmd_V"] == 0
    d = json.loads((tmp_path / "c" / "codegen.json").read_text())
    assert d["controller"] == "table" and d["options"]["base"] == "ff"
    assert d["options"]["n_points"] == v.size and d["files"][:2] == ["table.h", "table.c"]


def _cli(capsys, *argv):
    code = main(["codegen", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_codegen_table_and_its_refusals(scan, capsys, tmp_path):
    path = write_table_file(tmp_path / "t.json", _table(50), scan, period_s=scan.Ts_s,
                            source="ilc", base="ff-pid")
    code, out, err = _cli(capsys, "table", "--problem", str(SCAN), "--table", str(path),
                          "--base", "ff", "--precision", "double", "--out", str(tmp_path / "c"))
    assert code == 0, err
    assert "exported in double" in out and "(50 samples)" in out
    assert "exported alone" in out     # the table was learned under ff-pid
    header = (tmp_path / "c" / "table.h").read_text()
    assert "void table_reset(table_state *s);" in header and "Index logic" in header

    def refused(*argv, fragment):
        code, _, err = _cli(capsys, *argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and fragment in lines[0], err

    refused("table", "--problem", str(SCAN), fragment="--table FILE")
    refused("table", "--problem", str(SCAN), "--table", str(path), fragment="base 'ff-pid'")
    refused("table", "--problem", str(SCAN), "--table", str(path), "--base", "ff", "--params",
            str(path), fragment="takes no parameters")
    refused("ff", "--problem", str(SCAN), "--table", str(path), fragment="codegen table")
    refused("table", "--problem", str(SCAN), "--table", str(tmp_path / "none.json"),
            fragment="no such wave-table file")
    refused("table", "--problem", str(ROOT / "problems" / "thesis.toml"), "--table", str(path),
            "--base", "ff", fragment="period_s")


def test_ilc_table_exports_end_to_end(tmp_path, capsys):
    """``studio tune ilc --out DIR`` then ``studio codegen table --table DIR/table.json``."""
    text = SCAN.read_text(encoding="utf-8")
    text = text.replace("duration_s = 0.05\n", "duration_s = 0.004\n").replace(
        'parameters = ["gain_N_per_V", "stiffness_N_per_m", "b1_N_per_m"]',
        'parameters = ["gain_N_per_V"]')
    prob = tmp_path / "short.toml"
    prob.write_text(text, encoding="utf-8")
    assert main(["tune", "ilc", "--problem", str(prob), "--trials", "1", "--out",
                 str(tmp_path / "ilc")]) == 0
    capsys.readouterr()
    code, out, err = _cli(capsys, "table", "--problem", str(prob), "--table",
                          str(tmp_path / "ilc" / "table.json"), "--verify", "--precision",
                          "double", "--out", str(tmp_path / "c"), "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["ok"] and d["max_abs_du_V"] == 0 and d["options"]["source"] == "ilc"
