"""``studio run`` with ``"rc"`` in ``[flow] controllers``: tuned, simulated, exported, reported.

The problem is ``problems/tiny.toml`` with ``controllers = ["rc"]`` and ``rc_base = "imc"`` (the
repetitive module's default base does not stabilise that overdamped stage).  The report's numbers
are checked against what they come from: the controller rebuilt from the tuning result simulates
bit for bit the time series the report wrote; the C of the best controller (rc) was verified
against the model and states the memory of its delay line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.controllers.registry import build_controller
from studio.flow.run import planned_stages, run_flow
from studio.flow.options import FlowOptions
from studio.outputs import read_parquet
from studio.problem import load_problem
from studio.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("flow_rc")
    text = TINY.read_text().replace("[flow]\n", '[flow]\ncontrollers = ["rc"]\n'
                                                'rc_base = "imc"\n', 1)
    path = base / "tiny_rc.toml"
    path.write_text(text)
    problem = load_problem(path)
    res = run_flow(problem, base / "report", cache_dir=False, progress=False)
    return {"problem": problem, "res": res, "out": base / "report"}


def test_the_stages_of_rc(run):
    opts = FlowOptions.from_problem(run["problem"])
    assert planned_stages(run["problem"], opts) == [
        "record", "identify-lsq", "identify-pso", "tune:rc", "simulate:rc", "codegen-best",
        "report"]
    assert run["res"].results["best"] == "rc"


def test_the_tuned_rc_rebuilds_the_written_series(run):
    p, results = run["problem"], run["res"].results
    tune = results["controllers"]["rc"]["tune"]
    assert tune["options"]["base"] == "imc" and tune["optimizer"] == "grid"
    ctrl = build_controller(p, "rc", tune["params"], **tune["options"])
    sim = simulate(p, ctrl, scenarios=[{}], quantize="exact")
    cols = read_parquet(run["out"] / "timeseries" / "rc.parquet")
    assert np.array_equal(cols["x_m"], sim.x_m[0]) and np.array_equal(cols["u_V"], sim.u_V[0])
    assert results["controllers"]["rc"]["analysis"]["available"] is False


def test_the_c_of_rc_is_verified_and_states_its_memory(run):
    cg = run["res"].results["codegen"]["best"]
    assert cg["controller"] == "rc" and cg["ok"], cg["problems"]
    assert cg["max_abs_du_V"] == 0.0 or cg["precision"] == "float"
    assert cg["memory"]["period_samples"] == 500
    assert (run["out"] / "c" / "best" / "rc" / "rc.c").is_file()
    report = (run["out"] / "REPORT.md").read_text()
    assert "### rc (" in report and "500 samples per period" in report


def test_the_report_checks(run, capsys):
    assert main(["run", "--check", str(run["out"])]) == 0
