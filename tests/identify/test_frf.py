"""The frequency response of a record at its lines (studio/identify/frf.py) against independent
references: python-control transfer functions, their FOH/ZOH discretisations, scipy's lsim."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import control
import numpy as np
import pytest
import scipy.signal

from studio.errors import DataError, StudioError
from studio.identify.data import Record
from studio.identify.frf import FRF, find_lines, frf_at_lines, locate_mode, model_frf
from studio.models.creep import Creep
from studio.models.mode import StructuralMode
from studio.models.plant import LinearParams, Plant
from studio.models.stage import StageSpec
from studio.signals import multisine, multisine_frequencies_Hz

ROOT = Path(__file__).resolve().parents[2]
LIN = LinearParams(0.1828, 2.5973e3, 2.6065e4, 0.0468)  # the thesis stage
TS = 1e-4
F_MODE, ZETA = 700.0, 0.03
LINES = dict(f_min_Hz=10.0, f_max_Hz=2000.0, n_tones=200)  # 10 Hz apart: a 0.1 s period
NOISE_M = 1e-9


def _mode_tf(f_Hz=F_MODE, zeta=ZETA):
    w = 2 * math.pi * f_Hz
    s = control.tf("s")
    return w ** 2 / (s ** 2 + 2 * zeta * w * s + w ** 2)


def _eval(G, f_Hz, Ts_s=None):
    if Ts_s is None:
        return np.array([complex(G(2j * np.pi * f)) for f in f_Hz])
    return np.array([complex(G(np.exp(2j * np.pi * f * Ts_s))) for f in f_Hz])


def _lsim_record(G, n=20001, noise_m=NOISE_M, seed=1, offset_V=30.0):
    """``G`` driven by an offset multisine, simulated by scipy with the voltage linear between
    samples (``interp=True``: exactly the FOH discretisation), noise added.  The offset's
    response is the static one (the record starts at its rest)."""
    t = np.arange(n) * TS
    ms = multisine(t, 5.0, seed=7, **LINES)
    num, den = control.tfdata(G)
    _, x, _ = scipy.signal.lsim((np.ravel(num[0][0]), np.ravel(den[0][0])), ms, t, interp=True)
    x = x + offset_V * float(np.real(G.dcgain()))
    x = x + noise_m * np.random.default_rng(seed).standard_normal(n)
    return Record(t_s=t, u=offset_V + ms, x_m=x)


# -- the model's response ---------------------------------------------------------------------

def test_model_frf_is_the_actuator_plus_creep_times_the_mode():
    creep = Creep([0.01, 0.02], [0.02, 0.3])
    stage = StageSpec(LIN, "none", {}, creep.params, StructuralMode(F_MODE, ZETA).params)
    s = control.tf("s")
    T, K = LIN.T_N_per_V, LIN.K_N_per_m
    G = LIN.transfer_function()
    for g, tau in zip(creep.gains, creep.time_constants_s):
        G = G + g * T / K / (tau * s + 1)
    G = G * _mode_tf()
    f = np.geomspace(0.1, 4900.0, 80)
    np.testing.assert_allclose(model_frf(stage, f), _eval(G, f), rtol=1e-10)
    for hold in ("foh", "zoh"):
        ref = _eval(control.c2d(control.ss(G), TS, hold), f, TS)
        np.testing.assert_allclose(model_frf(stage, f, TS, hold), ref, rtol=1e-8)
    # the same model as a Plant and as a dict of parameters; without its mode
    plant = Plant(LIN, creep=creep, mode=StructuralMode(F_MODE, ZETA))
    np.testing.assert_allclose(model_frf(plant, f), model_frf(stage.params(), f), rtol=1e-14)
    np.testing.assert_allclose(model_frf(stage, f, keep_mode=False),
                               _eval(G / _mode_tf(), f), rtol=1e-9)


def test_model_frf_leaves_the_hysteresis_out_and_refuses_other_models():
    spec = StageSpec(LIN, "dahl2", {"a1_per_m": 121.9874, "a2_per_m2": 1.1773e6,
                                    "b1_N_per_m": 1.8485e6, "b0_N": 0.0})
    f = [1.0, 100.0]
    np.testing.assert_allclose(model_frf(spec, f), _eval(LIN.transfer_function(), f),
                               rtol=1e-12)
    with pytest.raises(StudioError, match="plant parameters lack"):
        model_frf({"M_kg": 1.0}, f)
    with pytest.raises(StudioError, match="hold"):
        model_frf(spec, f, TS, "cubic")


# -- the lines and the estimate ---------------------------------------------------------------

def test_find_lines_recovers_the_multisines_tones():
    t = np.arange(20001) * TS
    u = 30.0 + multisine(t, 5.0, seed=2, **LINES)
    found = find_lines(u, TS)
    np.testing.assert_allclose(found, multisine_frequencies_Hz(**LINES), rtol=0, atol=1e-9)
    # tones that share no period are found where they are (a fortieth of a 0.5 Hz bin)
    f = np.array([13.1, 47.77, 333.3])
    u = sum(np.sin(2 * np.pi * fi * t + i) for i, fi in enumerate(f))
    np.testing.assert_allclose(find_lines(u, TS), f, rtol=0, atol=0.5 / 40)


def test_frf_matches_the_sampled_transfer_function_within_its_standard_deviation():
    G = LIN.transfer_function() * _mode_tf()
    rec = _lsim_record(G)
    frf = frf_at_lines(rec)
    assert isinstance(frf, FRF) and frf.period_s == pytest.approx(0.1, rel=1e-12)
    assert frf.n_periods == 19 and frf.f_Hz.size == 200
    ref = _eval(control.c2d(control.ss(G), TS, "foh"), frf.f_Hz, TS)
    z = np.abs(frf.G_m_per_V - ref) / frf.std_m_per_V
    # The error at a line is complex Gaussian with E|e|^2 = std^2 (the estimate is linear in the
    # noise), so |e| / std is Rayleigh: P(> 4.5) = exp(-20) per line, 4e-7 for 200 lines.  One
    # skipped period leaves a transient of the slow pole (tau 0.1 s) decayed to 1/e: measured
    # below the noise here (0.3 % relative at worst, where the noise is 30 %).
    assert np.max(z) < 4.5
    # ... and the standard deviation is the error's size: the mean of 200 |e|^2 / std^2 is
    # 1 +- 0.07 (one standard deviation)
    assert 0.7 < np.mean(z ** 2) < 1.3
    # near the mode, where the response is large, the estimate is within 2 %
    near = np.abs(frf.f_Hz - F_MODE) <= 100.0
    assert np.max(np.abs(frf.G_m_per_V[near] / ref[near] - 1)) < 0.02
    # the lines given (as the excitation's settings say) give the same estimate
    given = frf_at_lines(rec, multisine_frequencies_Hz(**LINES))
    np.testing.assert_allclose(given.G_m_per_V, frf.G_m_per_V, rtol=1e-9)
    assert json.dumps(frf.to_dict())


def test_frf_of_a_noise_free_record_is_the_foh_discretisation():
    """Without noise what is left is the transient, exp(-t / 0.1 s) after the skipped periods:
    ten periods (1 s) bring it to 5e-5 of its start (measured: 4.3e-7 relative)."""
    G = LIN.transfer_function() * _mode_tf()
    rec = _lsim_record(G, noise_m=0.0)
    frf = frf_at_lines(rec, periods_skip=10)
    ref = _eval(control.c2d(control.ss(G), TS, "foh"), frf.f_Hz, TS)
    np.testing.assert_allclose(frf.G_m_per_V, ref, rtol=2e-6)
    np.testing.assert_allclose(model_frf(StageSpec(LIN, mode_params=StructuralMode(
        F_MODE, ZETA).params), frf.f_Hz, TS, "foh"), ref, rtol=1e-8)


def test_bad_records_are_one_line_errors():
    G = LIN.transfer_function()
    rec = _lsim_record(G, n=3001)
    x = np.array(rec.x_m)
    x[100] = np.nan
    with pytest.raises(DataError, match="column x_m is not finite at sample 100") as exc:
        frf_at_lines(Record(t_s=rec.t_s, u=rec.u, x_m=x))
    assert "\n" not in str(exc.value)
    with pytest.raises(DataError, match="one period of the excitation"):
        frf_at_lines(rec, periods_skip=30)  # 0.3 s: 3 periods skipped of 0.1 s
    t = rec.t_s
    with pytest.raises(DataError, match="no excitation lines"):
        frf_at_lines(Record(t_s=t, u=np.full(t.size, 3.0), x_m=rec.x_m))
    with pytest.raises(StudioError, match="Nyquist"):
        frf_at_lines(rec, [10.0, 6000.0])
    with pytest.raises(StudioError, match="periods_skip"):
        frf_at_lines(rec, periods_skip=-1)
    with pytest.raises(DataError, match="at least 16"):
        frf_at_lines(Record(t_s=t[:10], u=rec.u[:10], x_m=rec.x_m[:10]))


# -- the mode ---------------------------------------------------------------------------------

def _problem(mode):
    from studio.problem import parse_problem

    d = tomllib.loads((ROOT / "problems" / "thesis.toml").read_text())
    d["hysteresis"] = {"model": "none"}
    if mode is not None:
        d["mode"] = mode
    return parse_problem(d, "t.toml")


def _studio_record(mode, seed=5):
    """The studio's own simulation of the design model (voltage linear between samples), 1 s,
    1 nm noise."""
    from studio.identify.synthetic import synthetic_record

    return synthetic_record(_problem(mode), 1.0, seed=seed, chain="model", noise_rms_m=NOISE_M,
                            options={"u_offset_V": 0.0, "amplitude_rms": 5.0, **LINES}).record


@pytest.mark.parametrize("f_Hz, zeta", [(700.0, 0.03), (1234.0, 0.08), (333.0, 0.15)])
def test_locate_mode_finds_the_mode_the_model_lacks(f_Hz, zeta):
    rec = _studio_record({"frequency_Hz": f_Hz, "damping_ratio": zeta})
    frf = frf_at_lines(rec, periods_skip=2)
    actuator = _problem(None).design_stage()
    found = locate_mode(frf, actuator)
    assert found["mode_frequency_Hz"] == pytest.approx(f_Hz, rel=0.02)
    assert found["mode_damping_ratio"] == pytest.approx(zeta, rel=0.3)
    # a model off in gain by 10 % and in damping by 20 % does not hide it
    off = actuator.with_params({"T_N_per_V": 1.1 * LIN.T_N_per_V,
                                "D_Ns_per_m": 0.8 * LIN.D_Ns_per_m})
    again = locate_mode(frf, off)
    assert again["mode_frequency_Hz"] == pytest.approx(f_Hz, rel=0.02)
    assert again["mode_damping_ratio"] == pytest.approx(zeta, rel=0.3)
    # the model's own mode is left out of the ratio
    with_mode = StageSpec(LIN, mode_params={"mode_frequency_Hz": 2 * f_Hz,
                                            "mode_damping_ratio": 0.01})
    assert locate_mode(frf, with_mode) == found


def test_locate_mode_of_a_record_without_a_mode_is_none():
    frf = frf_at_lines(_studio_record(None), periods_skip=2)
    actuator = _problem(None).design_stage()
    assert locate_mode(frf, actuator) is None
    for wrong in ({"T_N_per_V": 1.1 * LIN.T_N_per_V}, {"D_Ns_per_m": 0.8 * LIN.D_Ns_per_m},
                  {"K_N_per_m": 1.3 * LIN.K_N_per_m, "M_kg": 2 * LIN.M_kg}):
        assert locate_mode(frf, actuator.with_params(wrong)) is None
