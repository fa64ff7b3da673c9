"""``studio bench clip``: the optimal feedforward's RMS re-derived from its stored voltage, and an
existing result kept."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.errors import StudioError

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT / "problems" / "clip.toml"


def test_bench_clip_refuses_a_bad_horizon(tmp_path):
    from studio.bench.clip import run_bench_clip

    with pytest.raises(StudioError, match="horizon must be > 0"):
        run_bench_clip(tmp_path / "clip.json", problem_path=CLIP, duration_s=0.0)
    assert not (tmp_path / "clip.json").exists()


def test_bench_clip_is_a_command_that_keeps_an_existing_result(tmp_path, capsys):
    from studio.cli import main

    out = tmp_path / "clip.json"
    out.write_text("theirs\n")
    code = main(["bench", "clip", "--out", str(out), "--duration", "0.02"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert out.read_text() == "theirs\n"


def test_bench_clip_short_horizon(tmp_path):
    from studio.bench.clip import run_bench_clip
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.problem import load_problem
    from studio.simulate import IOChain, control_context, simulate

    out = tmp_path / "clip.json"
    doc = run_bench_clip(out, problem_path=CLIP, duration_s=0.03, max_iter=20,
                         tune_max_iter=1, ilc_trials=2)
    assert doc["horizon"]["n_samples"] == 301
    assert json.loads(out.read_text())["t1"] == json.loads(json.dumps(doc["t1"]))

    # the reported RMS is that of the stored voltage, simulated here independently
    problem = load_problem(CLIP)
    import dataclasses

    problem = dataclasses.replace(problem, reference=dataclasses.replace(
        problem.reference, duration_s=0.03))
    u = np.asarray(doc["nominal_u_cmd_V"])
    lo, hi = doc["voltage_range_V"]
    assert u.shape == (301,) and np.all(u >= lo) and np.all(u <= hi)
    io = IOChain(delay_samples=problem.sensor.delay_samples)
    sim = simulate(problem, OpenLoopVoltage(control_context(problem, io)), r_ctrl=u, io=io,
                   plant=problem.plant())
    rms = float(np.sqrt(np.mean((sim.x_m[0] - problem.reference_m(problem.time_s())) ** 2)))
    assert doc["t1"]["optimal_ff_rms_m"] == pytest.approx(rms, rel=1e-9)
    assert doc["t1"]["optimal_ff_rms_m"] < doc["t1"]["solves"]["optimal_ff"]["start_rms_m"]

    # the targets follow from the numbers
    t1, t2 = doc["t1"], doc["t2"]
    assert doc["targets"]["optimal_ff_within_5pct_of_independent"] == (
        abs(t1["optimal_ff_rms_m"] - t1["independent_rms_m"]) <= 0.05 * t1["independent_rms_m"])
    assert len(t2["own_optimum_rms_m"]) == len(t2["loop_rms_m"]) == 9
    assert t2["ratio_worst_loop_over_max_own_optimum"] == pytest.approx(
        max(t2["loop_rms_m"]) / max(t2["own_optimum_rms_m"]))
    assert doc["targets"]["loop_worst_within_10pct_of_max_own_optimum"] == (
        t2["ratio_worst_loop_over_max_own_optimum"] <= 1.10)
    # the best of the loops built on the table, the learning one re-derived from its trials
    loops = t2["loops"]
    assert set(loops) == {"ff-pid", "ilc"}
    assert t2["best_loop"] == min(loops, key=lambda k: max(loops[k]["rms_m"]))
    assert t2["loop_rms_m"] == loops[t2["best_loop"]]["rms_m"]
    from studio.outputs import read_csv

    runs = tmp_path / "clip" / "ilc"
    r_ref = problem.reference_m(problem.time_s())
    for i, rms in enumerate(loops["ilc"]["rms_m"]):
        rows = read_csv(runs / f"{i}.csv")
        np.testing.assert_array_equal(rows["r_m"], r_ref)
        assert np.all(rows["u_V"] >= lo - 1e-12) and np.all(rows["u_V"] <= hi + 1e-12)
        assert np.sqrt(np.mean((rows["x_m"] - rows["r_m"]) ** 2)) == pytest.approx(rms, rel=1e-12)

    # and the file is not replaced without force
    with pytest.raises(StudioError) as exc:
        run_bench_clip(out, problem_path=CLIP, duration_s=0.03)
    assert "\n" not in str(exc.value)
