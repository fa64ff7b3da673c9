"""``studio run`` with ``"optimal-ff"`` in ``[flow] controllers``: the stage
``optimize:optimal-ff`` and its report.

The problem is ``problems/tiny.toml`` cut to one period of its rectified sine (0.25 s, 501
samples at 2 kHz), with ``controllers = ["ff", "optimal-ff"]``.  Every number the report gives
for the optimal feedforward is re-derived from the files it wrote: the RMS from the Parquet
series, the series from their applied voltage (the truth driven open loop by ``u_V``, another
integrator), the applied voltage from the wave-table file (the table delayed by the computation
delay); a second run takes the stage from the cache, and ``studio run --check`` agrees.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.errors import StudioError
from studio.flow.options import FlowOptions
from studio.flow.run import OPTIMIZE_STAGE, planned_stages, run_flow
from studio.outputs import parquet_metadata, read_parquet
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"
REPLAY_TOLERANCE_M = 2e-11

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("flow_optimal")
    text = TINY.read_text()
    assert "duration_s = 0.5\n" in text and "[flow]\n" in text
    text = text.replace("duration_s = 0.5\n", "duration_s = 0.25\n", 1)
    text = text.replace("[flow]\n", '[flow]\ncontrollers = ["ff", "optimal-ff"]\n', 1)
    path = base / "tiny_opt.toml"
    path.write_text(text)
    problem = load_problem(path)
    cache = base / "cache"
    a = run_flow(problem, base / "a", cache_dir=cache, progress=False)
    b = run_flow(problem, base / "b", cache_dir=cache, progress=False)
    return {"problem": problem, "a": a, "b": b, "cache": cache}


def _rms(cols) -> float:
    return float(np.sqrt(np.mean((cols["x_m"] - cols["r_m"]) ** 2)))


def test_results_are_the_written_series_and_the_table(runs):
    from studio.controllers.table_file import load_table_file

    out, problem = runs["a"].out_dir, runs["problem"]
    o = json.loads((out / "results.json").read_text())["optimal_ff"]
    nominal = read_parquet(out / o["timeseries"]["nominal"])
    worst = read_parquet(out / o["timeseries"]["worst"])
    meta = parquet_metadata(out / o["timeseries"]["worst"])
    assert meta["controller"] == "optimal-ff"
    assert int(meta["scenario_index"]) == o["worst_scenario"]["index"]
    assert int(np.argmax(o["scenario_rms_m"])) == o["worst_scenario"]["index"]
    assert o["nominal_rms_m"] == pytest.approx(_rms(nominal), rel=1e-12)
    assert o["worst_rms_m"] == pytest.approx(_rms(worst), rel=1e-12)
    assert len(o["scenario_rms_m"]) == len(problem.scenarios())
    # the applied voltage is the wave table's command, delayed by the computation delay
    table = np.asarray(load_table_file(out / o["table_file"], problem)["table_V"])
    d = problem.sensor.delay_samples
    lsb = problem.actuator.dac_lsb_V * problem.actuator.amplifier_gain
    assert np.max(np.abs(nominal["u_V"][d:] - table[:len(table) - d])) <= lsb
    # the optimum beats the inverse model it starts from, on the nominal truth (= the model)
    ff = runs["a"].results["controllers"]["ff"]["tune"]
    assert o["nominal_rms_m"] < ff["rms_m"]
    assert o["solver"]["predicted_rms_m"] <= o["solver"]["start_rms_m"]


def test_written_series_are_the_truths_response_to_their_voltage(runs):
    from studio.simulate import replay

    problem = runs["problem"]
    plant = problem.truth_plant()
    for rel in runs["a"].results["optimal_ff"]["timeseries"].values():
        path = runs["a"].out_dir / rel
        cols = read_parquet(path)
        overrides = json.loads(parquet_metadata(path)["scenario_overrides"])
        x = replay(plant, problem.Ts_s, cols["u_V"], plant.param_vector(overrides),
                   2 * plant.reference_substeps(problem.Ts_s), "rk4")[0]
        assert float(np.sqrt(np.mean((cols["x_m"] - x) ** 2))) < REPLAY_TOLERANCE_M, rel


def test_cache_report_and_check(runs):
    from studio.flow.check import check_report

    first = {s["name"]: s["cached"] for s in runs["a"].stages}
    second = {s["name"]: s["cached"] for s in runs["b"].stages}
    assert first[OPTIMIZE_STAGE] is False and second[OPTIMIZE_STAGE] is True
    assert runs["a"].manifest["hash"] == runs["b"].manifest["hash"]
    assert list(second) == planned_stages(runs["problem"],
                                          FlowOptions.from_problem(runs["problem"]))
    md = (runs["a"].out_dir / "REPORT.md").read_text()
    assert "## Optimal feedforward" in md
    for name in ("optimal-ff_table", "optimal-ff_error"):
        assert (runs["a"].out_dir / "figures" / f"{name}.png").read_bytes().startswith(b"\x89PNG")
    res = check_report(runs["a"].out_dir, cache_dir=runs["cache"], progress=False)
    assert res.ok, res.summary()
    assert "results.json:optimal_ff" in [i.name for i in res.items]


def test_optimal_ff_alone_is_refused():
    with pytest.raises(StudioError, match="need at least one tuned controller"):
        FlowOptions(controllers=("optimal-ff",)).check()
    assert FlowOptions(controllers=("ff", "optimal-ff")).tuned_controllers == ("ff",)
