"""Hostile problem files: wrong types, resource bombs, meaningless studies, refused up front.

Every case starts from problems/tiny.toml and changes one thing.  A refusal must be a one-line
:class:`ProblemError` naming the file and the key (and, for a resource, the limit); the property
test throws random values at every key and checks that parsing either refuses in one line or
gives a problem that is safe to run (a finite, moving reference inside the sensor's range, a
bounded horizon and scenario set).
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from studio import limits
from studio.cli import main
from studio.errors import ProblemError, StudioError
from studio.problem import load_problem, parse_problem

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "problems" / "tiny.toml"


@pytest.fixture(scope="module")
def tiny() -> dict:
    return tomllib.loads(TINY.read_text())


def _with(data: dict, key: str, value, delete: bool = False) -> dict:
    d = copy.deepcopy(data)
    *parents, last = key.split(".")
    cur = d
    for p in parents:
        if not isinstance(cur.get(p), dict):
            cur[p] = {}
        cur = cur[p]
    if delete:
        cur.pop(last, None)
    else:
        cur[last] = value
    return d


def _refused(data: dict, *fragments: str) -> str:
    with pytest.raises(ProblemError) as err:
        parse_problem(data, "hostile.toml")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("hostile.toml: ")
    for f in fragments:
        assert f in msg, msg
    return msg


# -- the cases -------------------------------------------------------------------------

@pytest.mark.parametrize("key, value, fragments", [
    # resource bombs: refused before any allocation, with the limit named
    ("reference.duration_s", 1e6, ["reference.duration_s", "MAX_SAMPLES"]),
    ("control.period_s", 1e-12, ["reference.duration_s", "MAX_SAMPLES"]),
    ("sensor.delay_samples", 10 ** 9, ["sensor.delay_samples", "MAX_DELAY_SAMPLES"]),
    ("simulation.substeps", 10 ** 8, ["simulation.substeps", "MAX_SUBSTEPS"]),
    ("identification.n_tones", 10 ** 7, ["identification.n_tones", "MAX_TONES"]),
    ("identification.duration_s", 1e6, ["identification.duration_s", "MAX_SAMPLES"]),
    ("variation.grid_points", 10 ** 5, ["variation.grid_points", "MAX_SCENARIOS"]),
    ("variation.n_samples", 10 ** 9, ["variation.n_samples", "MAX_SCENARIOS"]),
    ("flow.pso_particles", 10 ** 9, ["flow", "pso_particles"]),
    ("flow.tune_max_iter", -3, ["flow", "tune_max_iter"]),
    # wrong types: no bool or string for a number
    ("reference.amplitude_m", True, ["reference.amplitude_m", "number"]),
    ("reference.amplitude_m", "30e-6", ["reference.amplitude_m", "number"]),
    ("reference.frequency_Hz", True, ["reference.frequency_Hz", "number"]),
    ("plant.mass_kg", "0.1", ["plant.mass_kg"]),
    ("hysteresis.a1_per_m", "x", ["hysteresis.a1_per_m"]),
    ("sensor.adc_bits", True, ["sensor.adc_bits"]),
    ("description", 5, ["description", "string"]),
    ("flow.pso_max_iter", "15", ["flow.pso_max_iter"]),
    # sections that are not tables
    ("hysteresis", 5, ["hysteresis", "table"]),
    ("plant", 5, ["plant", "table"]),
    ("sensor", 5, ["sensor", "table"]),
    ("actuator", 5, ["actuator", "table"]),
    ("simulation", 5, ["simulation", "table"]),
    ("identification", 5, ["identification", "table"]),
    ("variation", 5, ["variation", "table"]),
    ("flow", 5, ["flow", "table"]),
    # meaningless studies
    ("reference.frequency_Hz", 1e9, ["reference.frequency_Hz", "Nyquist"]),
    ("reference.amplitude_m", 1e30, ["reference", "MAX_LENGTH_M"]),
    ("reference.amplitude_m", 1e-3, ["reference", "sensor's range"]),
    ("reference.amplitude_m", 0.0, ["reference", "constant"]),
    ("sensor.noise_rms_m", 1e10, ["sensor.noise_rms_m"]),
    ("actuator.u_max_V", 1e300, ["actuator.u_max_V", "MAX_VOLTAGE_V"]),
    ("simulation.tolerance_m", 1e-300, ["simulation.tolerance_m", "MIN_TOLERANCE_M"]),
    ("identification.excitation", "zzz", ["identification.excitation", "multisine"]),
    ("flow.zzz", 1, ["flow.zzz", "unknown key"]),
    ("plant.mass_kg", float("nan"), ["plant.mass_kg"]),
    ("plant.mass_kg", float("inf"), ["plant.mass_kg"]),
    ("seed", -1, ["seed"]),
])
def test_hostile_values_are_refused_in_one_line(tiny, key, value, fragments):
    _refused(_with(tiny, key, value), *fragments)


def test_a_staircase_of_vanishing_steps_is_refused(tiny):
    d = _with(tiny, "reference", {"signal": "staircase", "duration_s": 0.5,
                                  "levels_m": [0.0, 1e-5, 2e-5], "step_duration_s": 1e-300})
    _refused(d, "reference.step_duration_s", "control.period_s")


def test_every_shipped_problem_still_loads():
    for path in sorted((ROOT / "problems").glob("*.toml")):
        assert load_problem(path).name


def test_binary_and_latin1_files_are_one_line_errors(tmp_path, capsys):
    for name, raw in (("bin.toml", bytes(range(256)) * 3),
                      ("latin.toml", 'name = "t\xe9st"\n'.encode("latin-1"))):
        p = tmp_path / name
        p.write_bytes(raw)
        assert main(["simulate", "-p", str(p)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and name in err and "Traceback" not in err


def test_the_command_line_refuses_before_any_work(tiny, tmp_path, capsys):
    """A resource bomb through the CLI: exit 2, one line, no output file, within seconds."""
    import time

    p = tmp_path / "bomb.toml"
    text = TINY.read_text()
    assert "period_s = 5e-4" in text
    p.write_text(text.replace("period_s = 5e-4", "period_s = 1e-12"))
    out = tmp_path / "x.csv"
    start = time.perf_counter()
    assert main(["simulate", "-p", str(p), "--controller", "ff", "--out", str(out)]) == 2
    assert time.perf_counter() - start < 10.0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "MAX_SAMPLES" in err and not out.exists()


# -- property: never a traceback, never a problem that is unsafe to run ------------------------

_VALUES = st.one_of(
    st.booleans(), st.text(max_size=8), st.integers(min_value=-2 ** 63, max_value=2 ** 63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 5e-324, -1.0, 1e-12, 1e9, 2.0 ** 31]),
    st.lists(st.floats(allow_nan=True), max_size=3), st.dictionaries(st.text(max_size=3),
                                                                      st.integers(), max_size=2))


def _keys(data: dict) -> list[str]:
    out = []
    for k, v in data.items():
        out.append(k)
        if isinstance(v, dict):
            out.extend(f"{k}.{kk}" for kk in v)
    return out


def _assert_safe(problem) -> None:
    """What a problem that passed validation promises to every stage."""
    n = problem.reference.duration_s / problem.Ts_s + 1
    assert n <= limits.MAX_SAMPLES
    r = problem.reference_m()
    assert np.all(np.isfinite(r)) and np.ptp(r) > 0
    s = problem.sensor
    assert s.ideal or (r.min() >= s.range_min_m and r.max() <= s.range_max_m)
    assert len(problem.scenarios()) <= limits.MAX_SCENARIOS
    assert problem.sensor.delay_samples <= limits.MAX_DELAY_SAMPLES
    assert problem.simulation.substeps <= limits.MAX_SUBSTEPS
    for v in problem.plant_params().values():
        assert math.isfinite(v)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_mutations_never_crash_and_never_pass_unsafe(tiny, data):
    d = copy.deepcopy(tiny)
    for _ in range(data.draw(st.integers(1, 3))):
        keys = _keys(d) or ["plant"]
        key = data.draw(st.sampled_from(keys + ["reference.zzz", "plant.zzz", "zzz"]))
        if data.draw(st.booleans()) and key in keys:
            d = _with(d, key, None, delete=True)
        else:
            d = _with(d, key, data.draw(_VALUES))
    try:
        problem = parse_problem(d, "random.toml")
    except StudioError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    _assert_safe(problem)


def _numeric_keys(data: dict) -> list[str]:
    return [f"{k}.{kk}" for k, v in data.items() if isinstance(v, dict)
            for kk, vv in v.items() if isinstance(vv, float) and vv != 0.0]


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_run_of_a_scaled_problem_is_finite_or_refused(tiny, tmp_path, capsys, data):
    """Through the command line: odd but well-typed values (each scaled by 1e-3..1e3) give exit 0
    with finite numbers, or exit 2 with one line; never a traceback or a NaN result."""
    import json

    from tests.test_problem import dump_toml

    d = copy.deepcopy(tiny)
    for key in data.draw(st.lists(st.sampled_from(_numeric_keys(tiny)), min_size=1, max_size=3,
                                  unique=True)):
        *parents, last = key.split(".")
        d[parents[0]][last] *= data.draw(st.sampled_from([1e-3, 0.1, 0.5, 2.0, 10.0, 1e3]))
    p = tmp_path / "scaled.toml"
    p.write_text(dump_toml(d))
    code = main(["simulate", "-p", str(p), "--controller", "ff", "--json"])
    out, err = capsys.readouterr()
    if code == 0:
        summary = json.loads(out)
        for key in ("rms_m", "pp_m", "u_min_V", "u_max_V", "x_min_m", "x_max_m"):
            assert summary[key] is not None and math.isfinite(summary[key]), (key, summary)
    else:
        assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
