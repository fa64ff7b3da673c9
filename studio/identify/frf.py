"""The frequency response of a record at its excitation's lines, and the structural mode it shows.

This module is long because its three parts (the estimate at the lines, the model's response
from the plant's own equations, the mode and the linear part fitted to the estimate) share one
sampling convention, which splitting them would write three times.

A multisine (:func:`studio.signals.multisine`) puts the record's power on a few lines; there the
frequency response function (FRF) ``G = X / U`` of the record is measured, elsewhere the record
holds noise and distortion only.  :func:`frf_at_lines` estimates ``G`` at the lines (found in the
voltage's spectrum when not given), :func:`model_frf` gives a stage model's linear part at the
same frequencies (sampled like the record when asked), and :func:`locate_mode` finds a lightly
damped mode in their ratio: start values of a structural mode
(:class:`~studio.models.mode.StructuralMode`) for an identification.

Estimator
---------
The lines' complex amplitudes of ``u`` and ``x`` are fitted by linear least squares over a
window of whole periods, with the columns ``1, t, cos(2 pi f_i t), sin(2 pi f_i t)`` (the
constant and the slope take the voltage's offset and a slow drift such as creep).  Over whole
periods of commensurate lines the sine columns are orthogonal and the fit is the DFT at the lines
averaged over the periods; it holds as well for lines that share no period (the window is then
whole periods of the lowest line).  ``G = X / U`` at each line (the ratio of the output's and
the input's amplitudes: an input measured with noise does not bias the phase).  Its standard
deviation is first order from the fit's residuals (white noise and distortion at the lines
assumed as large as at the other frequencies): ``std G = sqrt(var X + |G|^2 var U) / |U|``.

The period
----------
The excitation's period is ``1 / f0``, ``f0`` the largest frequency of which every line is a
whole multiple (0.1 s for the studio's multisine from 10 Hz to 2000 Hz in 200 tones); lines that
share no period longer than the record use the lowest line's.  ``periods_skip`` periods at the
start are left out (the transient), and the window is the whole periods that follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from studio.errors import DataError, StudioError
from studio.limits import MAX_TONES

__all__ = ["FRF", "frf_at_lines", "find_lines", "model_frf", "linear_state_space",
           "locate_mode", "MIN_PEAK_RATIO", "fit_linear_frf", "LINEAR_NAMES"]

#: a line stands this far above the voltage spectrum's median (its noise floor) ...
LINE_FLOOR_FACTOR = 10.0
#: ... and at least this fraction of the strongest line: far above the window's -92 dB leakage
LINE_RELATIVE = 1e-3
#: zero padding of the spectrum lines are found in (a quarter bin between its points)
_PAD = 4
#: half-width of the Blackman-Harris main lobe, bins: lines closer than twice this to each other
#: (or to 0 Hz) are not resolved in the voltage's spectrum
_MAIN_LOBE_BINS = 4
#: a mode "stands out" when the ratio of measured to model response peaks this far above its
#: level at low frequencies (a mode of damping ratio zeta peaks at about 1 / (2 zeta): 1.5 is a
#: mode with zeta up to about 0.3; a model mismatch in gain or in the actuator's corner leaves a
#: ratio that moves smoothly, without such a peak)
MIN_PEAK_RATIO = 1.5
#: rows of the least-squares columns built at a time (memory of one block, in floats)
_BLOCK_FLOATS = 2_000_000


@dataclass(frozen=True, eq=False)
class FRF:
    """A record's frequency response at its excitation's lines.

    Attributes
    ----------
    f_Hz : numpy.ndarray
        The lines, Hz.
    G_m_per_V : numpy.ndarray (complex)
        ``X / U`` at each line, m/V (m/N for a force input).
    std_m_per_V : numpy.ndarray
        Standard deviation of ``G`` at each line (of the complex value: ``E|G - G_true|^2``
        is its square), m/V.
    U_V : numpy.ndarray (complex)
        The input's amplitude at each line, V (``u = Re(U exp(j 2 pi f t))``).
    n_periods : int
        Whole periods of the excitation in the window.
    period_s : float
        The excitation's period (see the module notes), s.
    window_s : (float, float)
        First and last record time of the window, s.
    Ts_s : float
        Sampling period, s.
    hold : str
        The record's input between samples (``"foh"`` or ``"zoh"``): how :func:`model_frf`
        samples a model to compare with.
    residual_rms_m : float
        RMS of the displacement the lines do not explain (noise, distortion), m.
    """

    f_Hz: np.ndarray
    G_m_per_V: np.ndarray
    std_m_per_V: np.ndarray
    U_V: np.ndarray
    n_periods: int
    period_s: float
    window_s: tuple
    Ts_s: float
    hold: str
    residual_rms_m: float

    def to_dict(self) -> dict:
        G = self.G_m_per_V
        return {"f_Hz": self.f_Hz.tolist(), "G_real_m_per_V": G.real.tolist(),
                "G_imag_m_per_V": G.imag.tolist(), "magnitude_m_per_V": np.abs(G).tolist(),
                "phase_deg": np.degrees(np.unwrap(np.angle(G))).tolist(),
                "std_m_per_V": self.std_m_per_V.tolist(), "U_abs_V": np.abs(self.U_V).tolist(),
                "n_periods": int(self.n_periods), "period_s": float(self.period_s),
                "window_s": [float(w) for w in self.window_s], "Ts_s": float(self.Ts_s),
                "hold": self.hold, "residual_rms_m": float(self.residual_rms_m)}


def _where(record) -> str:
    return str(record.path) if getattr(record, "path", None) else "record"


def _check_record(record) -> None:
    where = _where(record)
    if record.n < 16:
        raise DataError(f"{record.n} samples; a frequency response needs at least 16", where)
    for name, arr in (("t_s", record.t_s), ("u", record.u), ("x_m", record.x_m)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise DataError(f"column {name} is not finite at sample {int(bad[0])} "
                            f"({arr[bad[0]]!r}); remove or repair it", where)


def find_lines(u, Ts_s: float) -> np.ndarray:
    """The excited lines of a voltage: the peaks of its spectrum above the noise floor, Hz.

    The spectrum is that of the whole signal, Blackman-Harris windowed (-92 dB side lobes) and
    padded 4x; a line is a local maximum at least :data:`LINE_FLOOR_FACTOR` times the median of
    the spectrum and :data:`LINE_RELATIVE` times the strongest line, its frequency interpolated
    by a parabola through the log magnitudes about the maximum.  Lines that share a period
    (:func:`common_frequency`) are put exactly on its multiples.

    Parameters
    ----------
    u : array_like
        The input, V (uniform samples).
    Ts_s : float
        Sampling period, s.

    Returns
    -------
    numpy.ndarray
        Line frequencies, Hz, increasing.  Lines closer than 8 / (n Ts) to each other or to
        0 Hz are not resolved: pass them to :func:`frf_at_lines` instead.
    """
    import scipy.fft
    import scipy.signal

    u = np.asarray(u, dtype=float)
    n = u.size
    y = scipy.signal.detrend(u, type="linear")
    if not float(np.std(y)) > 1e-9 * float(np.max(np.abs(u), initial=0.0)):
        return np.zeros(0)  # a constant (or a ramp) to rounding: nothing is excited
    w = scipy.signal.get_window("blackmanharris", n, fftbins=False)
    nfft = scipy.fft.next_fast_len(_PAD * n)
    mag = np.abs(np.fft.rfft(y * w, nfft))
    per_bin = nfft / n
    lo = int(math.ceil(_MAIN_LOBE_BINS * per_bin))
    if mag.size <= lo + 2:
        return np.zeros(0)
    body = mag[lo:]
    height = max(LINE_FLOOR_FACTOR * float(np.median(body)), LINE_RELATIVE * float(body.max()))
    if not height > 0:
        return np.zeros(0)
    peaks, _ = scipy.signal.find_peaks(mag, height=height,
                                       distance=max(1, int(_MAIN_LOBE_BINS * per_bin)))
    peaks = peaks[(peaks >= lo) & (peaks < mag.size - 1)]
    la, lb, lc = (np.log(np.maximum(mag[peaks + d], 1e-300)) for d in (-1, 0, 1))
    den = la - 2 * lb + lc
    delta = np.where(den < 0, 0.5 * (la - lc) / np.where(den < 0, den, -1.0), 0.0)
    f = (peaks + np.clip(delta, -0.5, 0.5)) / (nfft * Ts_s)
    f0 = common_frequency(f, 0.1 / (n * Ts_s), 1.0 / (n * Ts_s))
    if f0 is not None:
        per = 1.0 / (f0 * Ts_s)
        if abs(per - round(per)) < 1e-3:  # a period of whole samples, as a generator makes it
            f0 = 1.0 / (round(per) * Ts_s)
        f = np.unique(np.round(f / f0)) * f0
    return f


def common_frequency(f_Hz, tol_Hz: float, min_Hz: float) -> float | None:
    """The largest ``f0 >= min_Hz`` of which every line is a whole multiple within ``tol_Hz``
    (fitted to the lines by least squares), Hz; None if there is none.

    Candidates are the lowest line and the closest spacing divided by 1 to 256.
    """
    f = np.sort(np.asarray(f_Hz, dtype=float))
    if f.size == 0:
        return None
    seeds = [f[0]] + ([float(np.min(np.diff(f)))] if f.size > 1 else [])
    best = None
    for d in seeds:
        for m in range(1, 257):
            f0 = d / m
            if f0 < min_Hz or (best is not None and f0 <= best):
                break
            k = np.round(f / f0)
            if np.all(k >= 1) and np.all(np.abs(f - k * f0) <= tol_Hz):
                best = float(np.sum(k * f) / np.sum(k * k))
                break
    return best


def _lines(record, f_lines_Hz):
    where = _where(record)
    if f_lines_Hz is None:
        f = find_lines(record.u, record.Ts_s)
        if f.size == 0:
            raise DataError("no excitation lines found in the input's spectrum (is it a "
                            "multisine?); pass f_lines_Hz", where)
        return f, common_frequency(f, 1e-6 * float(f[-1]), 1.0 / record.duration_s)
    f = np.asarray(f_lines_Hz, dtype=float).ravel()
    nyquist = 0.5 / record.Ts_s
    if f.size == 0 or not np.all(np.isfinite(f)) or np.any(f <= 0) or np.any(f >= nyquist):
        raise StudioError(f"f_lines_Hz must be finite frequencies in (0, {nyquist:g}) Hz (the "
                          f"Nyquist frequency), got {f_lines_Hz!r}", "f_lines_Hz")
    f = np.unique(f)
    if f.size > MAX_TONES:
        raise StudioError(f"{f.size} lines; at most {MAX_TONES} (MAX_TONES)", "f_lines_Hz")
    return f, common_frequency(f, 1e-6 * float(f[-1]), 1.0 / record.duration_s)


def frf_at_lines(record, f_lines_Hz=None, periods_skip: int = 1, *,
                 period_s: float | None = None) -> FRF:
    """The record's frequency response ``X / U`` at the excitation's lines.

    Parameters
    ----------
    record : studio.identify.data.Record
        Input ``u`` (V) and displacement ``x_m`` (m), uniformly sampled.
    f_lines_Hz : array_like, optional
        The lines, Hz (e.g. :func:`studio.signals.multisine_frequencies_Hz` of the excitation);
        by default found in the input's spectrum (:func:`find_lines`).
    periods_skip : int
        Periods of the excitation left out at the start (the transient); see the module notes.
    period_s : float, optional
        The excitation's period, s (default from the lines, see the module notes).

    Returns
    -------
    FRF

    Raises
    ------
    DataError
        Fewer than 16 samples, a value that is not finite, no line found, a record too short
        for one period after the skipped ones, lines too close for the window to separate.
    StudioError
        Lines outside ``(0, Nyquist)``, a bad ``periods_skip`` or ``period_s``.
    """
    _check_record(record)
    where = _where(record)
    if isinstance(periods_skip, bool) or not isinstance(periods_skip, (int, np.integer)) \
            or periods_skip < 0:
        raise StudioError(f"periods_skip must be an integer >= 0, got {periods_skip!r}",
                          "periods_skip")
    f, f0 = _lines(record, f_lines_Hz)
    Ts = record.Ts_s
    if period_s is not None:
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)) \
                or not (math.isfinite(period_s) and period_s >= 2 * Ts):
            raise StudioError(f"period_s must be a number >= two samples ({2 * Ts:g} s), got "
                              f"{period_s!r}", "period_s")
        P = float(period_s)
    else:
        P = 1.0 / f0 if f0 is not None else 1.0 / float(f[0])
    per = P / Ts  # samples per period (not necessarily whole)
    k0 = int(math.ceil(periods_skip * per - 1e-9))
    n_periods = int(math.floor((record.n - k0) / per + 1e-9))
    if n_periods < 1:
        raise DataError(f"the record holds {record.n * Ts:.4g} s; one period of the excitation "
                        f"({P:.4g} s) after {periods_skip} skipped needs "
                        f"{(periods_skip + 1) * P:.4g} s: record longer or skip fewer periods",
                        where)
    n_win = min(int(round(n_periods * per)) if abs(n_periods * per - round(n_periods * per))
                < 1e-6 else int(math.floor(n_periods * per)), record.n - k0)
    idx = slice(k0, k0 + n_win)
    t = np.asarray(record.t_s[idx], dtype=float) - float(record.t_s[k0])
    Y = np.column_stack([record.u[idx], record.x_m[idx]])
    coef, resid, Pinv = _fit_lines(t, Y, f, n_win * Ts)
    nl = f.size
    U = coef[2:2 + nl, 0] - 1j * coef[2 + nl:, 0]
    X = coef[2:2 + nl, 1] - 1j * coef[2 + nl:, 1]
    dof = max(n_win - coef.shape[0], 1)
    var = resid / dof
    d = np.diag(Pinv)
    pair = d[2:2 + nl] + d[2 + nl:]
    absU = np.abs(U)
    if np.any(absU == 0):
        raise DataError(f"the input has no amplitude at {f[absU == 0][0]:g} Hz; leave that line "
                        "out of f_lines_Hz", where)
    G = X / U
    std = np.sqrt(var[1] * pair + np.abs(G) ** 2 * var[0] * pair) / absU
    return FRF(f_Hz=f, G_m_per_V=G, std_m_per_V=std, U_V=U, n_periods=n_periods, period_s=P,
               window_s=(float(record.t_s[k0]), float(record.t_s[k0 + n_win - 1])), Ts_s=Ts,
               hold=record.hold, residual_rms_m=float(math.sqrt(var[1])))


def _fit_lines(t, Y, f, T_s):
    """Least squares of the columns of ``Y`` on ``1, t, cos, sin`` at ``f`` (in row blocks):
    coefficients (rows: constant, slope, cosines, sines), residual sums of squares, the inverse
    normal matrix."""
    nl = f.size
    ncol = 2 + 2 * nl
    w = 2 * np.pi * f
    mid = 0.5 * (t[0] + t[-1])

    def block(tb):
        ph = np.outer(tb, w)
        return np.column_stack([np.ones_like(tb), (tb - mid) / T_s, np.cos(ph), np.sin(ph)])

    rows = max(1, _BLOCK_FLOATS // ncol)
    AtA = np.zeros((ncol, ncol))
    AtY = np.zeros((ncol, Y.shape[1]))
    for i in range(0, t.size, rows):
        A = block(t[i:i + rows])
        AtA += A.T @ A
        AtY += A.T @ Y[i:i + rows]
    scale = np.sqrt(np.diag(AtA))
    Ns = AtA / np.outer(scale, scale)
    if np.linalg.cond(Ns) > 1e10:
        raise DataError(f"lines {np.min(np.diff(f)) if nl > 1 else f[0]:.4g} Hz apart (or from "
                        f"0 Hz) in a {T_s:.4g} s window cannot be separated; pass fewer lines "
                        "or a longer record", "f_lines_Hz")
    Pinv = np.linalg.inv(Ns) / np.outer(scale, scale)
    coef = Pinv @ AtY
    rss = np.zeros(Y.shape[1])
    for i in range(0, t.size, rows):
        r = Y[i:i + rows] - block(t[i:i + rows]) @ coef
        rss += np.sum(r * r, axis=0)
    return coef, rss, Pinv


# -- the model's response ---------------------------------------------------------------------

def _linear_plant(model, keep_mode: bool = True):
    """The linear part (no hysteresis) of a StageSpec, a Plant or a dict of plant parameters."""
    from studio.models.creep import Creep
    from studio.models.mode import StructuralMode
    from studio.models.plant import PLANT_PARAM_NAMES, LinearParams, Plant
    from studio.models.stage import StageSpec

    if isinstance(model, StageSpec):
        lin, creep, mode = model.linear, model.creep(), model.mode()
    elif isinstance(model, Plant):
        lin, creep, mode = model.linear, model.creep, model.mode
    elif isinstance(model, dict):
        missing = [k for k in PLANT_PARAM_NAMES if k not in model]
        if missing:
            raise StudioError(f"plant parameters lack {missing}; pass M_kg, D_Ns_per_m, "
                              "K_N_per_m, T_N_per_V (and creep_*, mode_* if any)", "model")
        lin = LinearParams(**{k: float(model[k]) for k in PLANT_PARAM_NAMES})
        creep = (Creep.from_params({k: float(v) for k, v in model.items()
                                    if k.startswith("creep_")})
                 if any(k.startswith("creep_g") for k in model) else None)
        mode = (StructuralMode(float(model["mode_frequency_Hz"]),
                               float(model["mode_damping_ratio"]))
                if "mode_frequency_Hz" in model else None)
    else:
        raise StudioError(f"expected a StageSpec, a Plant or a dict of plant parameters, got "
                          f"{type(model).__name__}", "model")
    return Plant(lin, None, creep=creep, mode=mode if keep_mode else None)


def linear_state_space(model, keep_mode: bool = True):
    """The linear part of a stage model (no hysteresis) as ``(A, B, C)``: ``z' = A z + B u``,
    position ``C z`` (m), from the plant's own right-hand side.

    Parameters
    ----------
    model : StageSpec, Plant or dict
        The stage (a dict names plant parameters: ``M_kg`` ..., ``creep_g1`` ...,
        ``mode_frequency_Hz`` ...; other keys are ignored).
    keep_mode : bool
        Keep the structural mode (False: the actuator and its creep only).

    Returns
    -------
    A : (n, n) ndarray
    B : (n,) ndarray
        Per V.
    C : (n,) ndarray
    """
    import casadi as ca

    plant = _linear_plant(model, keep_mode)
    rhs = plant.functions(1.0, 1)["rhs"]
    z, u = ca.SX.sym("z", plant.n_state), ca.SX.sym("u")
    zdot = rhs(z, u, 0, plant.param_vector())[0]
    A = np.array(ca.evalf(ca.jacobian(zdot, z)), dtype=float)
    B = np.array(ca.evalf(ca.jacobian(zdot, u)), dtype=float).ravel()
    return A, B, np.asarray(plant.position_row, dtype=float)


def model_frf(model, f_Hz, Ts_s: float | None = None, hold: str = "foh",
              keep_mode: bool = True) -> np.ndarray:
    """The frequency response of a stage model's linear part, m/V.

    The actuator ``T / (M s^2 + D s + K)``, plus its creep modes ``g_i (T / K) / (tau_i s + 1)``
    when the model has creep, times the structural mode ``w^2 / (s^2 + 2 zeta w s + w^2)``
    when it has one; the hysteresis is left out.  Evaluated from the plant's own equations
    (:func:`linear_state_space`).

    Parameters
    ----------
    model : StageSpec, Plant or dict
        See :func:`linear_state_space`.
    f_Hz : array_like
        Frequencies, Hz.
    Ts_s : float, optional
        None: the continuous response ``G(j 2 pi f)``.  Else the response of the sampled
        position to a voltage sampled every ``Ts_s`` s and held as ``hold`` says: what a
        record's :func:`frf_at_lines` measures on the model.
    hold : {"foh", "zoh"}
        The input between samples: linear (``"foh"``) or held (``"zoh"``).
    keep_mode : bool
        Keep the structural mode.

    Returns
    -------
    numpy.ndarray (complex)
    """
    import scipy.linalg

    A, B, C = linear_state_space(model, keep_mode)
    f = np.atleast_1d(np.asarray(f_Hz, dtype=float))
    n = A.shape[0]
    eye = np.eye(n)
    if Ts_s is None:
        s = 2j * np.pi * f
        return np.array([C @ np.linalg.solve(si * eye - A, B) for si in s])
    if hold not in ("foh", "zoh"):
        raise StudioError(f"hold must be 'foh' or 'zoh', got {hold!r}", "hold")
    if not (isinstance(Ts_s, (int, float)) and math.isfinite(Ts_s) and Ts_s > 0):
        raise StudioError(f"Ts_s must be a number > 0 s, got {Ts_s!r}", "Ts_s")
    # Van Loan: the state after one period of a voltage going from u0 by (u1 - u0) linearly is
    # Phi z + G0 u0 + G1 (u1 - u0)
    big = np.zeros((n + 2, n + 2))
    big[:n, :n] = A
    big[:n, n] = B
    big[n, n + 1] = 1.0 / Ts_s
    E = scipy.linalg.expm(big * Ts_s)
    Phi, G0, G1 = E[:n, :n], E[:n, n], E[:n, n + 1]
    zs = np.exp(2j * np.pi * f * Ts_s)
    if hold == "zoh":
        return np.array([C @ np.linalg.solve(zk * eye - Phi, G0) for zk in zs])
    return np.array([C @ np.linalg.solve(zk * eye - Phi, (G0 - G1) + G1 * zk) for zk in zs])


# -- a structural mode in the ratio -----------------------------------------------------------

def locate_mode(frf: FRF, model_linear, min_peak: float = MIN_PEAK_RATIO) -> dict | None:
    """Start values of a lightly damped structural mode the record shows and the model lacks.

    The ratio ``R = G_measured / G_model`` (the model's linear part without its mode, sampled
    like the record: :func:`model_frf`) is the mode alone when the model is right otherwise:
    ``R = w^2 / (w^2 - (2 pi f)^2 + 2 j zeta w 2 pi f)``, times a gain error.  Its magnitude's
    largest line is the peak; the mode stands out when that is at least ``min_peak`` times the
    median of ``|R|`` at the lines below half the peak's frequency (the lowest line when there
    are none) and not at the first or the last line.  The damping ratio comes from the
    half-power bandwidth, ``zeta = (f_hi - f_lo) / (2 f_peak)`` (``|R|^2`` interpolated
    linearly between lines; one side twice when the other is off the lines); both are then
    refined by fitting the mode (and a complex gain) to ``R`` at the lines within four
    bandwidths of the peak (at least the five nearest), weighted by their standard deviations;
    the refinement is kept when it stays in that band with ``0 < zeta < 1``.

    Parameters
    ----------
    frf : FRF
        The record's response (:func:`frf_at_lines`).
    model_linear : StageSpec, Plant or dict
        The model (its hysteresis and its own mode are left out; see :func:`model_frf`).
    min_peak : float
        How far the peak must stand out (default :data:`MIN_PEAK_RATIO`).

    Returns
    -------
    dict or None
        ``{"mode_frequency_Hz": ..., "mode_damping_ratio": ...}``; None when no peak stands out.
    """
    import scipy.optimize

    f = np.asarray(frf.f_Hz, dtype=float)
    if f.size < 3:
        return None
    Gm = model_frf(model_linear, f, Ts_s=frf.Ts_s, hold=frf.hold, keep_mode=False)
    R = frf.G_m_per_V / Gm
    sR = frf.std_m_per_V / np.abs(Gm)
    mag = np.abs(R)
    i = int(np.argmax(mag))
    if i == 0 or i == f.size - 1:
        return None
    low = mag[f <= 0.5 * f[i]]
    base = float(np.median(low)) if low.size else float(mag[0])
    if not mag[i] >= min_peak * base:
        return None
    fp = float(f[i])
    half = mag[i] ** 2 / 2.0

    def crossing(step):
        j = i
        while 0 <= j + step < f.size:
            if mag[j + step] ** 2 <= half:
                a, b = mag[j] ** 2, mag[j + step] ** 2
                return float(f[j] + (f[j + step] - f[j]) * (a - half) / (a - b))
            j += step
        return None

    lo, hi = crossing(-1), crossing(+1)
    if lo is not None and hi is not None:
        bw = hi - lo
    elif lo is not None or hi is not None:
        bw = 2.0 * abs((lo if lo is not None else hi) - fp)
    else:
        bw = float(np.min(np.diff(f)))
    zeta0 = max(bw / (2.0 * fp), 1e-4)
    start = {"mode_frequency_Hz": fp, "mode_damping_ratio": zeta0}

    band = np.flatnonzero(np.abs(f - fp) <= 4.0 * bw)
    if band.size < 5:
        band = np.sort(np.argsort(np.abs(f - fp))[:5])
    fb, Rb = f[band], R[band]
    wts = 1.0 / sR[band] if np.all(np.isfinite(sR[band]) & (sR[band] > 0)) else np.ones(fb.size)
    wts = wts / np.max(wts)
    om = 2 * np.pi * fb

    def shape(th):
        w, z = 2 * np.pi * math.exp(th[0]), math.exp(th[1])
        return w ** 2 / (w ** 2 - om ** 2 + 2j * z * w * om)

    def residual(th):
        h = shape(th)
        alpha = np.sum(wts ** 2 * np.conj(h) * Rb) / np.sum(wts ** 2 * np.abs(h) ** 2)
        r = wts * (Rb - alpha * h)
        return np.concatenate([r.real, r.imag])

    try:
        sol = scipy.optimize.least_squares(residual, [math.log(fp), math.log(zeta0)],
                                           method="lm", max_nfev=200)
        fr, zr = math.exp(sol.x[0]), math.exp(sol.x[1])
    except (ValueError, np.linalg.LinAlgError):
        return start
    if fb[0] <= fr <= fb[-1] and 0 < zr < 1:
        return {"mode_frequency_Hz": fr, "mode_damping_ratio": zr}
    return start


# -- the linear part fitted in the frequency domain ----------------------------------------------

#: the linear-part parameters a frequency-domain fit can start (the actuator and the mode)
LINEAR_NAMES = ("M_kg", "D_Ns_per_m", "K_N_per_m", "T_N_per_V", "mode_frequency_Hz",
                "mode_damping_ratio")


def fit_linear_frf(model, frf: FRF, bounds: dict, start: dict | None = None) -> dict:
    """The linear part's parameters that fit a record's FRF, as a time-domain fit's start.

    Minimises the squared log-ratio ``|log(G_model / G_record)|^2`` over the lines (magnitude
    and phase alike, each line weighted by its signal-to-noise ratio ``|G| / std``, capped at
    100 so that no single line decides), over the parameters of ``bounds`` that are the linear
    part's (:data:`LINEAR_NAMES`), in the logarithm of each within its bounds (scipy's
    trust-region reflective least squares).  The hysteresis is left out, as in
    :func:`model_frf`: on a small-signal record its incremental stiffness is absorbed in ``K``.

    Parameters
    ----------
    model : StageSpec
        The model whose other parameters are held.
    frf : FRF
        The record's response (:func:`frf_at_lines`).
    bounds : dict
        Parameter name -> (lower, upper), SI; the positive ones of :data:`LINEAR_NAMES` are fitted.
    start : dict, optional
        Start values overriding the model's (a located mode, say).

    Returns
    -------
    dict
        ``params`` (name -> value), ``rms_log`` (RMS of the weighted log-ratio at the start and
        at the end: ``start_rms_log``, ``rms_log``), ``success``; ``{}`` when nothing is fitted.
    """
    from scipy.optimize import least_squares

    values = dict(model.params())
    values.update(start or {})
    names = [n for n in LINEAR_NAMES if n in bounds and n in values and bounds[n][0] > 0]
    if not names:
        return {}
    lo = np.log([bounds[n][0] for n in names])
    hi = np.log([bounds[n][1] for n in names])
    z0 = np.clip(np.log([values[n] for n in names]), lo + 1e-9, hi - 1e-9)
    G = frf.G_m_per_V
    w = np.minimum(np.abs(G) / np.maximum(frf.std_m_per_V, 1e-300), 100.0)

    def residual(z):
        stage = model.with_params(dict(values, **dict(zip(names, np.exp(z)))))
        r = np.log(model_frf(stage, frf.f_Hz, frf.Ts_s, frf.hold) / G)
        return np.concatenate([w * r.real, w * r.imag])

    r0 = residual(z0)
    res = least_squares(residual, z0, bounds=(lo, hi), x_scale=1.0, max_nfev=200)
    n = len(G)
    return {"params": {k: float(v) for k, v in zip(names, np.exp(res.x))},
            "start_rms_log": float(np.sqrt(np.sum(r0 ** 2) / n / np.mean(w ** 2))),
            "rms_log": float(np.sqrt(np.sum(res.fun ** 2) / n / np.mean(w ** 2))),
            "success": bool(res.success)}
