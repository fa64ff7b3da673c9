"""Atomic outputs, the JSON converter and the column files (studio/outputs.py)."""

import json
import math
import os

import numpy as np
import pytest

from studio.errors import StudioError
from studio.outputs import (StagedDirectory, atomic_file, check_out_file, json_safe,
                            parquet_metadata, read_csv, read_parquet, write_csv, write_parquet,
                            write_text)


def test_write_text_refuses_an_existing_file_without_force(tmp_path):
    out = tmp_path / "a.txt"
    write_text(out, "one")
    with pytest.raises(StudioError, match="--force"):
        write_text(out, "two")
    assert out.read_text() == "one"
    write_text(out, "two", force=True)
    assert out.read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_a_file_that_appears_during_the_work_is_not_replaced(tmp_path):
    out = tmp_path / "result.json"
    with pytest.raises(StudioError, match="appeared while this run worked"):
        with atomic_file(out) as tmp:
            tmp.write_text("mine")
            out.write_text("theirs")  # a concurrent run finished first
    assert out.read_text() == "theirs"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_an_interrupted_write_leaves_no_file(tmp_path):
    out = tmp_path / "x.csv"
    with pytest.raises(KeyboardInterrupt):
        with atomic_file(out) as tmp:
            tmp.write_text("half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_check_out_file_names_the_fix(tmp_path):
    with pytest.raises(StudioError, match="does not exist"):
        check_out_file(tmp_path / "missing" / "x.csv", force=False)
    with pytest.raises(StudioError, match="is a directory"):
        check_out_file(tmp_path, force=True)


def test_written_file_has_ordinary_permissions(tmp_path):
    out = write_text(tmp_path / "p.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert os.stat(out).st_mode & 0o777 == 0o666 & ~mask


def test_csv_round_trip_is_bit_identical(tmp_path):
    rng = np.random.default_rng(1)
    cols = {"t_s": np.arange(50) * 1e-4, "x_m": rng.standard_normal(50) * 1e-7}
    back = read_csv(write_csv(tmp_path / "c.csv", cols))
    assert list(back) == ["t_s", "x_m"]
    for k in cols:
        assert np.array_equal(back[k], cols[k])


def awkward_columns(n: int = 5000) -> dict:
    """Columns a lossy or text-based writer would get wrong: the last bits of noisy values,
    -0.0, NaN, infinities, subnormals and the extremes of float64."""
    rng = np.random.default_rng(3)
    x = rng.standard_normal(n) * 1e-7
    x[:8] = [-0.0, np.nan, np.inf, -np.inf, 5e-324, np.finfo(float).max, np.finfo(float).tiny,
             1.0 + np.finfo(float).eps]
    return {"t_s": np.arange(n) * 1e-4, "x_m": x, "u_V": np.round(rng.uniform(-20, 100, n), 3)}


def test_parquet_round_trip_is_bit_identical(tmp_path):
    cols = awkward_columns()
    back = read_parquet(write_parquet(tmp_path / "s.parquet", cols))
    assert list(back) == list(cols)
    for k in cols:
        assert back[k].dtype == np.float64
        # compared as bit patterns: -0.0 is not 0.0 and NaN equals itself here
        assert np.array_equal(back[k].view(np.uint64), cols[k].view(np.uint64)), k
    back["x_m"][0] = 1.0  # writable, like the arrays of read_csv


def test_parquet_file_is_plain_zstd_with_metadata(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = awkward_columns()
    path = write_parquet(tmp_path / "s.parquet", cols,
                         metadata={"controller": "ff", "scenario_index": np.int64(3),
                                   "scenario_overrides": {"M_kg": np.float64(0.179144)}})
    meta = parquet_metadata(path)
    assert meta == {"controller": "ff", "scenario_index": "3",
                    "scenario_overrides": '{"M_kg": 0.179144}'}
    assert json.loads(meta["scenario_overrides"]) == {"M_kg": 0.179144}
    info = pq.read_metadata(path)
    assert b"ARROW:schema" not in (info.metadata or {})
    assert info.num_rows == len(cols["t_s"]) and info.num_row_groups == 1
    for i in range(info.num_columns):
        col = info.row_group(0).column(i)
        assert col.compression == "ZSTD"
        assert col.physical_type == "DOUBLE"
        assert set(col.encodings) <= {"PLAIN", "RLE"}  # no dictionary, no byte-stream split
    schema = pq.read_schema(path)
    assert all(f.type == pa.float64() for f in schema)
    # compressed: the noisy column alone is 40 kB raw
    assert path.stat().st_size < 8 * 3 * len(cols["t_s"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.parquet"]


def test_parquet_reads_back_in_pandas(tmp_path):
    pd = pytest.importorskip("pandas")
    cols = awkward_columns()
    frame = pd.read_parquet(write_parquet(tmp_path / "s.parquet", cols))
    assert list(frame.columns) == list(cols)
    for k in cols:
        assert np.array_equal(frame[k].to_numpy().view(np.uint64), cols[k].view(np.uint64)), k


def test_parquet_refusals(tmp_path):
    out = write_parquet(tmp_path / "s.parquet", {"a": [1.0, 2.0]})
    with pytest.raises(StudioError, match="--force"):
        write_parquet(out, {"a": [3.0, 4.0]})
    assert read_parquet(out)["a"].tolist() == [1.0, 2.0]
    write_parquet(out, {"a": [3.0, 4.0]}, force=True)
    assert read_parquet(out)["a"].tolist() == [3.0, 4.0]
    with pytest.raises(ValueError, match="one length"):
        write_parquet(tmp_path / "b.parquet", {"a": [1.0, 2.0], "b": [1.0]})
    with pytest.raises(ValueError, match="1-D"):
        write_parquet(tmp_path / "b.parquet", {"a": np.zeros((2, 2))})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.parquet"]


def test_json_safe_modes():
    tree = {1: (np.float64(1.5), np.int64(2), np.bool_(True)), "v": np.array([np.nan, np.inf]),
            "p": __import__("pathlib").Path("a/b")}
    strict = json_safe(tree)
    assert strict == {"1": [1.5, 2, True], "v": [None, None], "p": "a/b"}
    json.dumps(strict, allow_nan=False)
    kept = json_safe(tree, nonfinite="keep")
    assert math.isnan(kept["v"][0]) and math.isinf(kept["v"][1])
    assert json_safe(tree, nonfinite="string")["v"] == ["nan", "inf"]
    assert json_safe({"a": 0.5, "wall_s": 3.0}, float_format=str,
                     drop_key=lambda k: k.endswith("_s")) == {"a": "0.5"}
    with pytest.raises(ValueError):
        json_safe(1.0, nonfinite="drop")


def test_staged_directory_keeps_the_old_one_until_publish(tmp_path):
    target = tmp_path / "report"
    with StagedDirectory(target) as st:
        (st.path / "REPORT.md").write_text("old")
        st.publish()
    with pytest.raises(StudioError, match="--force"):
        StagedDirectory(target)
    with pytest.raises(RuntimeError):
        with StagedDirectory(target, force=True) as st:
            (st.path / "REPORT.md").write_text("new")
            raise RuntimeError("boom")
    assert (target / "REPORT.md").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
    with StagedDirectory(target, force=True) as st:
        (st.path / "REPORT.md").write_text("new")
        st.publish()
    assert (target / "REPORT.md").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
    assert oct(os.stat(target).st_mode & 0o777) == "0o755"



def test_staged_directory_may_allow_an_empty_target(tmp_path):
    target = tmp_path / "c"
    target.mkdir()
    with StagedDirectory(target, allow_empty=True, what="a C module") as st:
        (st.path / "m.c").write_text("int m;\n")
        st.publish()
    with pytest.raises(StudioError, match="a C module exists here and is not empty"):
        StagedDirectory(target, allow_empty=True, what="a C module")
