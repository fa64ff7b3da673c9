"""Resource and physical limits: what the studio refuses up front, each limit named once.

A problem file, a measured record or a command-line value that would make the studio allocate
terabytes, loop for hours or compute a meaningless number is refused before any work, with a
one-line error that names the field and the limit (:class:`studio.errors.StudioError`).  The
limits are far beyond every stage and study the studio is meant for (a 10 s horizon at 10 kHz is
1e5 samples, the thesis' study has 8 scenarios) and well inside what two cores and a few GB of
memory can do; a user who needs more changes the constant here, in one place.

Also here: :func:`number`, the one exact type check for numbers read from files and options
(``true`` and ``"30e-6"`` are not numbers), so every reader refuses the same things.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from studio.errors import StudioError

__all__ = ["MAX_SAMPLES", "MAX_RECORD_ROWS", "MAX_RECORD_BYTES", "MAX_DELAY_SAMPLES",
           "MAX_SUBSTEPS", "MAX_SCENARIOS", "MAX_TONES", "MAX_VOLTAGE_V", "MAX_LENGTH_M",
           "MIN_TOLERANCE_M", "MAX_ITERATIONS", "MAX_PARTICLES", "MAX_FILTER_ORDER",
           "MAX_WORKERS", "is_number", "number"]

#: samples of one simulated horizon (duration / control period + 1): 5 float64 series of this
#: length are 400 MB; 1e6 samples is 100 s at 10 kHz
MAX_SAMPLES = 1_000_000
#: data rows of a measured record (the same bound: the fit simulates the whole record)
MAX_RECORD_ROWS = MAX_SAMPLES
#: size of a measured record file, bytes (checked before it is read; a row of three repr floats
#: is at most about 75 bytes)
MAX_RECORD_BYTES = 100 * 2 ** 20
#: computation delay, samples (a delay line of this length lives in the controller's state)
MAX_DELAY_SAMPLES = 1000
#: integrator sub-steps per control period (the automatic refinement's own bound)
MAX_SUBSTEPS = 1024
#: parameter-variation scenarios of one study (corners 2^n, grid g^n, or Monte-Carlo draws)
MAX_SCENARIOS = 4096
#: tones of a multisine (each costs one sine per sample)
MAX_TONES = 10_000
#: largest voltage anywhere in the I/O chain, V (piezo amplifiers stop near 1 kV)
MAX_VOLTAGE_V = 1e4
#: largest length anywhere (a stroke, a sensor range, an amplitude), m
MAX_LENGTH_M = 1.0
#: smallest accuracy the simulator can be asked for, m RMS (float64 round-off of a 100 um
#: position is 1e-20 m; below 1e-15 m the refinement can only hit its sub-step limit)
MIN_TOLERANCE_M = 1e-15
#: iterations of any optimiser (identification, tuning)
MAX_ITERATIONS = 1_000_000
#: particles of a swarm
MAX_PARTICLES = 10_000
#: learning trials of an ILC run
MAX_TRIALS = 1000
#: IMC-family filter order (the discretised filter's conditioning degrades beyond it)
MAX_FILTER_ORDER = 8
#: local worker processes
MAX_WORKERS = 256


def is_number(value) -> bool:
    """True for a real number that is not a bool (``True`` is an ``int`` in Python)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def number(value, where: str, *, integer: bool = False, positive: bool = False,
           nonnegative: bool = False, at_most: float | None = None, limit_name: str = "",
           at_least: float | None = None, error: type = StudioError) -> float | int:
    """Check one number read from a file or an option; return it as ``float`` (or ``int``).

    Parameters
    ----------
    value : object
        What was read.
    where : str
        File and key (or option) for the message, e.g. ``"problems/x.toml: reference.amplitude_m"``.
    integer : bool
        Require an integer (``3``, not ``3.0`` nor ``true``).
    positive, nonnegative : bool
        Require ``> 0`` or ``>= 0``.
    at_least, at_most : float, optional
        Bounds (inclusive); ``limit_name`` names the constant of this module that sets
        ``at_most``, so the message says which limit was hit.
    error : type
        The :class:`StudioError` subclass raised (e.g. ``ProblemError`` for a problem file).

    Raises
    ------
    StudioError
        One line naming ``where``, the value and the rule.
    """
    if integer:
        if not isinstance(value, numbers.Integral) or isinstance(value, (bool, np.bool_)):
            raise error(f"expected an integer, got {_show(value)}", where=where)
        out = int(value)
    else:
        if not is_number(value):
            raise error(f"expected a number, got {_show(value)}", where=where)
        out = float(value)
        if not math.isfinite(out):
            raise error(f"expected a finite number, got {out!r}", where=where)
    if positive and not out > 0:
        raise error(f"must be > 0, got {out!r}", where=where)
    if nonnegative and not out >= 0:
        raise error(f"must be >= 0, got {out!r}", where=where)
    if at_least is not None and out < at_least:
        raise error(f"must be >= {at_least:g}, got {out!r}", where=where)
    if at_most is not None and out > at_most:
        what = f" (the studio's limit {limit_name})" if limit_name else ""
        raise error(f"must be <= {at_most:g}{what}, got {out!r}", where=where)
    return out


def _show(value) -> str:
    """``repr`` of a value for a message, short and without numpy's type wrappers."""
    if isinstance(value, (str, bytes)):
        text = repr(value)
    elif isinstance(value, (dict, list, tuple)):
        text = f"a {type(value).__name__}"
    else:
        text = repr(value.item() if isinstance(value, np.generic) else value)
    return text if len(text) <= 60 else text[:57] + "..."
