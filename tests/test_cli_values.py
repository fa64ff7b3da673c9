"""Hostile command-line values: refused by the parser or before any work, in one line, exit 2.

Every case runs ``studio.cli.main`` in-process on problems/tiny.toml and checks the exit code,
that stderr is one line naming the option, that nothing was written, and (for the values that
used to hang or to be silently replaced) that the refusal comes at once.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from studio.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "problems" / "tiny.toml")


def _refused(capsys, argv, *fragments, seconds: float = 15.0):
    start = time.perf_counter()
    code = main([str(a) for a in argv])
    wall = time.perf_counter() - start
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for f in fragments:
        assert f in err, err
    assert wall < seconds, f"refused only after {wall:.1f} s"
    return err


@pytest.mark.parametrize("argv, fragments", [
    (["simulate", "-p", TINY, "--controller", "ff", "--seed", "-1"], ["--seed", ">= 0"]),
    (["simulate", "-p", TINY, "--controller", "imc", "--filter-order", "1000"],
     ["--filter-order", "MAX_FILTER_ORDER"]),
    (["simulate", "-p", TINY, "--seed", "1.5"], ["--seed", "integer"]),
    (["datagen", "-p", TINY, "--seed", "-3", "--out", "{out}"], ["--seed"]),
    (["datagen", "-p", TINY, "--duration", "nan", "--out", "{out}"], ["--duration", "finite"]),
    (["datagen", "-p", TINY, "--duration", "1e9", "--out", "{out}"],
     ["--duration", "MAX_SAMPLES"]),
    (["datagen", "-p", TINY, "--amplitude-V", "inf", "--out", "{out}"], ["--amplitude-V"]),
    (["tune", "ff-pid", "-p", TINY, "--horizon-s", "-1", "--out", "{out}"], ["--horizon-s"]),
    (["tune", "ff-pid", "-p", TINY, "--horizon-s", "nan", "--out", "{out}"], ["--horizon-s"]),
    (["tune", "ff-pid", "-p", TINY, "--workers", "-2", "--out", "{out}"], ["--workers"]),
    (["tune", "ff-pid", "-p", TINY, "--workers", "0", "--out", "{out}"], ["--workers"]),
    (["tune", "ff-pid", "-p", TINY, "--max-iter", "0", "--out", "{out}"], ["--max-iter"]),
    (["tune", "ff-pid", "-p", TINY, "--max-iter", "-5", "--out", "{out}"], ["--max-iter"]),
    (["identify", "-p", TINY, "--data", "{out}", "--max-iter", "0"], ["--max-iter"]),
    (["identify", "-p", TINY, "--data", "{out}", "--skip", "-1"], ["--skip"]),
    (["run", TINY, "--tune-max-iter", "-1", "--out", "{out}"], ["--tune-max-iter"]),
    (["run", TINY, "--pso-max-iter", "0", "--out", "{out}"], ["--pso-max-iter"]),
    (["codegen", "ff", "-p", TINY, "--sil-horizon-s", "-1", "--out", "{out}"],
     ["--sil-horizon-s"]),
    (["bench", "sim", "--scenarios", "0", "--out", "{out}"], ["--scenarios"]),
    (["bench", "sim", "--threads", "100000", "--out", "{out}"], ["--threads", "MAX_WORKERS"]),
])
def test_bad_values_are_refused_before_the_work(capsys, tmp_path, argv, fragments):
    out = tmp_path / "out"
    _refused(capsys, [a.replace("{out}", str(out)) for a in argv], *fragments)
    assert not out.exists()


def test_an_unreachable_scheduler_fails_fast_and_writes_nothing(capsys, tmp_path, monkeypatch):
    import studio.tune.executor as executor

    monkeypatch.setattr(executor, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "p.json"
    _refused(capsys, ["tune", "ff-pid", "-p", TINY, "--scheduler", "tcp://127.0.0.1:9",
                      "--out", out], "--scheduler", "cannot reach", seconds=20.0)
    assert not out.exists()


def test_a_coarse_voltage_file_is_refused_not_simulated_for_minutes(capsys, tmp_path):
    v = tmp_path / "v.csv"
    v.write_text("t_s,u_V\n" + "".join(f"{5.0 * k!r},{50.0 * (k % 2)!r}\n" for k in range(12)))
    _refused(capsys, ["simulate", "-p", TINY, "--voltage", v], "v.csv", "MAX_SUBSTEPS")


def test_help_and_version_still_exit_zero(capsys):
    assert main(["--version"]) == 0
    assert main(["tune", "--help"]) == 0
    assert "usage" in capsys.readouterr().out
