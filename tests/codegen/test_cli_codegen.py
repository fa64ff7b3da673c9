"""``studio codegen``: output directory rules, parameter files, errors as one line with exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from studio.cli import main

ROOT = Path(__file__).resolve().parents[2]
THESIS = str(ROOT / "problems" / "thesis.toml")
FORMAT = "piezo-studio/controller-params/1"


def _run(capsys, *argv):
    code = main(["codegen", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err, *fragments):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("studio codegen: error: ")
    for f in fragments:
        assert f in lines[0], lines[0]


def _params_file(path: Path, controller="imc", options=None, params=None, **extra) -> Path:
    from studio.problem import load_problem

    doc = {"format": FORMAT, "controller": controller, "options": options or {},
           "params": params or {}, "problem": "thesis",
           "problem_sha256": load_problem(THESIS).sha256, "result": {}}
    doc.update(extra)
    path.write_text(json.dumps(doc))
    return path


def test_default_out_dir_and_json(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(capsys, "mimc", "--problem", THESIS, "--json")
    assert code == 0, err
    d = json.loads(out)
    out_dir = tmp_path / "build" / "codegen" / "thesis" / "mimc_float"
    assert Path(d["out_dir"]) == Path("build/codegen/thesis/mimc_float")
    assert d["controller"] == "mimc" and d["precision"] == "float" and d["verified"] is False
    assert sorted(p.name for p in out_dir.iterdir()) == [
        ".studio-files", "codegen.json", "dsk6713_main.c", "main.c", "mimc.c", "mimc.h"]
    assert [p.name for p in out_dir.parent.iterdir()] == ["mimc_float"]  # no temporary left


def test_existing_out_dir_needs_force(capsys, tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, _, err = _run(capsys, "ff", "--problem", THESIS, "--out", str(out))
    _one_line_error(code, err, str(out), "--force")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    code, _, err = _run(capsys, "ff", "--problem", THESIS, "--out", str(out), "--force",
                        "--precision", "double")
    assert code == 0, err
    # --force replaces only what the studio writes: the user's file stays (not listed)
    assert sorted(p.name for p in out.iterdir()) == [
        ".studio-files", "codegen.json", "dsk6713_main.c", "ff.c", "ff.h", "keep.txt", "main.c"]
    assert (out / "keep.txt").read_text() == "mine"
    assert "keep.txt" not in (out / ".studio-files").read_text()
    assert json.loads((out / "codegen.json").read_text())["precision"] == "double"
    assert [p.name for p in tmp_path.iterdir()] == ["c"]


def test_empty_out_dir_is_used(capsys, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    code, _, err = _run(capsys, "pid", "--problem", THESIS, "--out", str(out), "--prefix", "pz")
    assert code == 0, err
    assert (out / "pz.h").is_file() and (out / "pz.c").is_file()


def test_unknown_controller(capsys, tmp_path):
    code, _, err = _run(capsys, "lqr", "--problem", THESIS, "--out", str(tmp_path / "x"))
    _one_line_error(code, err, "unknown controller 'lqr'", "ff-pid", "fuzzy")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("content, fragment", [
    ("not json", "not valid JSON"),
    ('{"format": "something else"}', "not a controller parameters file"),
    (json.dumps({"format": FORMAT, "controller": "imc", "options": {}, "params": {"x": "a"}}),
     "parameter values must be numbers"),
])
def test_bad_params_file(capsys, tmp_path, content, fragment):
    f = tmp_path / "p.json"
    f.write_text(content)
    code, _, err = _run(capsys, "imc", "--problem", THESIS, "--params", str(f), "--out",
                        str(tmp_path / "x"))
    _one_line_error(code, err, str(f), fragment)
    assert not (tmp_path / "x").exists()


def test_params_file_checks(capsys, tmp_path):
    missing = tmp_path / "none.json"
    code, _, err = _run(capsys, "imc", "--problem", THESIS, "--params", str(missing))
    _one_line_error(code, err, "no such parameters file")
    other = _params_file(tmp_path / "ff.json", controller="ff")
    code, _, err = _run(capsys, "imc", "--problem", THESIS, "--params", str(other))
    _one_line_error(code, err, "not 'imc'")
    unknown = _params_file(tmp_path / "u.json", params={"nope_s": 1.0})
    code, _, err = _run(capsys, "imc", "--problem", THESIS, "--params", str(unknown), "--out",
                        str(tmp_path / "x"))
    _one_line_error(code, err, "unknown parameter", "nope_s")
    assert not (tmp_path / "x").exists()


def test_params_file_is_exported(capsys, tmp_path):
    f = _params_file(tmp_path / "imc.json", options={"filter_order": 3},
                     params={"lambda_s": 1.5e-3})
    code, out, err = _run(capsys, "imc", "--problem", THESIS, "--params", str(f), "--out",
                          str(tmp_path / "o"), "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["options"] == {"filter_order": 3} and d["params"] == {"lambda_s": 1.5e-3}
    assert d["n_state"] == 6
    assert "lambda_s = 0.0015" in (tmp_path / "o" / "imc.h").read_text()
    code, _, err = _run(capsys, "imc", "--problem", THESIS, "--params", str(f),
                        "--filter-order", "2", "--out", str(tmp_path / "o2"))
    _one_line_error(code, err, "contradicts filter_order=3")


def test_filter_order_errors(capsys, tmp_path):
    code, _, err = _run(capsys, "ff", "--problem", THESIS, "--filter-order", "3")
    _one_line_error(code, err, "--filter-order applies to")
    code, _, err = _run(capsys, "imc", "--problem", THESIS, "--filter-order", "1")
    _one_line_error(code, err, "relative degree")


def test_bad_problem_and_prefix(capsys, tmp_path):
    code, _, err = _run(capsys, "ff", "--problem", str(tmp_path / "no.toml"))
    _one_line_error(code, err, "no such problem file")
    code, _, err = _run(capsys, "ff", "--problem", THESIS, "--prefix", "casadi_x", "--out",
                        str(tmp_path / "x"))
    _one_line_error(code, err, "clash")
    assert not (tmp_path / "x").exists() and not list(tmp_path.iterdir())


def test_verify_from_the_command_line(capsys, tmp_path):
    code, out, err = _run(capsys, "mimc", "--problem", THESIS, "--precision", "double",
                          "--out", str(tmp_path / "v"), "--verify", "--sil-horizon-s", "0.05",
                          "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["ok"] and d["verified"] and d["problems"] == []
    assert d["sil_samples"] == 501 and d["rms_rel_diff"] == 0.0
    assert d["instructions_per_step"] > 0 and d["sanitizer_ok"] is True
    code, out, err = _run(capsys, "mimc", "--problem", THESIS, "--out", str(tmp_path / "t"),
                          "--verify", "--sil-horizon-s", "0.02")
    assert code == 0, err
    assert "in the loop (201 samples)" in out and "host instructions per step" in out
    code, _, err = _run(capsys, "mimc", "--problem", THESIS, "--verify", "--sil-horizon-s", "0",
                        "--out", str(tmp_path / "z"))
    _one_line_error(code, err, "--sil-horizon-s", "must be > 0")
