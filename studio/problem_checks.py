"""Checks of a parsed problem that need the whole file, or the rest of the studio.

:func:`studio.problem.parse_problem` checks each key's type and sign as it reads it; this module
then checks what only the assembled problem can say, before any work is done:

- resources (:mod:`studio.limits`): samples of the horizon and of the identification record,
  the delay line, sub-steps, scenarios, the flow's iteration and particle counts;
- the reference: its options are numbers of the right type, its frequencies are below the
  Nyquist frequency of the control period, and sampled on the whole horizon it moves (is not
  constant) and stays inside the sensor's range (a loop cannot follow what it cannot measure);
- magnitudes: voltages within :data:`~studio.limits.MAX_VOLTAGE_V`, lengths within
  :data:`~studio.limits.MAX_LENGTH_M`, sensor noise below the sensor's span;
- ``[identification]``: a known excitation whose options evaluate (without a record);
- ``[flow]``: every setting, as :class:`studio.flow.options.FlowOptions` will read it.

Every refusal is a one-line :class:`studio.errors.ProblemError` naming the file, the key and
the limit.
"""

from __future__ import annotations

import numpy as np

from studio import limits
from studio.errors import ProblemError, StudioError

__all__ = ["check_problem"]

#: excitations of ``[identification]`` (the signals :mod:`studio.identify.synthetic` shapes)
EXCITATIONS = ("multisine", "sine", "triangle", "chirp", "staircase")


def _number(value, where: str, **rules):
    """:func:`studio.limits.number`, refusing with a :class:`ProblemError`."""
    return limits.number(value, where, error=ProblemError, **rules)


def _err(problem, key: str, msg: str) -> ProblemError:
    return ProblemError(msg, where=f"{problem.path}: {key}")


def _rewhere(problem, key: str, exc: StudioError) -> ProblemError:
    """A studio error raised without a file, re-raised naming the problem file and key."""
    return _err(problem, key, exc.message if exc.where is None else f"{exc.where}: {exc.message}")


def check_problem(problem) -> None:
    """Refuse a problem no stage of the studio can run meaningfully (see the module docstring).

    Parameters
    ----------
    problem : studio.problem.Problem
        As parsed by :func:`studio.problem.parse_problem`.

    Raises
    ------
    ProblemError
        One line naming the file, the key and the limit or the fix.
    """
    _check_horizon(problem)
    _check_reference(problem)
    _check_chain(problem)
    _check_variation(problem)
    _check_simulation(problem)
    _check_identification(problem)
    _check_flow(problem)


def _samples(duration_s: float, Ts_s: float) -> float:
    return duration_s / Ts_s + 1.0


def _check_horizon(problem) -> None:
    n = _samples(problem.reference.duration_s, problem.Ts_s)
    if n > limits.MAX_SAMPLES:
        raise _err(problem, "reference.duration_s",
                   f"{problem.reference.duration_s:g} s at control.period_s = {problem.Ts_s:g} s "
                   f"is {n:.3g} samples, above the studio's limit MAX_SAMPLES = "
                   f"{limits.MAX_SAMPLES}; shorten the horizon or lengthen the period")
    delay = problem.sensor.delay_samples
    if delay > limits.MAX_DELAY_SAMPLES:
        raise _err(problem, "sensor.delay_samples",
                   f"must be <= {limits.MAX_DELAY_SAMPLES} (the studio's limit "
                   f"MAX_DELAY_SAMPLES), got {delay}")
    if delay >= n / 10:
        raise _err(problem, "sensor.delay_samples",
                   f"a delay of {delay} samples is more than a tenth of the horizon "
                   f"({int(n)} samples); shorten the delay or lengthen the reference")


def _check_reference(problem) -> None:
    ref = problem.reference
    nyquist_Hz = 0.5 / problem.Ts_s
    for key, val in ref.options.items():  # types were checked by parse_problem
        where = f"reference.{key}"
        if isinstance(val, list) or key == "seed":
            continue
        if key.endswith("_Hz") and not abs(val) < nyquist_Hz:
            raise _err(problem, where, f"{val:g} Hz is not below the Nyquist frequency "
                       f"{nyquist_Hz:g} Hz of control.period_s = {problem.Ts_s:g} s; the sampled "
                       "reference would alias")
        if key.endswith("_s") and val > 0 and val < problem.Ts_s:
            raise _err(problem, where, f"{val:g} s is shorter than control.period_s = "
                       f"{problem.Ts_s:g} s; the controller could not see it")
    try:
        r = problem.reference_m()
    except StudioError as exc:
        raise _rewhere(problem, "reference", exc) from None
    if not np.all(np.isfinite(r)):
        raise _err(problem, "reference", "the reference is not finite on the horizon; check "
                   "its options")
    if float(np.ptp(r)) == 0.0:
        raise _err(problem, "reference", f"the reference is constant ({float(r[0]):g} m) over "
                   "the horizon: there is nothing to track; check its options")
    lo, hi = float(np.min(r)), float(np.max(r))
    if max(abs(lo), abs(hi)) > limits.MAX_LENGTH_M:
        raise _err(problem, "reference", f"the reference reaches {max(abs(lo), abs(hi)):g} m, "
                   f"above the studio's limit MAX_LENGTH_M = {limits.MAX_LENGTH_M:g} m")
    s = problem.sensor
    if not s.ideal and (lo < s.range_min_m or hi > s.range_max_m):
        raise _err(problem, "reference", f"the reference spans [{lo:g}, {hi:g}] m, outside the "
                   f"sensor's range [{s.range_min_m:g}, {s.range_max_m:g}] m; the loop cannot "
                   "follow what it cannot measure: shrink the reference or widen the range")


