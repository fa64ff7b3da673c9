"""``studio run`` on a truth that is not the design model, with the design model identified
from the truth's record (``[flow] design_model = "identified"``): the report says which model
was designed on and which was run, and gives each controller's RMS on both."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from studio.flow.run import run_flow
from studio.problem import parse_problem

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def truth_run(tmp_path_factory):
    data = tomllib.loads((ROOT / "problems" / "tiny.toml").read_text())
    data["name"] = "tiny_truth"
    data["truth"] = {"gain_N_per_V": 1.1 * data["plant"]["gain_N_per_V"],
                     "creep": {"model": "modes", "gains": [0.01], "time_constants_s": [0.2]}}
    data["flow"].update({"design_model": "identified", "controllers": ["ff", "ff-pid"]})
    # T held at its data-sheet value: M, D, K and T together leave the scale undetermined
    data["identification"]["fit"] = ["mass_kg", "damping_Ns_per_m", "stiffness_N_per_m"]
    problem = parse_problem(data, str(ROOT / "problems" / "tiny_truth.toml"), "0" * 64)
    base = tmp_path_factory.mktemp("truth")
    return problem, run_flow(problem, base / "tiny_truth", cache_dir=base / "cache",
                             progress=False)


def test_the_report_names_both_models(truth_run):
    problem, res = truth_run
    models = res.results["problem"]["models"]
    assert models["design"]["kind"] == "identified" and models["truth"]["given"]
    # the design model is least squares' estimate from the truth's record, not the problem's
    lsq = res.results["identification"]["lsq"]["params"]
    assert models["design"]["params"]["K_N_per_m"] == lsq["K_N_per_m"] != problem.linear.K_N_per_m
    assert models["design"]["params"]["T_N_per_V"] == problem.linear.T_N_per_V  # held
    assert models["truth"]["params"]["T_N_per_V"] == pytest.approx(1.1 * problem.linear.T_N_per_V)
    assert "creep_g1" in models["truth"]["params"] and "creep_g1" not in models["design"]["params"]
    md = (res.out_dir / "REPORT.md").read_text()
    assert "identified by least squares on the record of the truth" in md
    assert "design model RMS" in md


def test_every_controller_has_its_truth_and_design_model_rms(truth_run):
    _, res = truth_run
    for name, c in res.results["controllers"].items():
        d = c["design_model_metrics"]
        assert d["rms_m"] > 0 and c["metrics"]["rms_m"] > 0
        assert c["accuracy"]["nominal"]["converged"] and c["accuracy"]["worst"]["converged"]
    # without feedback the creep, which the design model does not have, is not compensated:
    # the feedforward is worse on the truth than on its own model (the fit of the zero-order-
    # hold record absorbs part of the creep's slow lag in the linear part: 25 against 20 nm)
    ff = res.results["controllers"]["ff"]
    assert ff["metrics"]["rms_m"] > 1.1 * ff["design_model_metrics"]["rms_m"]
