"""Wave-table files (studio/controllers/table_file.py): round trip, atomic writes, refusals."""

import json
import os

import numpy as np
import pytest

from studio.controllers.table_file import (FORMAT, load_table_file, table_document,
                                           write_table_file)
from studio.errors import StudioError
from studio.problem import load_problem


@pytest.fixture(scope="module")
def scan():
    return load_problem("problems/scan.toml")


@pytest.fixture(scope="module")
def thesis():
    return load_problem("problems/thesis.toml")


def _table(n=50):
    k = np.arange(n)
    return 40.0 + 30.0 * np.sin(2 * np.pi * k / 17) + 1e-13 * k


def test_round_trip_is_bit_identical(scan, tmp_path):
    v = _table()
    path = write_table_file(tmp_path / "t.json", v, scan, period_s=scan.Ts_s, source="ilc",
                            base="ff-pid", result={"rms_m": 1.5e-9, "bad": float("nan")})
    doc = load_table_file(path, scan)
    assert doc["format"] == FORMAT and doc["source"] == "ilc" and doc["base"] == "ff-pid"
    assert doc["table_V"].dtype == np.float64 and np.array_equal(doc["table_V"], v)
    assert doc["n_points"] == v.size and doc["period_s"] == scan.Ts_s
    assert doc["problem"] == scan.name and doc["problem_sha256"] == scan.sha256
    assert doc["result"] == {"rms_m": 1.5e-9, "bad": None}
    json.loads(path.read_text(encoding="utf-8"))   # strict JSON
    # without a problem only the file itself is checked
    assert np.array_equal(load_table_file(path)["table_V"], v)


def test_write_is_atomic_and_refuses_to_overwrite(scan, tmp_path):
    path = tmp_path / "t.json"
    write_table_file(path, _table(), scan, period_s=scan.Ts_s, source="optimal-ff")
    before = path.read_bytes()
    with pytest.raises(StudioError, match="exists.*--force"):
        write_table_file(path, _table(3), scan, period_s=scan.Ts_s, source="optimal-ff")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.json"]   # no temporary file left
    write_table_file(path, _table(3), scan, period_s=scan.Ts_s, source="optimal-ff", force=True)
    assert load_table_file(path, scan)["n_points"] == 3
    with pytest.raises(StudioError, match="does not exist"):
        write_table_file(tmp_path / "no" / "t.json", _table(), scan, period_s=scan.Ts_s,
                         source="ilc")


def test_document_refuses_bad_tables(scan):
    for bad in ([], [[1.0, 2.0]], [1.0, float("inf")]):
        with pytest.raises(StudioError):
            table_document(bad, scan, period_s=scan.Ts_s, source="ilc")
    with pytest.raises(StudioError, match="source"):
        table_document([1.0], scan, period_s=scan.Ts_s, source="magic")
    with pytest.raises(StudioError, match="base"):
        table_document([1.0], scan, period_s=scan.Ts_s, source="ilc", base="mimc")


def _edited(scan, tmp_path, edit, raw=None):
    doc = table_document(_table(4), scan, period_s=scan.Ts_s, source="ilc")
    edit(doc)
    path = tmp_path / "edited.json"
    # a JSON number too large for a double (Python writes inf as Infinity, which is no JSON)
    text = raw if raw is not None else json.dumps(doc).replace("Infinity", "1e400")
    path.write_text(text, encoding="utf-8")
    return path


def _one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("edit, where, what", [
    (lambda d: d.update(format="piezo-studio/controller-params/1"), "format", "not a wave-table"),
    (lambda d: d.update(extra=1), "extra", "unknown key"),
    (lambda d: d.pop("base"), "base", "missing key"),
    (lambda d: d.pop("table_V"), "table_V", "missing key"),
    (lambda d: d.update(source="guess"), "source", "unknown source"),
    (lambda d: d.update(base="mimc"), "base", "unknown base"),
    (lambda d: d.update(period_s="4e-5"), "period_s", "expected a number"),
    (lambda d: d.update(period_s=-1.0), "period_s", "positive"),
    (lambda d: d.update(n_points=True), "n_points", "expected an integer"),
    (lambda d: d.update(n_points=5), "n_points", "holds 4"),
    (lambda d: d.update(table_V=[], n_points=0), "table_V", "empty"),
    (lambda d: d["table_V"].__setitem__(2, "1.0"), "table_V[2]", "must be numbers"),
    (lambda d: d["table_V"].__setitem__(1, True), "table_V[1]", "must be numbers"),
    (lambda d: d["table_V"].__setitem__(3, 1e400), "table_V[3]", "finite"),
    (lambda d: d.update(result=[1]), "result", "expected an object"),
    (lambda d: d.pop("problem"), "problem", "which problem"),
])
def test_each_refusal_is_one_line_naming_the_key(scan, tmp_path, edit, where, what):
    path = _edited(scan, tmp_path, edit)
    with pytest.raises(StudioError) as exc:
        load_table_file(path, scan)
    msg = _one_line(exc)
    assert msg.startswith(f"{path}: {where}: "), msg
    assert what in msg, msg


def test_file_level_refusals(scan, tmp_path):
    with pytest.raises(StudioError) as exc:
        load_table_file(tmp_path / "missing.json", scan)
    assert "no such wave-table file" in _one_line(exc)
    bad = tmp_path / "bad.json"
    bad.write_text("{", encoding="utf-8")
    with pytest.raises(StudioError) as exc:
        load_table_file(bad)
    assert "not valid JSON" in _one_line(exc)
    bad.write_bytes(b'{"format": "\xff"}')
    with pytest.raises(StudioError) as exc:
        load_table_file(bad)
    assert "UTF-8" in _one_line(exc)
    doc = table_document(_table(2), scan, period_s=scan.Ts_s, source="ilc")
    bad.write_text(json.dumps(doc).replace("[", "[NaN, ", 1).replace('"n_points": 2',
                                                                     '"n_points": 3'))
    with pytest.raises(StudioError) as exc:
        load_table_file(bad)
    assert "NaN" in _one_line(exc)
    bad.write_text('{"format": "%s", "format": "%s"}' % (FORMAT, FORMAT))
    with pytest.raises(StudioError) as exc:
        load_table_file(bad)
    assert "appears twice" in _one_line(exc)


def test_another_problem_or_period_is_refused(scan, thesis, tmp_path):
    path = write_table_file(tmp_path / "t.json", _table(), scan, period_s=scan.Ts_s,
                            source="ilc")
    with pytest.raises(StudioError) as exc:
        load_table_file(path, thesis)
    msg = _one_line(exc)
    # the thesis runs at another period: that is refused even with any_problem
    if thesis.Ts_s != scan.Ts_s:
        assert msg.startswith(f"{path}: period_s: ")
        with pytest.raises(StudioError, match="period_s"):
            load_table_file(path, thesis, any_problem=True)
    other = write_table_file(tmp_path / "o.json", _table(), thesis, period_s=scan.Ts_s,
                             source="ilc")
    with pytest.raises(StudioError) as exc:
        load_table_file(other, scan)
    assert _one_line(exc).startswith(f"{other}: problem: ")
    assert load_table_file(other, scan, any_problem=True)["n_points"] == 50
    doc = json.loads(path.read_text())
    doc["problem_sha256"] = "0" * 64
    path.write_text(json.dumps(doc))
    with pytest.raises(StudioError) as exc:
        load_table_file(path, scan)
    assert _one_line(exc).startswith(f"{path}: problem_sha256: ")
    assert os.path.exists(path)
