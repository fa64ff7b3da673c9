"""A design model with a structural mode (``[mode]``, studio/models/stage.py and the problem):
parsing, inheritance by the truth, and its frequency response against python-control."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import casadi as ca
import control
import numpy as np
import pytest

from studio.errors import ProblemError
from studio.models.stage import parse_stage
from studio.problem import parse_problem

ROOT = Path(__file__).resolve().parents[2]
THESIS = ROOT / "problems" / "thesis.toml"
PLANT = {"mass_kg": 0.1828, "damping_Ns_per_m": 2.5973e3, "stiffness_N_per_m": 2.6065e4,
         "gain_N_per_V": 0.0468}
MODE = {"frequency_Hz": 700.0, "damping_ratio": 0.03}
TS = 1e-4


@pytest.fixture(scope="module")
def thesis_data():
    return tomllib.loads(THESIS.read_text())


def _with(data, **sections):
    d = copy.deepcopy(data)
    d.update(sections)
    return d


def _mode_tf(frequency_Hz, damping_ratio):
    w = 2 * math.pi * frequency_Hz
    s = control.tf("s")
    return w ** 2 / (s ** 2 + 2 * damping_ratio * w * s + w ** 2)


def test_parse_stage_reads_a_mode_table():
    spec = parse_stage(PLANT, None, None, "t.toml", mode=MODE)
    assert spec.mode_params == {"mode_frequency_Hz": 700.0, "mode_damping_ratio": 0.03}
    plant = spec.plant()
    assert plant.mode.frequency_Hz == 700.0 and plant.mode.damping_ratio == 0.03
    assert plant.param_names[-2:] == ["mode_frequency_Hz", "mode_damping_ratio"]
    assert parse_stage(PLANT, None, None, "t.toml").mode_params == {}


@pytest.mark.parametrize("mode, key", [
    ({"frequency_Hz": 0.0, "damping_ratio": 0.1}, "mode.frequency_Hz"),
    ({"frequency_Hz": -5.0, "damping_ratio": 0.1}, "mode.frequency_Hz"),
    ({"frequency_Hz": "700", "damping_ratio": 0.1}, "mode.frequency_Hz"),
    ({"frequency_Hz": float("nan"), "damping_ratio": 0.1}, "mode.frequency_Hz"),
    ({"damping_ratio": 0.1}, "mode.frequency_Hz"),
    ({"frequency_Hz": 700.0}, "mode.damping_ratio"),
    ({"frequency_Hz": 700.0, "damping_ratio": 0.0}, "mode.damping_ratio"),
    ({"frequency_Hz": 700.0, "damping_ratio": 0.1, "q": 3.0}, "mode.q"),
    (3.0, "mode"),
])
def test_a_bad_mode_table_is_a_one_line_error_naming_the_key(thesis_data, mode, key):
    with pytest.raises(ProblemError) as exc:
        parse_problem(_with(thesis_data, mode=mode), "t.toml")
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"t.toml: {key}:"), msg
    assert "truth" not in msg


def test_the_design_mode_reaches_the_plant_the_truth_and_the_identified_design(thesis_data):
    p = parse_problem(_with(thesis_data, mode=MODE), "t.toml")
    assert p.mode_params == {"mode_frequency_Hz": 700.0, "mode_damping_ratio": 0.03}
    assert p.plant().mode.frequency_Hz == 700.0
    assert p.plant_params()["mode_damping_ratio"] == 0.03
    assert p.truth is None and not p.has_truth and p.truth_plant().mode.frequency_Hz == 700.0
    assert p.to_dict()["mode_params"] == p.mode_params
    assert "mode_params" not in parse_problem(thesis_data, "t.toml").to_dict()
    # the truth without a mode key has the design's; with one, its own
    q = parse_problem(_with(thesis_data, mode=MODE, truth={"gain_N_per_V": 0.05}), "t.toml")
    assert q.truth_stage().mode_params == q.mode_params and q.has_truth
    r = parse_problem(_with(thesis_data, mode=MODE,
                            truth={"mode": {"frequency_Hz": 900.0, "damping_ratio": 0.02}}),
                      "t.toml")
    assert r.truth_plant().mode.frequency_Hz == 900.0 and r.plant().mode.frequency_Hz == 700.0
    # identify-then-design: the mode's values are replaced, the truth stays
    s = r.with_design({"mode_frequency_Hz": 750.0})
    assert s.plant().mode.frequency_Hz == 750.0 and s.plant().mode.damping_ratio == 0.03
    assert s.truth_stage() == r.truth_stage()
    # the mode's parameters may be fitted and varied
    t = parse_problem(_with(thesis_data, mode=MODE, identification={
        "fit": ["gain_N_per_V", "mode_frequency_Hz", "mode_damping_ratio"]},
        variation={"parameters": ["mode_frequency_Hz"], "relative": 0.05}), "t.toml")
    assert sorted({round(sc.get("mode_frequency_Hz", 700.0)) for sc in t.scenarios()}) \
        == [665, 700, 735]


def test_identification_keeps_the_design_mode_with_another_hysteresis_model(thesis_data):
    from studio.identify.parameters import default_substeps, make_plant

    p = parse_problem(_with(thesis_data, mode=MODE), "t.toml")
    plant = make_plant(p, "dahl1")
    assert plant.hysteresis.name == "dahl1" and plant.mode.frequency_Hz == 700.0
    # the sub-steps resolve the mode: h w <= 0.1 (see MODE_H_OMEGA)
    assert default_substeps(plant, TS) * 0.1 >= 2 * math.pi * 700.0 * TS


def _step_frf(plant, f_Hz, substeps):
    """The frequency response of the identification's step (voltage linear between samples)
    of a linear plant: ``C (zI - A)^-1 (B0 + B1 z)`` from the step's Jacobians."""
    step = plant.functions(TS, substeps)["step"]
    z, u0, u1 = ca.SX.sym("z", plant.n_state), ca.SX.sym("u0"), ca.SX.sym("u1")
    zn = step(z, u0, u1, plant.param_vector())
    A = np.array(ca.evalf(ca.jacobian(zn, z)))
    B0 = np.array(ca.evalf(ca.jacobian(zn, u0))).ravel()
    B1 = np.array(ca.evalf(ca.jacobian(zn, u1))).ravel()
    C = plant.position_row
    zs = np.exp(2j * np.pi * np.asarray(f_Hz) * TS)
    return np.array([C @ np.linalg.solve(zk * np.eye(C.size) - A, B0 + B1 * zk) for zk in zs])


