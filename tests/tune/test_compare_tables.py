"""The comparison's voltage-table rows (studio.tune.compare_tables): the learned table's row is
its last trial, re-derived here by replaying that trial's applied voltage open loop; the optimal
feedforward's row beats the inverse model it starts from on the nominal plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.learning.ilc import run_ilc
from studio.problem import load_problem
from studio.replay import replay
from studio.tune.compare import compare
from studio.tune.compare_tables import learned_result

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny():
    return load_problem(ROOT / "problems" / "tiny.toml")


def test_the_ilc_row_is_the_last_trial_replayed_open_loop(tiny):
    row = learned_result(tiny, {}, trials=2, base="ff")
    ref = run_ilc(tiny, "ff", trials=2)
    assert row.scenario_rms_m == ref.rms_m[-1].tolist()  # the same trials, the same seeds
    plant = tiny.truth_plant()
    pp = np.stack([plant.param_vector(s) for s in tiny.scenarios()], axis=1)
    x = replay(plant, tiny.Ts_s, ref.last.u_V, pp, plant.reference_substeps(tiny.Ts_s))
    rms = np.sqrt(np.mean((tiny.reference_m()[None, :] - x) ** 2, axis=1))
    assert np.allclose(row.scenario_rms_m, rms, rtol=0, atol=2e-11)
    assert abs(row.worst_rms_m - rms.max()) < 2e-11
    assert row.extra["ilc"]["worst_rms_m_per_trial"][-1] == pytest.approx(row.worst_rms_m)


def test_optimal_ff_beats_the_inverse_model_nominally(tiny):
    comp = compare(tiny, ["ff", "optimal-ff"])
    ff, opt = comp.results["ff"], comp.results["optimal-ff"]
    assert opt.rms_m < ff.rms_m
    assert opt.margins["available"] is False and opt.optimizer == "ipopt"
    # the IPOPT prediction is the design model's noise-free RMS; the row is the truth's run
    pred = opt.extra["optimal_ff"]["predicted_rms_m"]
    assert opt.rms_m == pytest.approx(pred, rel=0.2)


def test_ilc_on_an_aperiodic_reference_is_refused_in_one_line(tmp_path, capsys):
    text = (ROOT / "problems" / "tiny.toml").read_text()
    old = 'signal = "rectified_sine"\namplitude_m = 30e-6\nfrequency_Hz = 4.0\n'
    assert old in text
    path = tmp_path / "stair.toml"
    path.write_text(text.replace(old, 'signal = "staircase"\nlevels_m = [0.0, 10e-6]\n'
                                      'step_duration_s = 0.1\n'))
    assert main(["compare", "--problem", str(path), "--controllers", "ilc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not periodic" in err[0]
    assert main(["compare", "--problem", str(path), "--controllers", "lqr"]) == 2
    assert "optimal-ff" in capsys.readouterr().err
