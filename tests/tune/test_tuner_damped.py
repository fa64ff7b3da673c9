"""``studio tune damped-pi``: the generic tuner on the damped tracking loop of the scan stage.

Its loop crosses 0 dB twice by design (the PI's crossover and the damping filter's near the
7.7 kHz resonance), and the phase margin reported at the second is the angle of -L, about -160
deg, although L is there at about +20 deg, far from -1.  The tuner checks such a loop by its
modulus margin ``min |1 + L|`` instead (:data:`studio.tune.tuner.MODULUS_MARGIN`); the test
checks that criterion against the loop's frequency response computed here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studio.cli import main
from studio.controllers.analysis import loop_analysis
from studio.controllers.registry import build_controller
from studio.problem import load_problem
from studio.tune.params_file import load_params
from studio.tune.tuner import MIN_STABILITY_MARGIN, _margins, margins_ok

ROOT = Path(__file__).resolve().parents[2]
SCAN = ROOT / "problems" / "scan.toml"


@pytest.fixture(scope="module")
def scan():
    return load_problem(SCAN)


def test_the_damping_loop_is_checked_by_its_modulus_margin(scan):
    ctrl = build_controller(scan, "damped-pi")
    m = _margins(scan, ctrl)
    assert m["criterion"] == "modulus"
    # the first-crossover reading that made every design "violating"
    assert m["phase_margin_deg"] < -90
    la = loop_analysis(ctrl)
    # at that crossover L is far from -1: |1 + L| is about 2
    at = loop_analysis(ctrl, f_Hz=[m["f_gain_crossover_Hz"]]).L[0]
    assert abs(at) == pytest.approx(1.0, rel=1e-6) and abs(1 + at) > 1.5
    assert m["stability_margin"] == pytest.approx(float(np.min(np.abs(1 + la.L))), rel=1e-12)
    assert margins_ok(m) == (m["stability_margin"] >= MIN_STABILITY_MARGIN)


def test_the_modulus_criterion():
    base = {"available": True, "criterion": "modulus", "stable": True, "phase_margin_deg": -160}
    assert margins_ok({**base, "stability_margin": 0.6})
    assert not margins_ok({**base, "stability_margin": 0.4})
    assert not margins_ok({**base, "stability_margin": 0.6, "stable": False})


def test_cli_tunes_damped_pi_and_its_file_rebuilds_it(capsys, tmp_path, scan):
    out = tmp_path / "damped.json"
    code = main(["tune", "damped-pi", "-p", str(SCAN), "--max-iter", "1", "--out", str(out),
                 "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    assert summary["margins"]["criterion"] == "modulus"
    assert summary["constraints"]["min_stability_margin"] == MIN_STABILITY_MARGIN
    # the tuned loop keeps the modulus margin (the start design has it)
    assert summary["margins"]["stability_margin"] >= MIN_STABILITY_MARGIN
    assert summary["constraints"]["margins_ok"]
    doc = load_params(out, "damped-pi", scan)
    ctrl = build_controller(scan, "damped-pi", doc["params"], **doc["options"])
    assert ctrl.params == summary["params"]