def _foh_reference(G, f_Hz):
    d = control.c2d(control.ss(G), TS, "foh")
    return np.array([complex(d(np.exp(2j * np.pi * f * TS))) for f in f_Hz])


def test_a_design_model_with_a_mode_responds_as_the_actuator_times_the_mode(thesis_data):
    """Hysteresis "none": the design plant is linear; its sampled response (the step the
    identification and the synthetic records use) against the FOH discretisation of
    T / (M s^2 + D s + K) times w^2 / (s^2 + 2 zeta w s + w^2) by python-control."""
    p = parse_problem(_with(thesis_data, hysteresis={"model": "none"}, mode=MODE), "t.toml")
    plant = p.plant()
    G_act = p.design_stage().linear.transfer_function()
    f = np.linspace(10.0, 2000.0, 60)
    ref = _foh_reference(G_act * _mode_tf(**MODE), f)
    # the mode is driven by the actuator's position taken linear over a sub-step: second order
    # in the sub-step (measured up to 2 kHz: 8.2e-3 relative at 4 sub-steps, 5.2e-4 at 16)
    errs = [np.max(np.abs(_step_frf(plant, f, n) / ref - 1)) for n in (4, 16)]
    assert errs[1] < 1e-3
    assert 12 < errs[0] / errs[1] < 20  # 16 for second order
    # without the mode: the actuator alone, exactly (the linear part is integrated exactly)
    q = parse_problem(_with(thesis_data, hysteresis={"model": "none"}), "t.toml")
    np.testing.assert_allclose(_step_frf(q.plant(), f, 1), _foh_reference(G_act, f),
                               rtol=1e-9)
    # at the mode's frequency the ratio of the two is the mode's -j / (2 zeta)
    ratio = _step_frf(plant, [700.0], 16)[0] / _step_frf(q.plant(), [700.0], 1)[0]
    assert ratio == pytest.approx(-1j / (2 * 0.03), rel=2e-3)


def test_output_error_fits_the_mode_frequency_and_damping(thesis_data):
    """A synthetic record of a linear design model with a mode (the identification's own
    simulation, 1 nm noise): least squares started 8 % and 40 % off recovers both."""
    from studio.identify.lsq import LeastSquares
    from studio.identify.synthetic import synthetic_record

    p = parse_problem(_with(thesis_data, hysteresis={"model": "none"}, mode=MODE), "t.toml")
    rec = synthetic_record(p, 0.4, seed=3, chain="model", noise_rms_m=1e-9, options={
        "u_offset_V": 0.0, "amplitude_rms": 5.0, "f_min_Hz": 10.0, "f_max_Hz": 2000.0,
        "n_tones": 200}).record
    start = {"mode_frequency_Hz": 1.08 * 700.0, "mode_damping_ratio": 1.4 * 0.03}
    r = LeastSquares(start=start, max_iter=30).fit(
        p, rec, fit=["mode_frequency_Hz", "mode_damping_ratio"])
    assert r.params["mode_frequency_Hz"] == pytest.approx(700.0, rel=1e-3)
    assert r.params["mode_damping_ratio"] == pytest.approx(0.03, rel=2e-2)
    assert r.fit_rms_m < 1.2e-9
