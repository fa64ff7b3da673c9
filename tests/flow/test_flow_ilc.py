"""``studio run`` with ``"ilc"`` in ``[flow] controllers``: the stage ``learn:ilc`` and its report.

The problem is ``problems/tiny.toml`` cut to one period of its rectified sine (0.25 s, 501
samples at 2 kHz), with ``controllers = ["ff", "ilc"]`` and three learning trials.  Every number
the report gives for the learning is re-derived from the files it wrote: the last trial's RMS
from the Parquet series, the series themselves from their applied voltage (the truth driven open
loop by ``u_V``, another integrator), the wave-table file from the tables file.  A second run on
the same cache takes the stage from the cache and gives the same hashes; ``studio run --check``
agrees with the report.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.errors import StudioError
from studio.flow.options import FlowOptions
from studio.flow.run import LEARN_STAGE, planned_stages, run_flow
from studio.outputs import parquet_metadata, read_parquet
from studio.problem import load_problem

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "problems" / "tiny.toml"
TRIALS = 3
#: the replay's agreement with the written true position (as tests/test_results.py)
REPLAY_TOLERANCE_M = 2e-11

pytestmark = pytest.mark.slow


def _problem_file(tmp_path: Path, flow: str) -> Path:
    text = TINY.read_text()
    assert "duration_s = 0.5\n" in text and "[flow]\n" in text
    text = text.replace("duration_s = 0.5\n", "duration_s = 0.25\n", 1)
    text = text.replace("[flow]\n", "[flow]\n" + flow, 1)
    path = tmp_path / "tiny_ilc.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("flow_ilc")
    path = _problem_file(base, f'controllers = ["ff", "ilc"]\nilc_trials = {TRIALS}\n')
    problem = load_problem(path)
    cache = base / "cache"
    a = run_flow(problem, base / "a", cache_dir=cache, progress=False)
    b = run_flow(problem, base / "b", cache_dir=cache, progress=False)
    return {"problem": problem, "a": a, "b": b, "cache": cache, "base": base}


def _rms(cols) -> float:
    return float(np.sqrt(np.mean((cols["x_m"] - cols["r_m"]) ** 2)))


def test_the_stage_writes_the_series_tables_and_wave_table(runs):
    out = runs["a"].out_dir
    ilc = runs["a"].results["ilc"]
    assert ilc["timeseries"] == {"nominal": "timeseries/ilc.parquet",
                                 "worst": "timeseries/ilc_worst.parquet"}
    ff_cols = read_parquet(out / "timeseries" / "ff.parquet")
    ff_meta = parquet_metadata(out / "timeseries" / "ff.parquet")
    for label, rel in ilc["timeseries"].items():
        cols = read_parquet(out / rel)
        meta = parquet_metadata(out / rel)
        assert list(cols) == list(ff_cols)
        assert meta["format"] == ff_meta["format"] and meta["columns"] == ff_meta["columns"]
        assert meta["controller"] == "ilc" and meta["scenario"] == label
    tables = read_parquet(out / ilc["tables"])
    S = len(runs["problem"].scenarios())
    assert list(tables) == ["t_s"] + [f"v{i}_V" for i in range(S)]
    np.testing.assert_array_equal(tables["t_s"], ff_cols["t_s"])
    from studio.controllers.table_file import load_table_file

    doc = load_table_file(out / ilc["table_file"], runs["problem"])
    assert doc["source"] == "ilc" and doc["base"] == "ff"
    np.testing.assert_array_equal(np.asarray(doc["table_V"]), tables["v0_V"])


def test_results_equal_the_rms_of_the_written_series(runs):
    """The last trial's RMS, recomputed from the Parquet files alone."""
    out = runs["a"].out_dir
    ilc = json.loads((out / "results.json").read_text())["ilc"]
    S = len(runs["problem"].scenarios())
    rms = np.asarray(ilc["rms_m_per_trial"])
    assert rms.shape == (TRIALS + 1, S) and ilc["trials"] == TRIALS
    assert len(ilc["seeds"]) == TRIALS + 1 and len(set(ilc["seeds"])) == TRIALS + 1
    nominal = read_parquet(out / ilc["timeseries"]["nominal"])
    worst = read_parquet(out / ilc["timeseries"]["worst"])
    meta = parquet_metadata(out / ilc["timeseries"]["worst"])
    index = ilc["worst_scenario"]["index"]
    assert int(meta["scenario_index"]) == index == int(np.argmax(rms[-1]))
    assert json.loads(meta["scenario_overrides"]) == ilc["worst_scenario"]["overrides"]
    assert ilc["nominal_rms_m"] == pytest.approx(_rms(nominal), rel=1e-12)
    assert rms[-1, 0] == pytest.approx(_rms(nominal), rel=1e-12)
    assert ilc["worst_rms_m"] == pytest.approx(_rms(worst), rel=1e-12)
    assert ilc["worst_rms_m"] == pytest.approx(rms[-1].max(), rel=1e-12)
    assert ilc["first_trial"]["worst_rms_m"] == pytest.approx(rms[0].max(), rel=1e-12)
    assert ilc["metrics"]["rms_m"] == pytest.approx(_rms(nominal), rel=1e-12)
    # learning helps: every scenario ends well below where it started
    assert np.all(rms[-1] < 0.5 * rms[0])
    d = ilc["design"]
    assert len(d["contraction"]) == S and max(d["contraction"]) < 1.0
    assert {"gain", "q_cutoff", "q_cutoff_Hz", "rho_rel", "shift"} <= set(d)
    manifest = runs["a"].manifest
    assert manifest["seeds"]["ilc_trials"] == ilc["seeds"]
    assert {"timeseries/ilc.parquet", "timeseries/ilc_worst.parquet",
            "ilc/tables.parquet"} <= set(manifest["hash"]["timeseries"])


