"""Tracking metrics of the benchmark (thesis Chapter 4): RMS and peak-to-peak error, the same as
percentages of the reference amplitude, and the area of the u-x hysteresis loop.

Conventions
-----------
- The tracking error is ``e = r - x`` (reference minus position), in m.
- The reference amplitude is ``max(r) - min(r)`` over the analysed window, in m; percentages are
  ``100 * metric / amplitude``.  For the thesis' rectified sine ``100e-6 |sin(pi t)|`` it is
  100 um, so an RMS error of 6.0e-7 m is 0.6 %.
- The loop area is the absolute value of the shoelace area of the closed polygon through the
  ``(u, x)`` samples, in V m.  It is the net (signed) area before the absolute value, so lobes of
  a figure-of-eight loop traversed in opposite senses cancel.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from studio.errors import StudioError

__all__ = [
    "TrackingMetrics",
    "tracking_metrics",
    "rms",
    "peak_to_peak",
    "loop_area",
    "settling_window",
]


def _vector(name: str, values, where: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise StudioError(f"{where}: {name} must be a 1-D array, got shape {arr.shape}")
    if arr.size == 0:
        raise StudioError(f"{where}: {name} is empty; pass at least one sample")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise StudioError(
            f"{where}: {name} has NaN or inf at index {bad[0]} ({bad.size} sample(s)); "
            "remove or fill them before computing metrics")
    return arr


def _same_length(where: str, **arrays: np.ndarray) -> None:
    lengths = {k: v.size for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{k}={n}" for k, n in lengths.items())
        raise StudioError(f"{where}: arrays differ in length ({listed}); pass equal-length samples")


def rms(e) -> float:
    """Root mean square ``sqrt(mean(e^2))``.

    Parameters
    ----------
    e : array_like
        Samples in any unit [X], 1-D, finite, non-empty.

    Returns
    -------
    float
        RMS in [X].
    """
    arr = _vector("e", e, "rms")
    return float(np.sqrt(np.mean(arr * arr)))


def peak_to_peak(e) -> float:
    """Peak-to-peak value ``max(e) - min(e)``.

    Parameters
    ----------
    e : array_like
        Samples in any unit [X], 1-D, finite, non-empty.

    Returns
    -------
    float
        Peak-to-peak value in [X], >= 0.
    """
    arr = _vector("e", e, "peak_to_peak")
    return float(arr.max() - arr.min())


def loop_area(u, x) -> float:
    """Area enclosed by the closed path through the ``(u, x)`` samples (shoelace formula).

    The path is closed by the segment from the last sample back to the first.  The result is the
    absolute value of the signed area ``1/2 sum(u_i x_{i+1} - u_{i+1} x_i)``, so it does not
    depend on the sense of traversal (a counter-clockwise and a clockwise loop give the same
    area); lobes traversed in opposite senses cancel.

    Parameters
    ----------
    u : array_like
        Input samples in V (or N for a force input), 1-D, finite.
    x : array_like
        Position samples in m, same length.

    Returns
    -------
    float
        Area in V m (input unit times m), >= 0.  Fewer than three samples give 0.

    Examples
    --------
    >>> th = np.linspace(0.0, 2.0 * np.pi, 2001)
    >>> round(loop_area(2.0 * np.cos(th), 3e-6 * np.sin(th)) / (np.pi * 6e-6), 4)
    1.0
    """
    uu = _vector("u", u, "loop_area")
    xx = _vector("x", x, "loop_area")
    _same_length("loop_area", u=uu, x=xx)
    if uu.size < 3:
        return 0.0
    # The shoelace sum is translation invariant for a closed path; centring first avoids the
    # cancellation of large products when the loop sits far from the origin (x offset, bias V).
    uc = uu - uu.mean()
    xc = xx - xx.mean()
    signed = 0.5 * float(np.dot(uc, np.roll(xc, -1)) - np.dot(np.roll(uc, -1), xc))
    return abs(signed)


def settling_window(t_s, e_m, tol_m: float) -> float | None:
    """First time after which ``|e|`` stays strictly below ``tol``.

    Parameters
    ----------
    t_s : array_like
        Times in s, 1-D.
    e_m : array_like
        Error in m, same length.
    tol_m : float
        Tolerance in m, > 0.

    Returns
    -------
    float or None
        The time in s of the first sample from which every later ``|e| < tol``; ``t_s[0]`` if the
        error is always inside; None if the last sample is outside (never settles).
    """
    t = _vector("t_s", t_s, "settling_window")
    e = _vector("e_m", e_m, "settling_window")
    _same_length("settling_window", t_s=t, e_m=e)
    tol = float(tol_m)
    if not (math.isfinite(tol) and tol > 0.0):
        raise StudioError(
            f"settling_window: tol_m must be a finite tolerance > 0 in m, got {tol!r}")
    outside = np.flatnonzero(np.abs(e) >= tol)
    if outside.size == 0:
        return float(t[0])
    last = int(outside[-1])
    if last == t.size - 1:
        return None
    return float(t[last + 1])


@dataclass(frozen=True)
class TrackingMetrics:
    """Tracking metrics over an analysis window.

    Attributes
    ----------
    rms_m : float
        RMS of the error ``e = r - x`` in m.
    pp_m : float
        Peak-to-peak of the error, ``max(e) - min(e)``, in m.
    max_abs_m : float
        Largest ``|e|`` in m.
    rms_pct, pp_pct : float or None
        ``rms_m`` and ``pp_m`` in percent of the reference amplitude ``max(r) - min(r)`` over
        the window; None if the reference is constant there.
    loop_area_Vm : float or None
        Area of the u-x loop over the last full period in V m; None if no input or no period
        was given.
    amplitude_m : float
        The reference amplitude ``max(r) - min(r)`` over the window in m.
    t_start_s, t_end_s : float
        First and last time of the window in s.
    n_samples : int
        Number of samples in the window.
    """

    rms_m: float
    pp_m: float
    max_abs_m: float
    rms_pct: float | None
    pp_pct: float | None
    loop_area_Vm: float | None
    amplitude_m: float
    t_start_s: float
    t_end_s: float
    n_samples: int

    def to_dict(self) -> dict:
        """The metrics as a plain dict of floats (None where undefined), for reports."""
        return asdict(self)


def tracking_metrics(t_s, r_m, x_m, u_V=None, t_start_s: float = 0.0,
                     period_s: float | None = None) -> TrackingMetrics:
    """Tracking metrics of a response ``x`` to a reference ``r`` from ``t_start_s`` on.

    Parameters
    ----------
    t_s : array_like
        Times in s, 1-D, increasing.
    r_m : array_like
        Reference position in m, same length.
    x_m : array_like
        Measured or simulated position in m, same length.
    u_V : array_like, optional
        Input in V (or N), same length; needed for the loop area.
    t_start_s : float, optional
        Start of the analysis window in s (e.g. to skip a transient); samples with
        ``t >= t_start_s`` are used.
    period_s : float, optional
        Period of the reference in s (1 s for the thesis' 1 Hz rectified sine); the loop area is
        computed over the last ``period_s`` of the window.  Needed for the loop area.

    Returns
    -------
    TrackingMetrics
        See :class:`TrackingMetrics`.

    Raises
    ------
    StudioError
        Mismatched lengths, NaN or inf, an empty window, or a window shorter than one period.
    """
    where = "tracking_metrics"
    t = _vector("t_s", t_s, where)
    r = _vector("r_m", r_m, where)
    x = _vector("x_m", x_m, where)
    arrays = {"t_s": t, "r_m": r, "x_m": x}
    u = None
    if u_V is not None:
        u = _vector("u_V", u_V, where)
        arrays["u_V"] = u
    _same_length(where, **arrays)
    if t.size > 1 and np.any(np.diff(t) <= 0.0):
        i = int(np.flatnonzero(np.diff(t) <= 0.0)[0]) + 1
        raise StudioError(f"{where}: t_s is not increasing at index {i}; pass sorted times")

    t0 = float(t_start_s)
    # Times on a grid k*Ts may sit a rounding error below the intended start; a tolerance of a
    # millionth of the median step keeps the sample at t_start_s itself in the window.
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    mask = t >= t0 - 1e-6 * step
    if not np.any(mask):
        raise StudioError(
            f"{where}: no samples at or after t_start_s={t0!r} s (the data ends at {float(t[-1])!r} s); "
            "lower t_start_s")
    tw, rw, xw = t[mask], r[mask], x[mask]
    e = rw - xw
    amplitude = float(rw.max() - rw.min())
    rms_m = float(np.sqrt(np.mean(e * e)))
    pp_m = float(e.max() - e.min())
    max_abs_m = float(np.abs(e).max())
    if amplitude > 0.0:
        rms_pct = 100.0 * rms_m / amplitude
        pp_pct = 100.0 * pp_m / amplitude
    else:
        rms_pct = pp_pct = None

    area = None
    if u is not None and period_s is not None:
        T = float(period_s)
        if not (math.isfinite(T) and T > 0.0):
            raise StudioError(f"{where}: period_s must be a finite period > 0 in s, got {T!r}")
        uw = u[mask]
        t_from = tw[-1] - T
        if t_from < tw[0] - 1e-6 * step:
            raise StudioError(
                f"{where}: the window [{float(tw[0])!r}, {float(tw[-1])!r}] s is shorter than one period "
                f"({T!r} s); lower t_start_s or simulate longer")
        last = tw >= t_from - 1e-6 * step
        area = loop_area(uw[last], xw[last])

    return TrackingMetrics(
        rms_m=rms_m,
        pp_m=pp_m,
        max_abs_m=max_abs_m,
        rms_pct=rms_pct,
        pp_pct=pp_pct,
        loop_area_Vm=area,
        amplitude_m=amplitude,
        t_start_s=float(tw[0]),
        t_end_s=float(tw[-1]),
        n_samples=int(tw.size),
    )
