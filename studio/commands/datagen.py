"""``studio datagen``: a synthetic measured record ``t_s,u_V,x_m`` of the problem's stage.

The record is made by :func:`studio.identify.synthetic.synthetic_record`, the generator
``studio run`` uses: without options, ``studio datagen --problem P`` writes the training record
of ``studio run P`` (the problem's ``[identification]`` excitation and duration, the problem's
seed).  The excitation voltage is commanded through the problem's actuator chain (DAC, amplifier
gain and clip, computation delay) and the position measured through its sensor chain (seeded
noise, range, ADC); the record holds the voltage applied at the actuator over ``[t_k, t_k + Ts)``
and the measured position at ``t_k``, the stage at rest at 0 V before ``t = 0``.
"""

from __future__ import annotations

import math

from studio.commands._common import (
    add_force, add_json, add_problem, duration_type, load, number_type, seed_type)
from studio.errors import StudioError
from studio.identify.synthetic import EXCITATIONS
from studio.limits import MAX_SAMPLES
from studio.outputs import check_out_file

__all__ = ["add_parser", "run", "generate_record"]

_HELP = {"amplitude_rms": "RMS, V", "amplitude_m": "peak deviation from the offset, V",
         "level_spread_V": "largest level deviation from the offset, V",
         "f_max_Hz": "highest tone, Hz", "frequency_Hz": "frequency, Hz",
         "f1_Hz": "end frequency, Hz", "level_rate_Hz": "levels per second"}


def generate_record(problem, excitation: str | None = None, duration_s: float | None = None,
                    seed: int | None = None, offset_V: float | None = None,
                    amplitude_V: float | None = None, frequency_Hz: float | None = None):
    """The record of ``studio datagen`` (a :class:`~studio.identify.synthetic.SyntheticRecord`).

    Parameters
    ----------
    problem : studio.problem.Problem
    excitation : str, optional
        One of :data:`~studio.identify.synthetic.EXCITATIONS` (default the problem's).
    duration_s : float, optional
        Record length, s (default the problem's ``[identification] duration_s``).
    seed : int, optional
        Seed of the noise and of the excitation's random parts (default the problem's).
    offset_V : float, optional
        Centre of the voltage, V (default: half the static voltage of the reference's peak).
    amplitude_V : float, optional
        The excitation's amplitude, V (multisine: RMS; sine, triangle, chirp: peak deviation;
        staircase: largest level deviation).
    frequency_Hz : float, optional
        The excitation's rate, Hz (multisine: highest tone; sine, triangle: frequency; chirp: end
        frequency; staircase: levels per second), below the Nyquist frequency.

    Raises
    ------
    StudioError
        A value out of range, or an excitation outside the actuator's limits (one line naming
        the option).
    """
    from studio.identify.synthetic import synthetic_record

    name = excitation or problem.identification.excitation
    if name not in EXCITATIONS:
        raise StudioError(f"unknown excitation {name!r}; choose one of {', '.join(EXCITATIONS)}",
                          where="--excitation")
    amp_key, rate_key = EXCITATIONS[name]
    options = {}
    if offset_V is not None:
        if not math.isfinite(offset_V):
            raise StudioError(f"must be a finite voltage, got {offset_V!r}", where="--offset-V")
        options["u_offset_V"] = float(offset_V)
    if amplitude_V is not None:
        if not (math.isfinite(amplitude_V) and amplitude_V > 0):
            raise StudioError(f"must be a voltage > 0, got {amplitude_V!r}", where="--amplitude-V")
        options[amp_key] = float(amplitude_V)
    if frequency_Hz is not None:
        nyquist = 0.5 / problem.Ts_s
        if not (math.isfinite(frequency_Hz) and 0 < frequency_Hz < nyquist):
            raise StudioError(f"must be in (0, {nyquist:g}) Hz (below the Nyquist frequency of "
                              f"the {problem.Ts_s:g} s control period), got {frequency_Hz!r}",
                              where="--frequency-Hz")
        options[rate_key] = float(frequency_Hz)
    if duration_s is not None and not (math.isfinite(duration_s)
                                       and duration_s >= 10 * problem.Ts_s):
        raise StudioError(f"must be at least ten control periods ({10 * problem.Ts_s:g} s), got "
                          f"{duration_s!r}", where="--duration")
    if duration_s is not None and duration_s / problem.Ts_s + 1 > MAX_SAMPLES:
        raise StudioError(f"{duration_s:g} s at the {problem.Ts_s:g} s control period is above "
                          f"the studio's limit MAX_SAMPLES = {MAX_SAMPLES} samples",
                          where="--duration")
    try:
        return synthetic_record(problem, duration_s, seed, signal=name, options=options)
    except StudioError as exc:
        if "actuator limits" in exc.message:
            raise StudioError(exc.message, where="--amplitude-V/--offset-V") from None
        raise


