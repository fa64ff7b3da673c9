"""Synthetic measured records: one generator for ``studio datagen``, ``studio run`` and the
identification benchmark.

An excitation voltage (:func:`excitation`) drives the problem's stage, and the record holds what
a data recorder would log (:func:`synthetic_record`).  The same settings give the same record
wherever it is made: ``studio datagen --problem P`` without options writes the training record
``studio run P`` identifies on.

The excitation
--------------
``u(t) = u_offset_V + signal(t)``, the signal one of :mod:`studio.signals` (in volts, whatever its
option names say) with the options of the problem's ``[identification]`` section, completed by
these defaults:

- ``u_offset_V``: half the static voltage of the reference's peak (``0.5 max|r| K / T``), so the
  record spans the stroke the controllers will use without touching the amplifier's limits;
- ``multisine``: ``amplitude_rms = u_offset_V / 3``, tones from ``1 / duration`` to
  ``min(200 Hz, 0.1 / Ts)`` (beyond the thesis stage's 60 Hz corner, well below the Nyquist
  frequency), 20 tones, phases from the record's seed;
- ``sine``, ``triangle``: ``amplitude_m = u_offset_V / 2`` (V), ``frequency_Hz = 1``;
- ``chirp``: ``amplitude_m = u_offset_V / 2`` (V), 0.5 Hz to ``min(200 Hz, 0.1 / Ts)`` over the
  record;
- ``staircase``: levels drawn uniformly within ``u_offset_V +- u_offset_V / 2`` from the record's
  seed, 5 levels per second.

The record
----------
``chain="problem"`` (what ``studio run`` and ``studio datagen`` make): the voltage is commanded
open loop through the problem's I/O chain (DAC, amplifier and its clip, computation delay, zero-
order hold) and the position measured through its sensor chain (seeded noise, range, ADC); the
record holds the voltage applied at the actuator over ``[t_k, t_k + Ts)`` and the measured
position at ``t_k``.  ``chain="model"`` (the identification benchmark): the identification
model's own simulation (:class:`studio.identify.output_error.OutputError`: the voltage linear
between samples) plus white Gaussian noise: a record the model can fit down to the noise, which
is what a benchmark of optimisers needs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from studio.errors import StudioError
from studio.identify.data import Record

__all__ = ["EXCITATIONS", "excitation", "synthetic_record", "SyntheticRecord"]

#: excitations and the option that ``amplitude`` and ``rate`` (datagen's ``--amplitude-V`` and
#: ``--frequency-Hz``) set
EXCITATIONS = {
    "multisine": ("amplitude_rms", "f_max_Hz"),
    "sine": ("amplitude_m", "frequency_Hz"),
    "triangle": ("amplitude_m", "frequency_Hz"),
    "chirp": ("amplitude_m", "f1_Hz"),
    "staircase": ("level_spread_V", "level_rate_Hz"),
}
#: options of an excitation that are not options of its signal
OWN_KEYS = ("u_offset_V", "level_spread_V", "level_rate_Hz")


def excitation(problem, t_s: np.ndarray, seed: int, signal: str | None = None,
               options: dict | None = None) -> tuple[np.ndarray, dict]:
    """The identification voltage (V) at ``t_s`` (see the module docstring).

    Parameters
    ----------
    problem : studio.problem.Problem
        Gives the reference (for the offset), the stage's static gain and the control period.
    t_s : numpy.ndarray
        Sample times, s (from 0).
    seed : int
        Seed of the random parts (multisine phases, staircase levels).
    signal : str, optional
        Excitation (default the problem's ``[identification] excitation``).
    options : dict, optional
        Options overriding the problem's (``u_offset_V`` and the signal's own, SI values).

    Returns
    -------
    (u_V, spec) : numpy.ndarray, dict
        The voltage, and every setting it was made with (``signal``, ``u_offset_V`` and the
        signal's options, defaults filled in).
    """
    from studio.signals import make_signal, staircase

    ident = problem.identification
    signal = signal or ident.excitation
    given = dict(ident.options if signal == ident.excitation else {})
    given.update(options or {})
    kwargs = {k: v for k, v in given.items() if k not in OWN_KEYS}
    peak = float(np.max(np.abs(problem.reference_m())))
    offset = float(given.get("u_offset_V", 0.5 * peak / problem.linear.static_gain_m_per_V))
    scale = abs(offset)  # the default amplitudes follow the offset's size
    duration = float(t_s[-1] - t_s[0]) if t_s.size > 1 else 1.0
    f_top = min(200.0, 0.1 / problem.Ts_s)
    if signal == "multisine":
        kwargs.setdefault("amplitude_rms", scale / 3.0)
        kwargs.setdefault("f_min_Hz", 1.0 / duration)
        kwargs.setdefault("f_max_Hz", f_top)
        kwargs.setdefault("n_tones", 20)
        kwargs["seed"] = seed
    elif signal in ("sine", "triangle"):
        kwargs.setdefault("amplitude_m", scale / 2.0)
        kwargs.setdefault("frequency_Hz", 1.0)
    elif signal == "chirp":
        kwargs.setdefault("amplitude_m", scale / 2.0)
        kwargs.setdefault("f0_Hz", 0.5)
        kwargs.setdefault("f1_Hz", f_top)
        kwargs.setdefault("duration_s", duration)
    elif signal == "staircase":
        spread = float(given.get("level_spread_V", scale / 2.0))
        rate = float(given.get("level_rate_Hz", 5.0))
        if not (math.isfinite(rate) and rate > 0):
            raise StudioError(f"staircase level rate must be > 0 levels/s, got {rate!r}")
        n = int(np.ceil(duration * rate)) + 1
        levels = spread * np.random.default_rng(seed).uniform(-1.0, 1.0, n)
        spec = {"signal": signal, "u_offset_V": offset, "level_spread_V": spread,
                "level_rate_Hz": rate, "seed": seed}
        return offset + staircase(t_s, levels, 1.0 / rate), spec
    u = offset + make_signal(signal, t_s, **kwargs)
    return u, dict(kwargs, signal=signal, u_offset_V=offset)


@dataclass
class SyntheticRecord:
    """A synthetic measured record and how it was made.

    Attributes
    ----------
    record : studio.identify.data.Record
        Time (s), the applied voltage (V), the measured position (m).
    u_cmd_V : numpy.ndarray
        The commanded excitation, V.
    x_true_m : numpy.ndarray
        The true position, m.
    spec : dict
        The excitation's settings (:func:`excitation`).
    seed : int
        Seed of the excitation and the noise.
    chain : str
        ``"problem"`` or ``"model"`` (see the module docstring).
    noise_rms_m : float
        Sensor noise, m RMS.
    """

    record: Record
    u_cmd_V: np.ndarray
    x_true_m: np.ndarray
    spec: dict = field(default_factory=dict)
    seed: int = 0
    chain: str = "problem"
    noise_rms_m: float = 0.0


def synthetic_record(problem, duration_s: float | None = None, seed: int | None = None, *,
                     signal: str | None = None, options: dict | None = None,
                     chain: str = "problem", Ts_s: float | None = None,
                     noise_rms_m: float | None = None) -> SyntheticRecord:
    """A record of the problem's stage under an excitation (see the module docstring).

    Parameters
    ----------
    problem : studio.problem.Problem
    duration_s : float, optional
        Record length, s (default the problem's ``[identification] duration_s``).
    seed : int, optional
        Seed of the excitation and the noise (default the problem's seed).
    signal, options
        The excitation (see :func:`excitation`).
    chain : {"problem", "model"}
        Through the problem's I/O chain, or the identification model's own simulation.
    Ts_s : float, optional
        Sampling period, s (default the problem's control period).
    noise_rms_m : float, optional
        Sensor noise, m RMS (default the problem's; with ``chain="model"`` 0).

    Returns
    -------
    SyntheticRecord

    Raises
    ------
    StudioError
        A duration below ten periods, an unknown chain, a commanded voltage outside the
        actuator's limits.
    """
    if chain not in ("problem", "model"):
        raise StudioError(f"chain must be 'problem' or 'model', got {chain!r}")
    if Ts_s is not None and Ts_s != problem.Ts_s:
        problem = dataclasses.replace(problem, Ts_s=float(Ts_s))
    Ts = problem.Ts_s
    duration = problem.identification.duration_s if duration_s is None else duration_s
    if not (isinstance(duration, (int, float)) and math.isfinite(duration)
            and duration >= 10 * Ts):
        raise StudioError(f"the record must last at least ten periods ({10 * Ts:g} s), got "
                          f"{duration!r} s")
    seed = problem.seed if seed is None else int(seed)
    n = int(round(duration / Ts))
    t = np.arange(n + 1) * Ts
    u_cmd, spec = excitation(problem, t, seed, signal, options)
    if chain == "model":
        from studio.identify.output_error import OutputError

        dummy = Record(t_s=t, u=u_cmd, x_m=np.linspace(0.0, 1e-9, t.size))
        x = OutputError(problem.plant(), dummy, []).simulate(np.zeros(0))
        sigma = 0.0 if noise_rms_m is None else float(noise_rms_m)
        # the noise has its own stream (seed + 1): the excitation's phases use the seed itself
        y = x + sigma * np.random.default_rng(seed + 1).standard_normal(t.size)
        return SyntheticRecord(Record(t_s=t, u=u_cmd, x_m=y), u_cmd, x, spec, seed, chain, sigma)
    lo, hi = problem.actuator.u_min_V, problem.actuator.u_max_V
    if float(np.min(u_cmd)) < lo or float(np.max(u_cmd)) > hi:
        raise StudioError(f"the excitation spans [{float(np.min(u_cmd)):.4g}, "
                          f"{float(np.max(u_cmd)):.4g}] V, outside the actuator limits "
                          f"[{lo:g}, {hi:g}] V; lower its amplitude or move its offset",
                          where=problem.path)
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.simulate import IOChain, control_context, simulate

    io = IOChain.from_problem(problem)
    if noise_rms_m is not None:
        io = dataclasses.replace(io, noise_rms_m=float(noise_rms_m))
    sim = simulate(problem, OpenLoopVoltage(control_context(problem, io)), io=io, r_ctrl=u_cmd,
                   t_s=t, seed=seed)
    # the applied voltage is held over [t_k, t_k + Ts) (the DAC): a zero-order-hold record
    return SyntheticRecord(Record(t_s=t, u=sim.u_V[0], x_m=sim.y_m[0], hold="zoh"), u_cmd,
                           sim.x_m[0], spec, seed, chain, io.noise_rms_m)
