"""``studio cache info|clear`` against the files the caches hold (counted independently)."""

from __future__ import annotations

import json

import casadi as ca
import pytest

from studio.cli import main


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("STUDIO_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _files(path):
    return [p for p in path.rglob("*") if p.is_file()]


def _info(capsys):
    assert main(["cache", "info", "--json"]) == 0
    return {p["name"]: p for p in json.loads(capsys.readouterr().out)["parts"]}


def test_info_counts_and_clear_removes_only_what_is_asked(cache_dir, capsys):
    from studio.numerics.compile import compile_function, compiler

    if compiler() is None:
        pytest.skip("no C compiler: nothing is compiled into the cache")
    x = ca.SX.sym("x")
    f = compile_function(ca.Function("cache_probe_fn", [x], [x * x + 3.0]), jit=True)
    assert float(f(2.0)) == 7.0
    stage = cache_dir / "flow" / "tune:imc" / ("a" * 64)
    stage.mkdir(parents=True)
    (stage / "result.json").write_text("{}")
    info = _info(capsys)
    jit_files = _files(cache_dir / "jit")
    assert info["jit"]["entries"] == len(jit_files) >= 1
    assert info["jit"]["size_bytes"] == sum(p.stat().st_size for p in jit_files)
    assert info["flow"]["entries"] == 1 and info["flow"]["by_stage"] == {"tune:imc": 1}
    assert main(["cache", "clear", "--jit"]) == 0
    capsys.readouterr()
    assert _files(cache_dir / "jit") == [] and (cache_dir / "jit").is_dir()
    assert (stage / "result.json").is_file()          # --jit leaves the stage results
    assert main(["cache", "clear"]) == 0
    capsys.readouterr()
    assert not stage.exists() and (cache_dir / "flow").is_dir()
    info = _info(capsys)
    assert info["jit"]["entries"] == 0 and info["flow"]["entries"] == 0
    # what was cleared is rebuilt on demand
    g = compile_function(ca.Function("cache_probe_fn2", [x], [x - 1.0]), jit=True)
    assert float(g(2.0)) == 1.0 and len(_files(cache_dir / "jit")) >= 1


def test_info_of_an_empty_cache(cache_dir, capsys):
    info = _info(capsys)
    assert info["jit"]["entries"] == 0 and info["flow"]["size_bytes"] == 0
    assert info["jit"]["path"] == str(cache_dir / "jit")
