"""``rc`` tuned by its own grid (:mod:`studio.tune.repetitive`) and rebuilt from its parameters file.

The problem is ``problems/tiny.toml`` (an overdamped stage: the repetitive module's default base
does not stabilise it, so the base is ``imc``), the grid narrowed to one candidate so the test is
fast.  The reference the rebuilt controller is checked against is the controller object
:func:`studio.controllers.repetitive.tune_rc` itself returns: the file's controller must simulate
bit for bit like it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.controllers.registry import build_controller
from studio.controllers.repetitive import tune_rc
from studio.errors import DesignError, StudioError
from studio.problem import load_problem
from studio.simulate import simulate
from studio.tune.params_file import load_params, params_document
from studio.tune.repetitive import tune_repetitive

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"
GRID = {"gains": (0.9,), "sections": (8,), "cutoffs": (0.5,), "n_simulate": 1}
BASE = "imc"


def _variant(tmp: Path, name: str, old: str, new: str) -> Path:
    text = TINY.read_text()
    assert old in text
    path = tmp / f"{name}.toml"
    path.write_text(text.replace(old, new, 1).replace('name = "tiny"', f'name = "{name}"', 1))
    return path


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rc")
    ref = 'signal = "rectified_sine"\namplitude_m = 30e-6\nfrequency_Hz = 4.0\n'
    stair = _variant(tmp, "stair", ref, 'signal = "staircase"\nlevels_m = [0.0, 10e-6, 20e-6]\n'
                                        'step_duration_s = 0.1\n')
    faster = _variant(tmp, "faster", "frequency_Hz = 4.0\n", "frequency_Hz = 5.0\n")
    return {"tiny": load_problem(TINY), "stair": load_problem(stair),
            "faster": load_problem(faster), "tmp": tmp}


@pytest.fixture(scope="module")
def tuned(problems):
    p = problems["tiny"]
    result = tune_repetitive(p, base=BASE, grid=GRID)
    path = problems["tmp"] / "rc.json"
    path.write_text(json.dumps(params_document(result, p), indent=2))
    return {"result": result, "file": path}


def test_the_file_records_the_structure_and_the_base(tuned):
    doc = json.loads(tuned["file"].read_text())
    assert doc["controller"] == "rc"
    opts = doc["options"]
    assert opts["q_sections"] == 8 and opts["q_filter"] == "sinc"
    assert opts["learning"] == "inverse" and opts["inject"] == "reference"
    assert opts["period_s"] == 0.25 and opts["base"] == BASE
    assert opts["base_options"]["filter_order"] == 2
    # the Q filter's design cutoff, not the half-power frequency the tuner also reports
    rebuilt = build_controller(load_problem(TINY), "rc", doc["params"], **opts)
    assert opts["q_cutoff_Hz"] == rebuilt.q_cutoff_Hz
    assert rebuilt.q_cutoff_Hz != tuned["result"].extra["rc"].get("q_cutoff_Hz")
    assert set(doc["params"]) == {"rc_gain", "lambda_s"}
    assert doc["result"]["optimizer"] == "grid"
    mem = doc["result"]["extra"]["rc"]["memory"]
    assert mem["period_samples"] == 500 and mem["delay_line_floats"] == rebuilt.delay_length


def test_the_file_rebuilds_the_tuned_controller_bit_for_bit(problems, tuned):
    p = problems["tiny"]
    reference = tune_rc(p, build_controller(p, BASE), scenarios=p.scenarios(), **GRID)
    doc = load_params(tuned["file"], "rc", p)
    rebuilt = build_controller(p, "rc", doc["params"], **doc["options"])
    a = simulate(p, reference["controller"], scenarios=p.scenarios())
    b = simulate(p, rebuilt, scenarios=p.scenarios())
    assert np.array_equal(a.u_V, b.u_V) and np.array_equal(a.x_m, b.x_m)
    # the whole-horizon RMS the tuner reports is that simulation's
    rms = np.sqrt(np.mean((b.r_m[None, :] - b.x_m) ** 2, axis=1))
    assert tuned["result"].worst_rms_m == pytest.approx(float(rms.max()), rel=1e-12)


def test_a_file_for_an_aperiodic_reference_is_refused_in_one_line(problems, tuned):
    with pytest.raises(StudioError) as exc:
        load_params(tuned["file"], "rc", problems["stair"], any_problem=True)
    text = str(exc.value)
    assert "\n" not in text and "options" in text and "not periodic" in text


def test_a_file_for_another_period_is_refused(problems, tuned):
    with pytest.raises(StudioError, match="period_s = 0.25 s is not the problem's reference "
                                          "period 0.2 s"):
        load_params(tuned["file"], "rc", problems["faster"], any_problem=True)


def test_an_unknown_base_or_option_is_refused(problems, tuned):
    doc = json.loads(tuned["file"].read_text())
    bad = problems["tmp"] / "bad.json"
    for key, value, fragment in (("base", "ff", "expected one of"),
                                 ("q_order", 2, "unknown option"),
                                 ("base_options", {"filter_order": 9.5}, "base option")):
        d = json.loads(json.dumps(doc))
        d["options"][key] = value
        bad.write_text(json.dumps(d))
        with pytest.raises(StudioError, match=fragment):
            load_params(bad, "rc", problems["tiny"])


def test_an_aperiodic_reference_is_refused_before_tuning(problems):
    with pytest.raises(DesignError, match="'staircase' is not periodic"):
        tune_repetitive(problems["stair"], base=BASE, grid=GRID)


def test_a_base_that_does_not_stabilise_the_stage_names_the_fix(problems):
    # ff-pid's default gains are another stage's: its loop is unstable on tiny.toml
    with pytest.raises(DesignError, match=r"does not stabilise .*--base"):
        tune_repetitive(problems["tiny"], base="ff-pid", grid=GRID)


def test_the_mean_objective_is_refused(problems):
    with pytest.raises(DesignError, match="objective 'mean' does not apply"):
        tune_repetitive(problems["tiny"], base=BASE, objective="mean", grid=GRID)


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("extra, option", [(("--optimizer", "pso"), "--optimizer"),
                                           (("--max-iter", "3"), "--max-iter"),
                                           (("--filter-order", "3"), "--filter-order")])
def test_cli_refuses_what_the_grid_does_not_use(capsys, extra, option):
    code, _, err = _cli(capsys, "tune", "rc", "-p", str(TINY), "--base", BASE, *extra)
    assert code == 2
    assert err.count("\n") == 1 and f"error: {option}: " in err and "drop it" in err


def test_cli_refuses_an_aperiodic_reference(capsys, problems):
    code, _, err = _cli(capsys, "tune", "rc", "-p", str(problems["stair"].path))
    assert code == 2 and err.count("\n") == 1
    assert "reference.signal: controller 'rc' repeats the reference's period" in err


def test_cli_base_belongs_to_ilc_and_rc(capsys):
    code, _, err = _cli(capsys, "tune", "ff", "-p", str(TINY), "--base", "imc")
    assert code == 2 and "--base: --base belongs to ilc and rc, not to ff" in err


def test_cli_simulate_and_scenario_runs_from_the_file(capsys, problems, tuned):
    out_dir = problems["tmp"] / "runs"
    code, out, _ = _cli(capsys, "simulate", "-p", str(TINY), "--controller", "rc", "--params",
                        str(tuned["file"]), "--scenarios", "--out", str(out_dir), "--json")
    assert code == 0
    summary = json.loads(out)
    doc = json.loads((out_dir / "scenarios.json").read_text())
    assert doc["options"]["base"] == BASE and doc["options"]["q_sections"] == 8
    # the scenario files hold the tuned controller's runs: their RMS is the tuner's
    assert doc["worst_rms_m"] == pytest.approx(tuned["result"].worst_rms_m, rel=1e-12)
    assert summary["rms_m"] == pytest.approx(tuned["result"].rms_m, rel=1e-12)


def test_compare_loads_the_file_and_reevaluates_it(problems, tuned):
    from studio.tune.compare import compare

    pdir = problems["tmp"] / "pdir"
    pdir.mkdir(exist_ok=True)
    (pdir / "rc.json").write_text(tuned["file"].read_text())
    comp = compare(problems["tiny"], ["rc"], params_dir=pdir)
    row = comp.rows()[0]
    assert row["controller"] == "rc" and row["options"]["base"] == BASE
    assert row["worst_rms_m"] == tuned["result"].worst_rms_m
    assert comp.results["rc"].margins["available"] is False


def test_cli_compare_accepts_rc_and_damped_pi_and_names_the_choices(capsys):
    code, _, err = _cli(capsys, "compare", "-p", str(TINY), "--controllers", "ff,lqr")
    assert code == 2 and "'damped-pi', 'rc'" in err and err.count("\n") == 1
