"""``studio bench run``: the hash comparison it rests on, and its refusal to overwrite."""

import json

import pytest

from studio.bench import run as bench_run
from studio.errors import StudioError


def _report(tmp_path, name, results_hash, series):
    d = tmp_path / name
    d.mkdir()
    manifest = {"hash": {"results": results_hash, "sections": {"tuning": "s1"},
                         "timeseries": series},
                "stages": [{"name": "record", "wall_s": 1.5, "cached": False}]}
    (d / "manifest.json").write_text(json.dumps(manifest))
    return d


def test_reports_with_the_same_hashes_agree_and_a_changed_series_is_named(tmp_path):
    a = bench_run._hashes(_report(tmp_path, "a", "r", {"ff.parquet": "x1"}))
    b = bench_run._hashes(_report(tmp_path, "b", "r", {"ff.parquet": "x1"}))
    c = bench_run._hashes(_report(tmp_path, "c", "r", {"ff.parquet": "x2", "imc.parquet": "y"}))
    assert bench_run._differing(a, b) == []
    assert bench_run._differing(a, c) == ["timeseries/ff.parquet", "timeseries/imc.parquet"]
    assert bench_run._stage_walls(tmp_path / "a") == {"record": {"wall_s": 1.5, "cached": False}}


def test_a_failing_command_is_one_line_with_its_last_message(monkeypatch):
    with pytest.raises(StudioError, match=r"'studio run no-such.toml' failed \(exit"):
        bench_run._timed(["run", "no-such.toml"], dict(__import__("os").environ), lambda m: None)


def test_an_existing_result_is_kept_without_force(tmp_path):
    out = tmp_path / "run.json"
    out.write_text("{}")
    with pytest.raises(StudioError, match="--force"):
        bench_run.run_bench_run(out_path=out)
    assert out.read_text() == "{}"


def test_bench_run_is_a_command_that_keeps_an_existing_result(tmp_path, capsys):
    from studio.cli import main

    out = tmp_path / "run.json"
    out.write_text("theirs\n")
    code = main(["bench", "run", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--force" in err, err
    assert out.read_text() == "theirs\n"
