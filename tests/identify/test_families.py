"""The model table: every family with and without creep on one record."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.errors import StudioError
from studio.identify.data import Record, load_record
from studio.identify.families import (CREEP_TIME_CONSTANTS_S, fit_family, model_table,
                                      split_windows, stage_problem_dict)
from studio.problem import parse_problem
from studio.simulate import replay

SUBSET = Path(__file__).resolve().parents[1] / "data" / "piezo_150V_1Hz_subset.csv"
STATIC_LINEAR_RMS_M = 1.87e-6  # the data README's static linear fit on t > 4 s


def sine_record(t_end_s=6.0, Ts_s=1e-3, onset_s=1.0):
    """Rest, then a 150 V 1 Hz sine (like the measured record)."""
    t = np.arange(0.0, t_end_s, Ts_s)
    u = np.where(t >= onset_s, 150.0 * np.sin(2 * np.pi * (t - onset_s)), 0.0)
    return t, u


def test_split_windows_start_before_the_onset_and_score_disjoint_parts():
    t, u = sine_record(10.0, 1e-3, onset_s=3.0)
    rec = Record(t_s=t, u=u, x_m=1e-7 * u)
    (a, b), (c, d) = split_windows(rec, train_fraction=0.5, skip_s=1.0, lead_s=0.25)
    first = t[np.flatnonzero(np.abs(u) > 1.5)[0]]
    assert a == pytest.approx(first - 0.25)
    assert b == pytest.approx(a + 0.5 * (t[-1] - a))
    assert c == pytest.approx(b - 1.0) and d == t[-1]  # scored validation starts at b


def test_split_windows_reject_a_record_at_rest():
    t = np.arange(0.0, 2.0, 1e-3)
    with pytest.raises(StudioError, match="never leaves rest"):
        split_windows(Record(t_s=t, u=np.zeros_like(t), x_m=np.zeros_like(t)))


@pytest.mark.slow
def test_creep_of_a_creeping_stage_is_found_and_wins():
    """A first-order Dahl stage with creep at the table's time constants: the creep variant
    fits to the noise, recovers the gains, and beats the same family without creep."""
    t, u = sine_record(6.0, 1e-3, onset_s=0.5)
    gains = [0.01, 0.03, 0.05]
    dummy = Record(t_s=t, u=u, x_m=1.3e-7 * u)
    table = stage_problem_dict(dummy, "dahl1", creep={
        "model": "modes", "gains": gains, "time_constants_s": list(CREEP_TIME_CONSTANTS_S)})
    table["hysteresis"].update(sigma_N_per_m=4e4, fc_N=0.6)
    plant = parse_problem(table).design_stage().plant()
    x = replay(plant, 1e-3, u, plant.param_vector(), 8, "exp")[0]
    noise = 1e-9 * np.random.default_rng(3).standard_normal(t.size)
    rec = Record(t_s=t, u=u, x_m=x + noise)
    out = model_table(rec, (0.25, 3.5), (2.5, 6.0), models=("dahl1",), max_iter=60)
    plain, creep = out["rows"]
    assert creep["creep"] and not plain["creep"]
    assert creep["validation_rms_m"] < 5e-9  # 1 nm noise; the fit simulates at 3 sub-steps
    assert plain["validation_rms_m"] > 5 * creep["validation_rms_m"]
    # The 10 s mode trades with the gain T over a 3 s window; the static gain with creep after
    # a step, T (1 + sum g_i (1 - exp(-t / tau_i))), is what the record determines.
    tau = np.array(CREEP_TIME_CONSTANTS_S)
    t_step = np.linspace(0.1, 3.0, 30)[:, None]
    T0 = table["plant"]["gain_N_per_V"]

    def step_gain(T, g):
        return T * (1 + np.sum(np.asarray(g) * (1 - np.exp(-t_step / tau)), axis=1))

    found = [creep["params"][f"creep_g{i}"] for i in (1, 2, 3)]
    np.testing.assert_allclose(step_gain(creep["params"]["T_N_per_V"], found),
                               step_gain(T0, gains), rtol=0.01)
    np.testing.assert_allclose(found[:2], gains[:2], rtol=0.3)
    assert out["best"] is creep


@pytest.mark.slow
def test_real_subset_both_families_beat_the_static_fit_and_creep_never_hurts_training():
    """Two families (the table of all four on the full record is `studio bench identify`'s;
    each family's fit is tested in its own module)."""
    rec = load_record(SUBSET)
    train, valid = split_windows(rec)
    out = model_table(rec, train, valid, models=("dahl1", "prandtl-ishlinskii"), max_iter=25)
    assert len(out["rows"]) == 4
    by = {(r["model"], r["creep"]): r for r in out["rows"]}
    for (model, creep), row in by.items():
        assert row["validation_rms_m"] < 0.1 * STATIC_LINEAR_RMS_M, (model, creep)
        if creep:  # started from the fit without creep and zero gains
            assert row["fit_rms_m"] <= by[(model, False)]["fit_rms_m"] * (1 + 1e-9), model
    assert out["best"]["validation_rms_m"] == min(r["validation_rms_m"] for r in out["rows"])
    other = out["best_other_family"]
    assert other["model"] != out["best"]["model"]
    assert out["margin"] == pytest.approx(
        other["validation_rms_m"] / out["best"]["validation_rms_m"] - 1.0)


def test_unknown_family_is_a_clear_error():
    t, u = sine_record(3.0)
    rec = Record(t_s=t, u=u, x_m=1e-7 * u)
    with pytest.raises(StudioError, match="unknown model family"):
        fit_family(rec, rec, "maxwell-slip", False)


@pytest.mark.slow
def test_a_candidate_with_the_located_mode_beats_the_one_without():
    """A second-order Dahl stage with a 120 Hz mode under a multisine (2 s, 1 kHz, 1 nm
    noise): the family without a mode, the mode located in the ratio of the record's response
    to that fit's linear part, and the family with the mode from there.  Measured: 7.9 um and
    0.16 um validation RMS after 25 evaluations each (the mode fit still converging)."""
    from studio.identify.data import record_slice
    from studio.identify.frf import frf_at_lines, locate_mode
    from studio.identify.output_error import OutputError
    from studio.signals import multisine, multisine_frequencies_Hz

    Ts = 1e-3
    t = np.arange(0.0, 2.5, Ts)
    lines = dict(f_min_Hz=2.0, f_max_Hz=200.0, n_tones=100)  # 2 Hz apart: a 0.5 s period
    u = 60.0 + multisine(t, 30.0, seed=4, **lines)
    dummy = Record(t_s=t, u=u, x_m=1.3e-7 * u)
    table = stage_problem_dict(dummy, "dahl2", mode={"frequency_Hz": 120.0,
                                                     "damping_ratio": 0.05})
    plant = parse_problem(table).design_stage().plant()
    x = OutputError(plant, dummy, []).simulate(np.zeros(0))
    rec = Record(t_s=t, u=u, x_m=x + 1e-9 * np.random.default_rng(3).standard_normal(t.size))
    train, valid = record_slice(rec, 0.0, 1.5), record_slice(rec, 1.2, 2.5)
    plain = fit_family(train, valid, "dahl2", False, skip_s=0.3, max_iter=25)
    frf = frf_at_lines(train, multisine_frequencies_Hz(**lines), periods_skip=1)
    start = locate_mode(frf, plain.params)
    assert start["mode_frequency_Hz"] == pytest.approx(120.0, rel=0.02)
    with_mode = fit_family(train, valid, "dahl2", False, skip_s=0.3, max_iter=25,
                           mode_start=start)
    assert {"mode_frequency_Hz", "mode_damping_ratio"} <= set(with_mode.fitted)
    assert "mode_frequency_Hz" not in plain.params
    assert with_mode.validation_rms_m * 3 < plain.validation_rms_m
    assert with_mode.params["mode_frequency_Hz"] == pytest.approx(120.0, rel=0.01)
    with pytest.raises(StudioError, match="mode_start lacks"):
        fit_family(train, valid, "dahl2", False, mode_start={"mode_frequency_Hz": 120.0})
