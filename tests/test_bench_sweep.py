"""``studio bench sweep``: the same scenarios in-process and on a local Dask cluster."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from studio.errors import StudioError

ROOT = Path(__file__).resolve().parents[1]
THESIS = ROOT / "problems" / "thesis.toml"


def test_bench_sweep_refuses_no_scenarios(tmp_path):
    from studio.bench.sweep import run_bench_sweep

    with pytest.raises(StudioError, match="at least one scenario"):
        run_bench_sweep(tmp_path / "sweep.json", problem_path=THESIS, n_scenarios=0)
    assert not (tmp_path / "sweep.json").exists()


def test_bench_sweep_is_a_command_that_keeps_an_existing_result(tmp_path, capsys):
    from studio.cli import main

    out = tmp_path / "sweep.json"
    out.write_text("theirs\n")
    code = main(["bench", "sweep", "--out", str(out), "--duration", "0.02"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert out.read_text() == "theirs\n"


def test_bench_sweep_dask_matches_in_process(tmp_path):
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        pytest.skip("dask.distributed is not installed: bench sweep needs a local Dask cluster")
    from studio.bench.sweep import CONTROLLER, run_bench_sweep
    from studio.controllers.registry import build_controller
    from studio.problem import load_problem
    from studio.simulate import simulate

    out = tmp_path / "sweep.json"
    doc = run_bench_sweep(out, problem_path=THESIS, n_scenarios=6, duration_s=0.02, workers=2)
    assert doc["results_equal"] is True
    assert doc["max_relative_difference"] == 0.0
    assert doc["chunked_results_equal"] is True
    assert doc["n_scenarios"] == 6 and doc["dask"]["workers"] == 2
    assert doc["n_samples"] == 201
    assert json.loads(out.read_text())["results_equal"] is True

    problem = load_problem(THESIS)
    problem = dataclasses.replace(problem, reference=dataclasses.replace(
        problem.reference, duration_s=0.02))
    res = simulate(problem, build_controller(problem, CONTROLLER, None))
    rms = float(np.sqrt(np.mean((res.r_m - res.x_m[0]) ** 2)))
    assert doc["rms"]["nominal_m"] == rms
    assert doc["rms"]["worst_m"] >= rms