def add_parser(sub):
    p = sub.add_parser(
        "datagen", help="write a synthetic measured record t_s,u_V,x_m",
        description="Simulate a measured record of the problem's stage: an excitation voltage "
                    "through the actuator chain, the position through the sensor chain (noise, "
                    "ADC).  Without options it is the training record of 'studio run' on the "
                    "same problem.  Excitations (what --amplitude-V / --frequency-Hz set): "
                    + "; ".join(f"{k} ({_HELP[a]} / {_HELP[r]})"
                                for k, (a, r) in EXCITATIONS.items()) + ".")
    add_problem(p)
    p.add_argument("--excitation", default=None, choices=list(EXCITATIONS), metavar="NAME",
                   help=f"one of {', '.join(EXCITATIONS)} (default the problem's)")
    p.add_argument("--duration", type=duration_type(), default=None, metavar="S",
                   help="record length, s (default the problem's [identification] duration_s)")
    p.add_argument("--out", required=True, metavar="FILE", help="CSV file to write")
    p.add_argument("--seed", type=seed_type(), default=None,
                   help="seed of the noise and the excitation (default: the problem's)")
    p.add_argument("--offset-V", type=number_type(unit="V"), default=None, metavar="V",
                   help="centre of the voltage, V (default half the static voltage of the "
                        "reference's peak)")
    p.add_argument("--amplitude-V", type=number_type(above=0.0, unit="V"),
                   default=None, metavar="A",
                   help="amplitude of the excitation, V (see above)")
    p.add_argument("--frequency-Hz", type=number_type(above=0.0, unit="Hz"),
                   default=None, metavar="F",
                   help="rate of the excitation, Hz (see above)")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from studio.cli import emit_json
    from studio.identify.data import write_record

    problem = load(args)
    out = check_out_file(args.out, args.force)
    syn = generate_record(problem, args.excitation, args.duration, seed=args.seed,
                          offset_V=args.offset_V, amplitude_V=args.amplitude_V,
                          frequency_Hz=args.frequency_Hz)
    rec = syn.record
    write_record(out, rec.t_s, rec.u, rec.x_m, "u_V", force=args.force)
    info = {"excitation": syn.spec, "seed": syn.seed, "Ts_s": rec.Ts_s, "n_samples": rec.n,
            "duration_s": rec.duration_s, "out": str(out), "problem": problem.name,
            "u_min_V": float(rec.u.min()), "u_max_V": float(rec.u.max()),
            "x_min_m": float(rec.x_m.min()), "x_max_m": float(rec.x_m.max())}
    if args.json:
        emit_json(info)
    else:
        print(f"datagen {problem.name}: {syn.spec['signal']}, {rec.n} samples at "
              f"{rec.Ts_s:g} s, u in [{info['u_min_V']:.2f}, {info['u_max_V']:.2f}] V, "
              f"x in [{info['x_min_m'] * 1e6:.3f}, {info['x_max_m'] * 1e6:.3f}] um; wrote {out}")
    return 0