def test_written_series_are_the_truths_response_to_their_voltage(runs):
    """Replay each series' applied voltage through the truth (classical RK4, twice the
    reference sub-steps) and compare with its true position."""
    from studio.simulate import replay

    problem = runs["problem"]
    plant = problem.truth_plant()
    for rel in runs["a"].results["ilc"]["timeseries"].values():
        path = runs["a"].out_dir / rel
        cols = read_parquet(path)
        overrides = json.loads(parquet_metadata(path)["scenario_overrides"])
        x = replay(plant, problem.Ts_s, cols["u_V"], plant.param_vector(overrides),
                   2 * plant.reference_substeps(problem.Ts_s), "rk4")[0]
        assert float(np.sqrt(np.mean((cols["x_m"] - x) ** 2))) < REPLAY_TOLERANCE_M, rel


def test_the_second_run_takes_the_stage_from_the_cache(runs):
    first = {s["name"]: s["cached"] for s in runs["a"].stages}
    second = {s["name"]: s["cached"] for s in runs["b"].stages}
    assert first[LEARN_STAGE] is False and second[LEARN_STAGE] is True
    assert runs["a"].manifest["hash"] == runs["b"].manifest["hash"]
    assert list(second) == planned_stages(runs["problem"], FlowOptions.from_problem(
        runs["problem"]))


def test_the_report_shows_the_learning(runs):
    out = runs["a"].out_dir
    md = (out / "REPORT.md").read_text()
    html = (out / "report.html").read_text()
    assert "## Iterative learning control" in md
    for name in ("ilc_convergence", "ilc_table"):
        assert f"(figures/{name}.png)" in md and f"figures/{name}.png" in html
        png = (out / "figures" / f"{name}.png").read_bytes()
        assert png.startswith(b"\x89PNG")
    ilc = runs["a"].results["ilc"]
    assert f"{1e9 * ilc['worst_rms_m']:.4g}" in md   # the short table's last-trial worst RMS


def test_check_agrees_with_the_report(runs):
    from studio.flow.check import check_report

    res = check_report(runs["a"].out_dir, cache_dir=runs["cache"], progress=False)
    assert res.ok, res.summary()
    assert "results.json:ilc" in [i.name for i in res.items]


def test_ilc_settings_are_checked(tmp_path):
    with pytest.raises(StudioError, match="at least one tuned controller"):
        FlowOptions(controllers=("ilc",)).check()
    with pytest.raises(StudioError, match="ilc_base 'imc'.*add it to controllers"):
        FlowOptions(controllers=("ff", "ilc"), ilc_base="imc").check()
    with pytest.raises(StudioError, match="ilc_base: 'mimc'"):
        FlowOptions(controllers=("mimc", "ilc"), ilc_base="mimc").check()
    with pytest.raises(StudioError, match="ilc_trials"):
        FlowOptions(controllers=("ff", "ilc"), ilc_trials=0).check()
    FlowOptions(controllers=("imc", "ilc"), ilc_base="imc").check()
    bad = _problem_file(tmp_path, 'controllers = ["ff", "ilc"]\nilc_trials = 2.5\n')
    with pytest.raises(StudioError, match="flow.ilc_trials") as err:
        load_problem(bad)
    assert "\n" not in str(err.value)
    bad.write_text(bad.read_text().replace("ilc_trials = 2.5", 'ilc_base = "imc"'))
    with pytest.raises(StudioError, match="ilc_base 'imc'"):
        load_problem(bad)


def test_the_default_flow_does_not_learn():
    thesis = FlowOptions.from_problem(load_problem(ROOT / "problems" / "thesis.toml"))
    assert not thesis.learns and thesis.tuned_controllers == thesis.controllers
    assert LEARN_STAGE not in planned_stages(None, thesis)
    scan = FlowOptions.from_problem(load_problem(ROOT / "problems" / "scan.toml"))
    assert scan.learns and LEARN_STAGE in planned_stages(None, scan)
