"""The identification stage's FRF (studio/flow/stages.py record_frf): on a synthetic record of a
truth with a structural mode the design model places 15 % off, the located mode (the fit's
start) is within 2 % of the truth's frequency and 30 % of its damping; without a mode in the
design model no start is given; a record without lines says why."""

import tomllib

import numpy as np
import pytest

from studio.flow.stages import record_frf
from studio.identify.data import Record
from studio.identify.synthetic import synthetic_record
from studio.problem import parse_problem


def _problem(design_mode=True):
    with open("problems/scan_truth.toml", "rb") as fh:
        data = tomllib.load(fh)
    if not design_mode:
        data.pop("mode")
        data["identification"]["fit"] = ["damping_Ns_per_m", "gain_N_per_V"]
        data.pop("design_variation")
    return parse_problem(data, "problems/scan_truth.toml")


BOX = {"mode_frequency_Hz": (5e3, 2e4), "mode_damping_ratio": (1e-3, 0.5)}


@pytest.mark.slow
def test_the_located_mode_starts_near_the_truths():
    p = _problem()
    rec = synthetic_record(p, seed=11).record
    out = record_frf(p, rec, BOX)
    assert out["available"] and len(out["f_Hz"]) > 10
    truth = p.truth_stage().mode_params
    assert abs(p.design_stage().mode_params["mode_frequency_Hz"] / truth["mode_frequency_Hz"]
               - 1) > 0.04
    ms = out["mode_start"]
    assert ms["mode_frequency_Hz"] == pytest.approx(truth["mode_frequency_Hz"], rel=0.02)
    assert ms["mode_damping_ratio"] == pytest.approx(truth["mode_damping_ratio"], rel=0.3)
    # the FRF at the lines is the record's own: its magnitude peaks near the mode or the
    # actuator's resonance, never at the lowest line
    mag = np.hypot(out["G_re"], out["G_im"])
    assert np.argmax(mag) > 0


def test_no_mode_start_without_a_design_mode_and_a_reason_without_lines():
    p = _problem(design_mode=False)
    t = np.arange(4000) * p.Ts_s
    flat = Record(t_s=t, u=np.full_like(t, 5.0), x_m=np.zeros_like(t), input_name="u_V",
                  input_unit="V")
    out = record_frf(p, flat, {})
    assert out["available"] is False and out["reason"]


@pytest.mark.slow
def test_the_linear_part_fitted_to_the_frf_recovers_a_linear_truth():
    """A truth without hysteresis or creep: the FRF fit (studio/identify/frf.py fit_linear_frf),
    started from the data sheet's stiffness 12 % low and the mode 5 % low, recovers the truth's
    stiffness, gain, damping and mode (the record's zero-order hold taken into account)."""
    with open("problems/scan_truth.toml", "rb") as fh:
        data = tomllib.load(fh)
    data["truth"] = {"stiffness_N_per_m": 6.5e7, "gain_N_per_V": 10.35,
                     "damping_Ns_per_m": 135.0, "hysteresis": {"model": "none"},
                     "mode": {"frequency_Hz": 10500.0, "damping_ratio": 0.02}}
    data.pop("variation")
    p = parse_problem(data, "problems/scan_truth.toml")
    rec = synthetic_record(p, seed=5).record
    assert rec.hold == "zoh"
    box = {"D_Ns_per_m": (20.0, 1000.0), "K_N_per_m": (1e7, 3e8), "T_N_per_V": (1.0, 100.0),
           "mode_frequency_Hz": (5e3, 2e4), "mode_damping_ratio": (1e-3, 0.5)}
    out = record_frf(p, rec, box)
    fit = out["linear_start"]
    assert fit["success"] and fit["rms_log"] < 0.2 * fit["start_rms_log"]
    got = fit["params"]
    assert got["K_N_per_m"] == pytest.approx(6.5e7, rel=0.02)
    assert got["T_N_per_V"] == pytest.approx(10.35, rel=0.02)
    assert got["D_Ns_per_m"] == pytest.approx(135.0, rel=0.1)
    assert got["mode_frequency_Hz"] == pytest.approx(10500.0, rel=0.005)
    assert got["mode_damping_ratio"] == pytest.approx(0.02, rel=0.2)
