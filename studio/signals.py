"""Reference trajectories and five-point numerical differentiation.

Every trajectory is a pure function of a time array ``t_s`` (s) returning a position array in m of
the same shape.  :func:`make_signal` builds one by name, so problem files can declare a reference
as ``name = "rectified_sine"`` plus keyword arguments.

The benchmark reference of the thesis (Chapter 4) is the 1 Hz rectified sine of 100 um,
``xd(t) = 100e-6 |sin(pi t)|``, which is ``rectified_sine(t_s)`` with its defaults.

The derivatives the feedforward needs (eq. 26) come from the five-point formulas of the thesis
(eq. 47-48), completed at the ends of the record by one-sided formulas of the same order, see
:func:`five_point_derivative` and :func:`five_point_second_derivative`.
"""

from __future__ import annotations

import inspect
import math

import numpy as np

from studio.errors import StudioError
from studio.limits import MAX_TONES, is_number

__all__ = [
    "time_grid",
    "rectified_sine",
    "sine",
    "triangle",
    "staircase",
    "chirp",
    "multisine",
    "multisine_frequencies_Hz",
    "SIGNALS",
    "make_signal",
    "five_point_derivative",
    "five_point_second_derivative",
]


# --------------------------------------------------------------------------------------------
# argument checks (one-line errors naming the signal and the argument)


