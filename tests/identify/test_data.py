"""Tests of studio.identify.data: validated CSV records, bit-exact atomic writes."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from studio.errors import DataError, StudioError
from studio.identify.data import Record, load_record, record_slice, write_record

REAL_RECORD = Path("/work/shared/data/piezo_150V_1Hz/record.csv")

GOOD = "t_s,u_V,x_m\n" + "".join(
    f"{k * 0.001!r},{float(np.sin(k / 3.0))!r},{float(1e-6 * np.cos(k / 3.0))!r}\n"
    for k in range(20))


def _write(tmp_path: Path, text: str, name: str = "rec.csv") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _lines(text: str = GOOD) -> list[str]:
    return text.splitlines(keepends=True)


def test_good_record_loads(tmp_path):
    rec = load_record(_write(tmp_path, GOOD))
    assert rec.n == 20
    assert rec.Ts_s == pytest.approx(1e-3, rel=1e-12)
    assert rec.input_name == "u_V" and rec.input_unit == "V"
    assert rec.path == tmp_path / "rec.csv"
    assert not rec.t_s.flags.writeable  # a record is immutable
    with pytest.raises(Exception):
        rec.n_samples = 3  # frozen dataclass


def test_force_input_is_recognised(tmp_path):
    rec = load_record(_write(tmp_path, GOOD.replace("u_V", "u_N", 1)))
    assert rec.input_name == "u_N" and rec.input_unit == "N"


def test_explicit_input_column_and_extra_columns(tmp_path):
    text = "t_s,r_m,v_V,x_m\n" + "".join(
        f"{k * 0.5},{k},{(k % 3) * 1.0},{k * 2.0e-6}\n" for k in range(6))
    rec = load_record(_write(tmp_path, text), input_column="v_V")
    assert rec.input_name == "v_V" and rec.input_unit == "V"
    assert np.array_equal(rec.u, [0, 1, 2, 0, 1, 2])


def _corrupt(case: str) -> tuple[str, str]:
    """Return (csv text, fragment the message must contain) for each bad-data case."""
    lines = _lines()
    if case == "missing_column":
        return "t_s,x_m\n" + "".join(",".join(ln.split(",")[::2]) + "\n"
                                     for ln in (s.strip() for s in lines[1:])), "line 1"
    if case == "misnamed_column":
        lines[0] = "time,u_V,x_m\n"
        return "".join(lines), "found 'time,u_V,x_m'"
    if case == "no_header":
        return "".join(lines[1:]), "line 1"
    if case == "non_numeric":
        cells = lines[5].split(",")
        lines[5] = f"{cells[0]},abc,{cells[2]}"
        return "".join(lines), "line 6 (data row 5)"
    if case == "nan":
        cells = lines[8].split(",")
        lines[8] = f"{cells[0]},{cells[1]},nan\n"
        return "".join(lines), "line 9 (data row 8)"
    if case == "inf":
        cells = lines[3].split(",")
        lines[3] = f"{cells[0]},inf,{cells[2]}"
        return "".join(lines), "line 4 (data row 3)"
    if case == "cell_count":
        lines[7] = lines[7].strip() + ",1.0\n"
        return "".join(lines), "line 8 (data row 7)"
    if case == "non_increasing":
        lines[10], lines[11] = lines[11], lines[10]
        return "".join(lines), "line 12 (data row 11)"
    if case == "duplicate_time":
        lines[13] = lines[12]
        return "".join(lines), "line 14 (data row 13)"
    if case == "non_uniform":
        del lines[15]  # a dropped sample: a 2 ms step into what is now data row 15
        return "".join(lines), "line 16 (data row 15)"
    if case == "too_few":
        return "".join(lines[:4]), "3 data row(s)"
    if case == "constant_input":
        out = [lines[0]]
        for ln in lines[1:]:
            c = ln.split(",")
            out.append(f"{c[0]},2.5,{c[2]}")
        return "".join(out), "data rows 1-20"
    if case == "empty":
        return "", "empty file"
    raise AssertionError(case)


CASES = ["missing_column", "misnamed_column", "no_header", "non_numeric", "nan", "inf",
         "cell_count", "non_increasing", "duplicate_time", "non_uniform", "too_few",
         "constant_input", "empty"]


@pytest.mark.parametrize("case", CASES)
def test_bad_data_gives_one_line_error_naming_file_and_row(tmp_path, case):
    text, fragment = _corrupt(case)
    path = _write(tmp_path, text, name=f"bad_{case}.csv")
    with pytest.raises(DataError) as err:
        load_record(path, min_samples=5)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert fragment in msg, msg
    assert "line" in msg or "row" in msg or case == "empty"
    # Each message says how to fix it, after a ';'.
    assert ";" in msg or "," in msg


def test_step_jitter_of_the_real_record_is_accepted(tmp_path):
    # The measured record's step jitters by ~2e-9 s on 2e-4 s (1e-5 relative): accepted.
    rng = np.random.default_rng(0)
    t = np.arange(200) * 2e-4 + rng.uniform(-2e-9, 2e-9, 200)
    u = np.sin(np.arange(200) / 10.0)
    p = tmp_path / "jitter.csv"
    write_record(p, t, u, 1e-6 * u)
    assert load_record(p).n == 200
    # A 1 % step error is not.
    t2 = np.arange(200) * 2e-4
    t2[100:] += 2e-6
    write_record(p, t2, u, 1e-6 * u, force=True)
    with pytest.raises(DataError, match="time step"):
        load_record(p)


def test_missing_file_and_ambiguous_input(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_record(tmp_path / "nope.csv")
    text = "t_s,u_V,u_N,x_m\n0,0,0,0\n1,1,1,1\n"
    with pytest.raises(DataError, match="input_column"):
        load_record(_write(tmp_path, text))
    assert load_record(_write(tmp_path, text), input_column="u_N").input_unit == "N"


def test_round_trip_is_bit_identical(tmp_path):
    rng = np.random.default_rng(42)
    n = 500
    t = np.arange(n) * 2.0001e-4
    u = rng.normal(scale=150.0, size=n)
    x = rng.normal(scale=2e-5, size=n)
    # Awkward values: repeating binary fractions, a subnormal, extremes, negative zero.
    x[:5] = [0.1, 1.0 / 3.0, 5e-324, -0.0, 1.7976931348623157e308]
    p = tmp_path / "rt.csv"
    assert write_record(p, t, u, x) == p
    rec = load_record(p, check_limits=False)
    for a, b in ((rec.t_s, t), (rec.u, u), (rec.x_m, x)):
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
    # the same file with the physical limits on: 1.8e308 m is a unit mistake, not a stage
    with pytest.raises(DataError, match=r"line 6 \(data row 5\), column x_m: .*MAX_LENGTH_M"):
        load_record(p)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=2, max_size=30))
def test_round_trip_property(values):
    v = np.array(values, dtype=float)
    u = np.arange(v.size, dtype=float)  # varying input
    t = np.arange(v.size) * 0.01
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "h.csv"
        write_record(p, t, u, v, input_name="u_N")
        rec = load_record(p, check_limits=False)
    assert rec.input_name == "u_N"
    assert np.array_equal(rec.x_m.view(np.uint64), v.view(np.uint64))


def test_atomic_write_leaves_no_temp_files_and_refuses_overwrite(tmp_path):
    t = np.arange(10) * 0.1
    u = np.linspace(0, 1, 10)
    p = tmp_path / "out.csv"
    write_record(p, t, u, u)
    assert sorted(os.listdir(tmp_path)) == ["out.csv"]
    before = p.read_bytes()
    with pytest.raises(StudioError) as err:
        write_record(p, t, 2 * u, u)
    assert "--force" in str(err.value) and str(p) in str(err.value)
    assert p.read_bytes() == before
    write_record(p, t, 2 * u, u, force=True)
    assert np.array_equal(load_record(p).u, 2 * u)
    assert sorted(os.listdir(tmp_path)) == ["out.csv"]


def test_failed_write_leaves_no_temp_file(tmp_path, monkeypatch):
    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    monkeypatch.setattr(os, "link", boom)  # the no-clobber move of a new file
    with pytest.raises(OSError):
        write_record(tmp_path / "x.csv", [0.0, 1.0], [0.0, 1.0], [0.0, 1.0])
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("kwargs, fragment", [
    ({"x_m": [0.0, 1.0]}, "length"),
    ({"u": [0.0, np.nan, 1.0]}, "NaN"),
    ({"input_name": "u"}, "<name>_<unit>"),
])
def test_write_rejects_bad_arrays(tmp_path, kwargs, fragment):
    args = {"t_s": [0.0, 1.0, 2.0], "u": [0.0, 1.0, 2.0], "x_m": [0.0, 1.0, 2.0]}
    args.update(kwargs)
    with pytest.raises(StudioError, match=fragment):
        write_record(tmp_path / "w.csv", **args)
    with pytest.raises(StudioError, match="does not exist"):
        write_record(tmp_path / "no" / "w.csv", [0.0, 1.0], [0.0, 1.0], [0.0, 1.0])


def test_record_slice(tmp_path):
    rec = load_record(_write(tmp_path, GOOD))
    part = record_slice(rec, 0.005, 0.010)
    assert part.n == 6
    assert part.t_s[0] == rec.t_s[5] and part.t_s[-1] == rec.t_s[10]
    assert np.array_equal(part.u, rec.u[5:11])
    assert part.input_name == rec.input_name and part.path == rec.path
    assert record_slice(rec, None, None).n == rec.n
    with pytest.raises(StudioError, match="widen"):
        record_slice(rec, 1.0, 2.0)


def test_record_constructor_checks_lengths():
    with pytest.raises(StudioError, match="length"):
        Record(t_s=[0.0, 1.0], u=[0.0], x_m=[0.0, 1.0])


@pytest.mark.skipif(not REAL_RECORD.is_file(),
                    reason=f"real stage record not available at {REAL_RECORD}")
def test_real_record_loads():
    rec = load_record(REAL_RECORD, min_samples=1000)
    assert rec.n == 50001
    assert rec.input_name == "u_V" and rec.input_unit == "V"
    assert rec.Ts_s == pytest.approx(2e-4, rel=1e-3)
    assert rec.t_s[0] == 0.0 and rec.t_s[-1] == pytest.approx(10.0)
    assert rec.u.min() == pytest.approx(-150.0) and rec.u.max() == pytest.approx(150.0)
    steady = record_slice(rec, 4.0, 10.0)
    assert abs(steady.x_m.max() - steady.x_m.min() - 39.4e-6) < 2e-6  # ~39.4 um p-p


# -- resource and physical limits ------------------------------------------------------------

def _record_text(n: int, x_scale: float = 1e-6, u_scale: float = 1.0) -> str:
    return "t_s,u_V,x_m\n" + "".join(
        f"{k * 1e-4!r},{u_scale * (k % 7)!r},{x_scale * (k % 5)!r}\n" for k in range(n))


def test_a_record_above_the_row_limit_is_refused_while_reading(tmp_path, monkeypatch):
    import studio.identify.data as data
    from studio import limits

    assert limits.MAX_RECORD_ROWS < 2_000_000  # a two-million-row record is refused
    monkeypatch.setattr(data, "MAX_RECORD_ROWS", 50)
    p = _write(tmp_path, _record_text(51))
    with pytest.raises(DataError, match=r"line 52 \(data row 51\): more than 50 data rows.*"
                                        r"MAX_RECORD_ROWS"):
        load_record(p)
    assert load_record(_write(tmp_path, _record_text(50), "ok.csv")).t_s.size == 50


def test_a_file_above_the_size_limit_is_refused_before_reading(tmp_path, monkeypatch):
    import studio.identify.data as data

    p = _write(tmp_path, _record_text(200))
    monkeypatch.setattr(data, "MAX_RECORD_BYTES", p.stat().st_size - 1)
    with pytest.raises(DataError, match="MAX_RECORD_BYTES"):
        load_record(p)


@pytest.mark.parametrize("x_scale, u_scale, column", [(1.0, 1.0, "x_m"), (1e-6, 1e5, "u_V")])
def test_unit_mistakes_beyond_the_physical_limits_are_refused(tmp_path, x_scale, u_scale,
                                                               column):
    p = _write(tmp_path, _record_text(20, x_scale, u_scale))
    with pytest.raises(DataError, match=rf"column {column}: .*the studio's limit"):
        load_record(p)
    assert load_record(p, check_limits=False).t_s.size == 20
