"""Filters of the plug-in repetitive controller: the zero-phase Q filter and the learning filter.

Both are FIR filters whose future samples come from the period memory (the previous period is
stored, so ``e_{k-N+t}`` with ``t > 0`` is already known at sample ``k``).  Responses are written
as ``H(e^{jw}) = sum_t h_t e^{jwt}`` with ``t`` the tap's offset in samples (``t > 0``: a
sample later than the centre) and ``w = 2 pi f Ts``.

- :func:`sinc_q_taps`: a Hamming-windowed sinc low-pass, ``2 L + 1`` symmetric taps (zero phase)
  normalised to unit DC gain; much steeper than the binomial ``[a, 1 - 2a, a]^L`` for the same
  length, so the learning band can reach close to the Nyquist frequency.
- :func:`fit_learning_filter`: the non-causal FIR ``C(z) = sum_{t=t0}^{t1} c_t z^t`` that
  approximates ``1 / T(z)`` (``T`` the path from the correction to the measured output, on the
  nominal model) in weighted least squares on a frequency grid, weighted by ``|Q|^2`` so that the
  fit matters where ``Q`` lets the learning act (zero-phase error tracking in the style of
  Tomizuka, without inverting the non-minimum-phase zeros: the least-squares FIR handles them).

No import of the controller module: it builds on these.
"""

from __future__ import annotations

import math

import numpy as np

#: Regularisation of the learning-filter fit, relative to the mean diagonal of the normal
#: equations: it keeps the taps small where the weight ``|Q|^2`` leaves them undetermined.
FIT_REGULARISATION = 1e-6
#: Grid points per Hz band of the fit (the grid spans 0 .. Nyquist); 1000 points suffice for
#: filters of a few tens of taps (the response varies on the scale of ``1 / (taps Ts)``).
FIT_GRID_POINTS = 1000


def fir_response(taps, first_offset: int, f_Hz, Ts_s: float) -> np.ndarray:
    """``H(e^{j 2 pi f Ts}) = sum_i taps[i] e^{j 2 pi f Ts (first_offset + i)}``, complex.

    Parameters
    ----------
    taps : sequence of float
        Coefficients, dimensionless, ``taps[0]`` at offset ``first_offset`` samples.
    first_offset : int
        Offset of the first tap, samples (negative: earlier than the centre).
    f_Hz : array
        Frequencies, Hz.
    Ts_s : float
        Sampling period, s.
    """
    t = first_offset + np.arange(len(taps))
    w = 2 * np.pi * np.asarray(f_Hz, float) * Ts_s
    return np.exp(1j * np.outer(w, t)) @ np.asarray(taps, float)


def sinc_q_taps(cutoff_Hz: float, sections: int, Ts_s: float) -> np.ndarray:
    """A zero-phase windowed-sinc low-pass: taps ``q_{-L} .. q_L``, unit DC gain.

    Parameters
    ----------
    cutoff_Hz : float
        The sinc's cutoff (its -6 dB point), Hz, below the Nyquist frequency.
    sections : int
        Half-length ``L`` (``2 L + 1`` taps); ``L = 0``: ``Q = 1``.
    Ts_s : float
        Sampling period, s.
    """
    L = int(sections)
    if L == 0:
        return np.ones(1)
    n = np.arange(-L, L + 1)
    h = np.sinc(2.0 * cutoff_Hz * Ts_s * n) * np.hamming(2 * L + 1)
    return h / h.sum()


def half_power_Hz(response, Ts_s: float, n: int = 4000) -> float:
    """First frequency where ``|response(f)|`` falls to ``1/sqrt(2)``, Hz (inf if it never does).

    Parameters
    ----------
    response : callable
        ``f_Hz -> H(f)`` (array in, array out).
    Ts_s : float
        Sampling period, s (the search spans 0 .. Nyquist).
    """
    f = np.linspace(0.0, 0.5 / Ts_s, n)
    mag = np.abs(response(f))
    below = np.nonzero(mag <= 2 ** -0.5)[0]
    if not below.size:
        return math.inf
    i = int(below[0])
    if i == 0:
        return 0.0
    # linear interpolation between the grid points either side of the crossing
    m0, m1 = mag[i - 1], mag[i]
    return float(f[i - 1] + (f[i] - f[i - 1]) * (m0 - 2 ** -0.5) / (m0 - m1))


def fit_learning_filter(T, f_Hz, Ts_s: float, first_offset: int, last_offset: int,
                        weight=None, regularisation: float = FIT_REGULARISATION) -> np.ndarray:
    """The FIR ``C(z) = sum_{t=t0}^{t1} c_t z^t`` minimising ``sum_f W |1 - C T|^2``.

    Parameters
    ----------
    T : array, complex
        The path from the correction to the measured output on ``f_Hz`` (dimensionless).
    f_Hz : array
        Frequency grid, Hz.
    Ts_s : float
        Sampling period, s.
    first_offset, last_offset : int
        Tap offsets ``t0 <= t1``, samples.
    weight : array, optional
        Non-negative weight ``W`` per frequency (default 1).
    regularisation : float
        Ridge term relative to the normal equations' mean diagonal (keeps the taps bounded
        where the weight vanishes).

    Returns
    -------
    numpy.ndarray
        ``c_{t0} .. c_{t1}``, dimensionless.
    """
    t = np.arange(first_offset, last_offset + 1)
    w = 2 * np.pi * np.asarray(f_Hz, float) * Ts_s
    W = np.ones(len(w)) if weight is None else np.asarray(weight, float)
    A = np.exp(1j * np.outer(w, t)) * np.asarray(T)[:, None]
    # real taps: stack real and imaginary parts of the weighted residual 1 - A c
    sw = np.sqrt(W)[:, None]
    Ar = np.vstack([(sw * A).real, (sw * A).imag])
    br = np.concatenate([sw[:, 0], np.zeros(len(w))])
    G = Ar.T @ Ar
    ridge = regularisation * float(np.mean(np.diag(G)))
    return np.linalg.solve(G + ridge * np.eye(len(t)), Ar.T @ br)