def _finite(signal: str, name: str, value) -> float:
    # exact types: ``true`` and ``"30e-6"`` are not numbers (float() would take both)
    if not is_number(value):
        raise StudioError(f"signal '{signal}': {name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise StudioError(f"signal '{signal}': {name} must be finite, got {v!r}")
    return v


def _positive(signal: str, name: str, value) -> float:
    v = _finite(signal, name, value)
    if v <= 0.0:
        raise StudioError(f"signal '{signal}': {name} must be > 0, got {v!r}")
    return v


def _time(signal: str, t_s) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if not np.all(np.isfinite(t)):
        raise StudioError(f"signal '{signal}': t_s contains NaN or inf; pass finite times in s")
    return t


# --------------------------------------------------------------------------------------------
# time grid


def _periodic(signal: str, t_s, amplitude, frequency_Hz, offset, phase_rad):
    """The checked arguments of a periodic wave: times, amplitude, frequency, offset, phase."""
    return (_time(signal, t_s), _finite(signal, "amplitude_m", amplitude),
            _positive(signal, "frequency_Hz", frequency_Hz), _finite(signal, "offset_m", offset),
            _finite(signal, "phase_rad", phase_rad))


def time_grid(duration_s: float, Ts_s: float) -> np.ndarray:
    """Uniform sampling instants ``t_k = k Ts`` for ``k = 0..N``, ``N = round(duration / Ts)``.

    Each instant is computed as ``k * Ts`` (one rounding) rather than by accumulating ``Ts``, so
    there is no drift, and ``N`` is rounded rather than truncated, so ``10 / 0.01`` gives 1001
    samples even though the quotient is not exactly 1000 in floating point.

    Parameters
    ----------
    duration_s : float
        Length of the horizon in s (>= 0).  If it is not a multiple of ``Ts_s`` the last instant
        ``N Ts`` is the nearest multiple, within ``Ts/2`` of it.
    Ts_s : float
        Sampling period in s (> 0).

    Returns
    -------
    numpy.ndarray
        Times in s, shape ``(N + 1,)``, starting at 0.

    Examples
    --------
    >>> t = time_grid(10.0, 0.01)
    >>> t.size, float(t[-1])
    (1001, 10.0)
    """
    duration = _finite("time_grid", "duration_s", duration_s)
    Ts = _positive("time_grid", "Ts_s", Ts_s)
    if duration < 0.0:
        raise StudioError(f"time_grid: duration_s must be >= 0, got {duration!r}")
    n = int(round(duration / Ts))
    return np.arange(n + 1, dtype=float) * Ts


# --------------------------------------------------------------------------------------------
# trajectories


def rectified_sine(t_s, amplitude_m: float = 100e-6, frequency_Hz: float = 1.0) -> np.ndarray:
    """Rectified sine ``amplitude |sin(pi f t)|``, the thesis' benchmark reference.

    ``frequency_Hz`` is the repetition rate of the rectified wave: its period is ``1/f``, with
    zeros at ``t = k/f`` and peaks ``amplitude`` at ``t = (k + 1/2)/f``.  The underlying sine has
    frequency ``f/2``.  The thesis' 1 Hz rectified sine is ``100e-6 |sin(pi t)|``.

    The velocity jumps from ``-pi f A`` to ``+pi f A`` at every zero, so derivatives computed
    across a zero (numerically or not) are not those of a smooth trajectory there.

    Parameters
    ----------
    t_s : array_like
        Times in s.
    amplitude_m : float, optional
        Peak value in m (default 100 um).
    frequency_Hz : float, optional
        Repetition frequency of the rectified wave in Hz (default 1 Hz), > 0.

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``, between 0 and ``amplitude_m``.
    """
    t = _time("rectified_sine", t_s)
    a = _finite("rectified_sine", "amplitude_m", amplitude_m)
    f = _positive("rectified_sine", "frequency_Hz", frequency_Hz)
    return a * np.abs(np.sin(np.pi * f * t))


def sine(t_s, amplitude_m: float, frequency_Hz: float, offset_m: float = 0.0,
         phase_rad: float = 0.0) -> np.ndarray:
    """Sine ``offset + amplitude sin(2 pi f t + phase)``.

    Parameters
    ----------
    t_s : array_like
        Times in s.
    amplitude_m : float
        Amplitude in m.
    frequency_Hz : float
        Frequency in Hz, > 0.
    offset_m : float, optional
        Constant offset in m.
    phase_rad : float, optional
        Phase at ``t = 0`` in rad.

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``.

    Examples
    --------
    The DSP feedforward test of the thesis (Chapter 5), ``1e-4 sin(pi t / 4)``:

    >>> x = sine([0.0, 2.0], amplitude_m=1e-4, frequency_Hz=0.125)
    """
    t, a, f, c, ph = _periodic("sine", t_s, amplitude_m, frequency_Hz, offset_m, phase_rad)
    return c + a * np.sin(2.0 * np.pi * f * t + ph)


def triangle(t_s, amplitude_m: float, frequency_Hz: float, offset_m: float = 0.0,
             phase_rad: float = 0.0) -> np.ndarray:
    """Symmetric triangle wave in phase with :func:`sine` of the same arguments.

    It starts at ``offset`` rising (for zero phase), peaks at ``offset + amplitude`` at a quarter
    period, and has constant speed ``4 amplitude f`` between its corners.

    Parameters are those of :func:`sine` (SI units: s, m, Hz, rad).

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``.
    """
    t, a, f, c, ph = _periodic("triangle", t_s, amplitude_m, frequency_Hz, offset_m, phase_rad)
    # Fraction of a period, shifted by a quarter so that the corner at the fold (p = 1/2) is the
    # positive peak; 1 - 4|p - 1/2| is then 0 at t = 0 and rising, like sin.
    p = np.mod(f * t + ph / (2.0 * np.pi) + 0.25, 1.0)
    return c + a * (1.0 - 4.0 * np.abs(p - 0.5))


def staircase(t_s, levels_m, step_duration_s: float) -> np.ndarray:
    """Piecewise-constant steps through ``levels_m``, each held ``step_duration_s``.

    Level ``k`` holds on ``[k d, (k + 1) d)``; before ``t = 0`` the first level holds and after
    the last step the last level holds.

    Parameters
    ----------
    t_s : array_like
        Times in s.
    levels_m : array_like
        The successive positions in m (at least one).
    step_duration_s : float
        Duration of each level in s, > 0.

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``.
    """
    t = _time("staircase", t_s)
    levels = np.atleast_1d(np.asarray(levels_m, dtype=float))
    if levels.ndim != 1 or levels.size == 0:
        raise StudioError("signal 'staircase': levels_m must be a non-empty list of positions in m")
    if not np.all(np.isfinite(levels)):
        raise StudioError("signal 'staircase': levels_m contains NaN or inf; give finite positions")
    d = _positive("staircase", "step_duration_s", step_duration_s)
    # On a grid t = k Ts with d a multiple of Ts, t/d can land just below an integer (0.3/0.1 =
    # 2.9999999999999996); the small bias puts such instants on the step they belong to.
    # clip before the integer cast: t / d is inf for a vanishing step (the last level holds)
    k = np.clip(np.floor(t / d + 1e-9), 0, levels.size - 1).astype(np.int64)
    return levels[k]


def chirp(t_s, amplitude_m: float, f0_Hz: float, f1_Hz: float, duration_s: float,
          offset_m: float = 0.0) -> np.ndarray:
    """Linear chirp ``offset + amplitude sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)))``.

    The instantaneous frequency ``f0 + (f1 - f0) t / T`` goes from ``f0`` at ``t = 0`` to ``f1``
    at ``t = T``; the formula is applied unchanged outside ``[0, T]``.

    Parameters
    ----------
    t_s : array_like
        Times in s.
    amplitude_m : float
        Amplitude in m.
    f0_Hz, f1_Hz : float
        Start and end frequencies in Hz, >= 0.
    duration_s : float
        Sweep duration ``T`` in s, > 0.
    offset_m : float, optional
        Constant offset in m.

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``.
    """
    t = _time("chirp", t_s)
    a = _finite("chirp", "amplitude_m", amplitude_m)
    f0 = _finite("chirp", "f0_Hz", f0_Hz)
    f1 = _finite("chirp", "f1_Hz", f1_Hz)
    if f0 < 0.0 or f1 < 0.0:
        raise StudioError(f"signal 'chirp': f0_Hz and f1_Hz must be >= 0, got {f0!r}, {f1!r}")
    T = _positive("chirp", "duration_s", duration_s)
    c = _finite("chirp", "offset_m", offset_m)
    phase = 2.0 * np.pi * (f0 * t + 0.5 * (f1 - f0) / T * t * t)
    return c + a * np.sin(phase)


def multisine_frequencies_Hz(f_min_Hz: float, f_max_Hz: float, n_tones: int) -> np.ndarray:
    """The tone frequencies of :func:`multisine`: ``linspace(f_min, f_max, n_tones)``, Hz (one
    tone: ``f_min``).  They share the period ``1 / gcd`` of the frequencies when that exists,
    e.g. 0.1 s for ``f_min = 10``, ``f_max = 2000``, ``n_tones = 200`` (10 Hz apart)."""
    n = int(n_tones)
    return (np.linspace(float(f_min_Hz), float(f_max_Hz), n) if n > 1
            else np.array([float(f_min_Hz)]))


def multisine(t_s, amplitude_rms: float, f_min_Hz: float, f_max_Hz: float, n_tones: int,
              seed: int | None) -> np.ndarray:
    """Random-phase multisine of equal-amplitude tones with a given RMS value.

    ``n_tones`` tones at frequencies ``linspace(f_min, f_max, n_tones)``, each of amplitude
    ``amplitude_rms sqrt(2 / n_tones)``, with phases drawn uniformly in ``[0, 2 pi)`` by
    ``numpy.random.default_rng(seed)``.  Distinct tones are orthogonal, so the RMS is exactly
    ``amplitude_rms`` over any common period of the tones (e.g. 1 s for integer frequencies in
    Hz) and approximately so over long records.

    Parameters
    ----------
    t_s : array_like
        Times in s.
    amplitude_rms : float
        RMS value in m, >= 0.
    f_min_Hz, f_max_Hz : float
        Lowest and highest tone frequencies in Hz, ``0 < f_min <= f_max``.
    n_tones : int
        Number of tones, >= 1 (with one tone, its frequency is ``f_min``).
    seed : int or None
        Seed of the phase generator; the same seed gives the same signal.  None draws fresh
        phases (not reproducible).

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``.
    """
    t = _time("multisine", t_s)
    rms_value = _finite("multisine", "amplitude_rms", amplitude_rms)
    if rms_value < 0.0:
        raise StudioError(f"signal 'multisine': amplitude_rms must be >= 0, got {rms_value!r}")
    f_min = _positive("multisine", "f_min_Hz", f_min_Hz)
    f_max = _positive("multisine", "f_max_Hz", f_max_Hz)
    if f_max < f_min:
        raise StudioError(
            f"signal 'multisine': f_max_Hz ({f_max!r}) must be >= f_min_Hz ({f_min!r})")
    if isinstance(n_tones, bool) or not isinstance(n_tones, (int, np.integer)) or n_tones < 1:
        raise StudioError(f"signal 'multisine': n_tones must be an integer >= 1, got {n_tones!r}")
    if n_tones > MAX_TONES:
        raise StudioError(f"signal 'multisine': n_tones must be <= {MAX_TONES} (the studio's "
                          f"limit MAX_TONES), got {n_tones!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise StudioError(f"signal 'multisine': seed must be an integer or None, got {seed!r}")
    n = int(n_tones)
    freqs = multisine_frequencies_Hz(f_min, f_max, n)
    phases = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=n)
    amp = rms_value * math.sqrt(2.0 / n)
    tt = t.reshape(-1, 1)
    # rows in blocks of at most ~4e6 sines (32 MB); each row's sum is the same reduction as
    # one whole-array sum, so the values do not depend on the block size
    rows = max(1, 4_000_000 // n)
    out = np.concatenate([amp * np.sin(2.0 * np.pi * freqs * tt[i:i + rows] + phases).sum(axis=1)
                          for i in range(0, max(tt.shape[0], 1), rows)]) if tt.size else \
        np.zeros(0)
    return out.reshape(t.shape)


#: The trajectories :func:`make_signal` knows, by name.
SIGNALS = {
    "rectified_sine": rectified_sine,
    "sine": sine,
    "triangle": triangle,
    "staircase": staircase,
    "chirp": chirp,
    "multisine": multisine,
}


#: the periodic trajectories: the option that sets their repetition rate (Hz) and its default
PERIODIC = {"rectified_sine": ("frequency_Hz", 1.0), "sine": ("frequency_Hz", None),
            "triangle": ("frequency_Hz", None)}


def period_s(name: str, **kwargs) -> float | None:
    """Period (s) of the trajectory ``name`` with options ``kwargs``; None for an aperiodic one
    (chirp, multisine, staircase).  A rectified sine repeats at its ``frequency_Hz``."""
    key, default = PERIODIC.get(name.replace("-", "_"), (None, None))
    f = kwargs.get(key, default) if key else None
    if isinstance(f, bool) or not isinstance(f, (int, float)) or not f > 0:
        return None
    return 1.0 / float(f)


def make_signal(name: str, t_s, **kwargs) -> np.ndarray:
    """Evaluate the trajectory called ``name`` at ``t_s`` with keyword arguments ``kwargs``.

    Parameters
    ----------
    name : str
        One of :data:`SIGNALS` (``"rectified_sine"``, ``"sine"``, ``"triangle"``,
        ``"staircase"``, ``"chirp"``, ``"multisine"``); ``-`` is read as ``_``.
    t_s : array_like
        Times in s.
    **kwargs
        The trajectory's arguments, with units in their names (``amplitude_m``,
        ``frequency_Hz``, ...).

    Returns
    -------
    numpy.ndarray
        Position in m, same shape as ``t_s``.

    Raises
    ------
    StudioError
        Unknown name, unknown or missing argument, or an invalid value, in one line.  A caller
        reading a problem file can re-raise it with ``where=`` set to the file and key.

    Examples
    --------
    >>> x = make_signal("rectified_sine", [0.0, 0.5], amplitude_m=100e-6, frequency_Hz=1.0)
    """
    key = str(name).strip().lower().replace("-", "_")
    fn = SIGNALS.get(key)
    if fn is None:
        raise StudioError(
            f"unknown signal {name!r}; use one of: {', '.join(sorted(SIGNALS))}")
    sig = inspect.signature(fn)
    params = [p for p in sig.parameters if p != "t_s"]
    try:
        sig.bind(t_s, **kwargs)
    except TypeError as exc:
        unknown = sorted(set(kwargs) - set(params))
        missing = [p for p, v in sig.parameters.items()
                   if p != "t_s" and v.default is inspect.Parameter.empty and p not in kwargs]
        if unknown:
            what = f"unknown argument(s) {unknown}"
        elif missing:
            what = f"missing argument(s) {missing}"
        else:  # pragma: no cover - bind fails only for the two reasons above with kwargs only
            what = str(exc)
        raise StudioError(
            f"signal '{key}': {what}; its arguments are: {', '.join(params)}") from None
    return fn(t_s, **kwargs)


# --------------------------------------------------------------------------------------------
# five-point differentiation (thesis eq. 47-48)

# Weights (times 12) of the one-sided formulas, all O(h^4).  First derivative, five points:
#   f'(x0) = (-25 f0 + 48 f1 - 36 f2 + 16 f3 - 3 f4) / (12 h)
#   f'(x1) = ( -3 f0 - 10 f1 + 18 f2 -  6 f3 +   f4) / (12 h)
# Second derivative: five one-sided points are only O(h^3), so six are used to keep O(h^4):
#   f''(x0) = (45 f0 - 154 f1 + 214 f2 - 156 f3 + 61 f4 - 10 f5) / (12 h^2)
#   f''(x1) = (10 f0 -  15 f1 -   4 f2 +  14 f3 -  6 f4 +    f5) / (12 h^2)
# The backward formulas at the last two points mirror these (sign flipped for f').
_D1_FIRST = np.array([-25.0, 48.0, -36.0, 16.0, -3.0])
_D1_SECOND = np.array([-3.0, -10.0, 18.0, -6.0, 1.0])
_D2_FIRST = np.array([45.0, -154.0, 214.0, -156.0, 61.0, -10.0])
_D2_SECOND = np.array([10.0, -15.0, -4.0, 14.0, -6.0, 1.0])


def _samples(fname: str, x, h, n_min: int) -> tuple[np.ndarray, float]:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1:
        raise StudioError(f"{fname}: x must be a 1-D array of samples, got shape {arr.shape}")
    if arr.size < n_min:
        raise StudioError(
            f"{fname}: needs at least {n_min} samples, got {arr.size}; use a longer record")
    if not np.all(np.isfinite(arr)):
        raise StudioError(f"{fname}: x contains NaN or inf; pass finite samples")
    try:
        step = float(h)
    except (TypeError, ValueError):
        raise StudioError(f"{fname}: h must be the sampling step in s, got {h!r}") from None
    if not (math.isfinite(step) and step > 0.0):
        raise StudioError(f"{fname}: h must be a finite step > 0 in s, got {step!r}")
    return arr, step


def five_point_derivative(x, h: float) -> np.ndarray:
    """First derivative of uniformly sampled data by five-point formulas, O(h^4) everywhere.

    Interior points use the central formula of the thesis (eq. 47),

    ``x'_i = (x_{i-2} - 8 x_{i-1} + 8 x_{i+1} - x_{i+2}) / (12 h)``,

    and the first and last two points the standard one-sided five-point formulas

    ``x'_0 = (-25 x_0 + 48 x_1 - 36 x_2 + 16 x_3 - 3 x_4) / (12 h)``,
    ``x'_1 = (-3 x_0 - 10 x_1 + 18 x_2 - 6 x_3 + x_4) / (12 h)``,

    mirrored (with the sign flipped) at ``n-1`` and ``n-2``.  All are exact for polynomials of
    degree <= 4.

    Parameters
    ----------
    x : array_like
        Samples, 1-D, at least 5, in any unit [X].
    h : float
        Sampling step in s (> 0).

    Returns
    -------
    numpy.ndarray
        Derivative in [X]/s, same length as ``x``.
    """
    f, h = _samples("five_point_derivative", x, h, 5)
    d = np.empty_like(f)
    d[2:-2] = (f[:-4] - 8.0 * f[1:-3] + 8.0 * f[3:-1] - f[4:]) / (12.0 * h)
    d[0] = _D1_FIRST @ f[:5] / (12.0 * h)
    d[1] = _D1_SECOND @ f[:5] / (12.0 * h)
    # Backward formulas: reverse the samples and flip the sign (odd derivative).
    d[-1] = -(_D1_FIRST @ f[::-1][:5]) / (12.0 * h)
    d[-2] = -(_D1_SECOND @ f[::-1][:5]) / (12.0 * h)
    return d


def five_point_second_derivative(x, h: float) -> np.ndarray:
    """Second derivative of uniformly sampled data, O(h^4) everywhere.

    Interior points use the central five-point formula of the thesis (eq. 48),

    ``x''_i = (-x_{i+2} + 16 x_{i+1} - 30 x_i + 16 x_{i-1} - x_{i-2}) / (12 h^2)``,

    exact for polynomials of degree <= 5.  A one-sided five-point stencil is only O(h^3) for a
    second derivative, so the first and last two points use the standard six-point one-sided
    formulas

    ``x''_0 = (45 x_0 - 154 x_1 + 214 x_2 - 156 x_3 + 61 x_4 - 10 x_5) / (12 h^2)``,
    ``x''_1 = (10 x_0 - 15 x_1 - 4 x_2 + 14 x_3 - 6 x_4 + x_5) / (12 h^2)``,

    mirrored at ``n-1`` and ``n-2``; they are exact for polynomials of degree <= 5.

    Parameters
    ----------
    x : array_like
        Samples, 1-D, at least 6, in any unit [X].
    h : float
        Sampling step in s (> 0).

    Returns
    -------
    numpy.ndarray
        Second derivative in [X]/s^2, same length as ``x``.
    """
    f, h = _samples("five_point_second_derivative", x, h, 6)
    h2 = 12.0 * h * h
    d = np.empty_like(f)
    d[2:-2] = (-f[4:] + 16.0 * f[3:-1] - 30.0 * f[2:-2] + 16.0 * f[1:-3] - f[:-4]) / h2
    d[0] = _D2_FIRST @ f[:6] / h2
    d[1] = _D2_SECOND @ f[:6] / h2
    # Backward formulas: reverse the samples (even derivative, no sign change).
    d[-1] = _D2_FIRST @ f[::-1][:6] / h2
    d[-2] = _D2_SECOND @ f[::-1][:6] / h2
    return d