def _check_chain(problem) -> None:
    a, s = problem.actuator, problem.sensor
    for key in ("dac_min_V", "dac_max_V", "u_min_V", "u_max_V"):
        v = getattr(a, key)
        if abs(v) > limits.MAX_VOLTAGE_V:
            raise _err(problem, f"actuator.{key}", f"|{v:g}| V is above the studio's limit "
                       f"MAX_VOLTAGE_V = {limits.MAX_VOLTAGE_V:g} V")
    if a.amplifier_gain * max(abs(a.dac_min_V), abs(a.dac_max_V)) > limits.MAX_VOLTAGE_V:
        raise _err(problem, "actuator.amplifier_gain", f"gain {a.amplifier_gain:g} times the DAC "
                   f"range is above the studio's limit MAX_VOLTAGE_V = {limits.MAX_VOLTAGE_V:g} V")
    for key in ("range_min_m", "range_max_m", "noise_rms_m"):
        v = getattr(s, key)
        if abs(v) > limits.MAX_LENGTH_M:
            raise _err(problem, f"sensor.{key}", f"|{v:g}| m is above the studio's limit "
                       f"MAX_LENGTH_M = {limits.MAX_LENGTH_M:g} m")
    span = s.range_max_m - s.range_min_m
    if s.noise_rms_m >= span:
        raise _err(problem, "sensor.noise_rms_m", f"{s.noise_rms_m:g} m RMS is not below the "
                   f"sensor's span {span:g} m: the measurement would carry no information")


def _scenario_count(problem) -> float:
    v = problem.variation
    n = len(v.parameters)
    if v.design == "corners":
        return 2.0 ** n + 1
    if v.design == "grid":
        return float(v.grid_points) ** n
    return v.n_samples + 1.0


def _check_variation(problem) -> None:
    v = problem.variation
    for key in ("grid_points", "n_samples"):
        if getattr(v, key) > limits.MAX_SCENARIOS:
            raise _err(problem, f"variation.{key}", f"must be <= {limits.MAX_SCENARIOS} (the "
                       f"studio's limit MAX_SCENARIOS), got {getattr(v, key)}")
    count = _scenario_count(problem)
    if count > limits.MAX_SCENARIOS:
        key = {"corners": "parameters", "grid": "grid_points", "montecarlo": "n_samples"}
        raise _err(problem, f"variation.{key[problem.variation.design]}",
                   f"the {problem.variation.design} design has {count:.3g} scenarios, above the "
                   f"studio's limit MAX_SCENARIOS = {limits.MAX_SCENARIOS}; use fewer parameters, "
                   "grid points or samples")


def _check_simulation(problem) -> None:
    sim = problem.simulation
    if sim.substeps > limits.MAX_SUBSTEPS:
        raise _err(problem, "simulation.substeps", f"must be <= {limits.MAX_SUBSTEPS} (the "
                   f"studio's limit MAX_SUBSTEPS), got {sim.substeps}; 0 chooses automatically")
    if sim.tolerance_m < limits.MIN_TOLERANCE_M:
        raise _err(problem, "simulation.tolerance_m", f"must be >= {limits.MIN_TOLERANCE_M:g} m "
                   f"(the studio's limit MIN_TOLERANCE_M), got {sim.tolerance_m:g}")


def _check_identification(problem) -> None:
    ident = problem.identification
    if not ident.duration_s > 0:
        raise _err(problem, "identification.duration_s", f"must be > 0 s, got {ident.duration_s!r}")
    n = _samples(ident.duration_s, problem.Ts_s)
    if n > limits.MAX_SAMPLES:
        raise _err(problem, "identification.duration_s",
                   f"{ident.duration_s:g} s at control.period_s = {problem.Ts_s:g} s is {n:.3g} "
                   f"samples, above the studio's limit MAX_SAMPLES = {limits.MAX_SAMPLES}")
    if n < 10:
        raise _err(problem, "identification.duration_s", "the record must hold at least ten "
                   f"control periods ({10 * problem.Ts_s:g} s)")
    if ident.excitation not in EXCITATIONS:
        raise _err(problem, "identification.excitation",
                   f"unknown excitation {ident.excitation!r}; choose from {list(EXCITATIONS)}")
    for key, val in ident.options.items():
        where = f"{problem.path}: identification.{key}"
        if key in ("n_tones", "seed"):
            _number(val, where, integer=True, positive=key == "n_tones",
                          nonnegative=True, at_most=limits.MAX_TONES if key == "n_tones" else None,
                          limit_name="MAX_TONES")
        elif limits.is_number(val):
            _number(val, where)
    if ident.record:
        return  # a measured record: the excitation is not used (the flow checks the file)
    import dataclasses
    import inspect

    from studio.identify.synthetic import OWN_KEYS, excitation
    from studio.signals import SIGNALS

    # options of another study (the Bouc-Wen benchmark's fitter settings) share the table
    known = set(inspect.signature(SIGNALS[ident.excitation]).parameters) | set(OWN_KEYS)
    probe = dataclasses.replace(problem, identification=dataclasses.replace(
        ident, options={k: v for k, v in ident.options.items() if k in known}))
    try:  # a few instants spanning the record: the excitation's defaults follow its duration
        excitation(probe, np.linspace(0.0, ident.duration_s, 11), problem.seed)
    except StudioError as exc:
        raise _rewhere(problem, "identification", exc) from None


def _check_flow(problem) -> None:
    from studio.flow.options import FlowOptions

    try:
        FlowOptions.from_problem(problem)
    except ProblemError:
        raise
    except StudioError as exc:
        raise _rewhere(problem, "flow", exc) from None
