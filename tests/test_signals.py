"""Tests of studio.signals: trajectories against closed forms, five-point derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from studio.errors import StudioError
from studio.signals import (
    SIGNALS,
    chirp,
    five_point_derivative,
    five_point_second_derivative,
    make_signal,
    multisine,
    rectified_sine,
    sine,
    staircase,
    time_grid,
    triangle,
)

# ------------------------------------------------------------------------------------------
# time grid


def test_time_grid_thesis_grid():
    t = time_grid(10.0, 0.01)
    assert t.size == 1001
    assert t[0] == 0.0 and t[-1] == 10.0
    assert np.array_equal(t, np.arange(1001) * 0.01)


@pytest.mark.parametrize("duration, Ts, n", [(1.0, 0.1, 11), (0.3, 0.1, 4), (10.0, 2e-4, 50001),
                                             (1.0, 1.0 / 3.0, 4), (0.0, 0.01, 1)])
def test_time_grid_rounds_not_truncates(duration, Ts, n):
    # 0.3 / 0.1 = 2.9999999999999996: truncation would lose the last sample.
    t = time_grid(duration, Ts)
    assert t.size == n
    assert abs(t[-1] - duration) <= 1e-12 * max(1.0, duration)


@pytest.mark.parametrize("duration, Ts", [(-1.0, 0.1), (1.0, 0.0), (1.0, -0.1),
                                          (float("nan"), 0.1), (1.0, float("inf"))])
def test_time_grid_rejects_bad_arguments(duration, Ts):
    with pytest.raises(StudioError) as err:
        time_grid(duration, Ts)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------------------------------
# trajectories


def test_rectified_sine_defaults_are_the_thesis_reference():
    t = time_grid(10.0, 0.01)
    assert np.allclose(rectified_sine(t), 100e-6 * np.abs(np.sin(np.pi * t)), rtol=0, atol=0)


@pytest.mark.parametrize("f", [1.0, 2.5])
def test_rectified_sine_period_zeros_and_peaks(f):
    A = 37e-6
    period = 1.0 / f
    k = np.arange(6)
    assert np.allclose(rectified_sine(k * period, A, f), 0.0, rtol=0, atol=1e-14 * A)
    assert np.allclose(rectified_sine((k + 0.5) * period, A, f), A, rtol=1e-14)
    t = np.linspace(0.0, 3.0, 1237)
    x = rectified_sine(t, A, f)
    assert np.allclose(rectified_sine(t + period, A, f), x, rtol=0, atol=1e-12 * A)
    assert x.min() >= 0.0 and x.max() <= A


def test_sine_and_triangle_closed_forms():
    t = np.linspace(0.0, 2.0, 801)
    A, f, c, ph = 3e-6, 1.5, 1e-6, 0.3
    assert np.allclose(sine(t, A, f, c, ph), c + A * np.sin(2 * np.pi * f * t + ph),
                       rtol=0, atol=1e-20)
    # The triangle shares the sine's zero crossings and extrema, and is 2/pi asin(sin(.)).
    tri = triangle(t, A, f, c, ph)
    ref = c + A * (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * f * t + ph))
    assert np.allclose(tri, ref, rtol=0, atol=1e-9 * A)
    assert triangle(0.0, A, f) == 0.0
    assert math.isclose(float(triangle(0.25 / f, A, f)), A, rel_tol=1e-12)
    assert math.isclose(float(triangle(0.75 / f, A, f)), -A, rel_tol=1e-12)
    # Constant speed 4 A f between corners.
    tt = np.linspace(0.01, 0.24, 50) / f
    v = np.diff(triangle(tt, A, f)) / np.diff(tt)
    assert np.allclose(v, 4 * A * f, rtol=1e-9)


def test_staircase_levels_on_a_grid():
    levels = [0.0, 10e-6, 20e-6, 5e-6]
    t = time_grid(0.5, 0.01)
    x = staircase(t, levels, 0.1)
    for i, ti in enumerate(t):
        k = min(int(round(ti * 100)) // 10, 3)  # integer arithmetic, no float floor
        assert x[i] == levels[k], (ti, x[i])
    assert staircase(-1.0, levels, 0.1) == 0.0


def test_chirp_instantaneous_frequency():
    A, f0, f1, T = 1e-6, 1.0, 11.0, 2.0
    t = np.linspace(0.0, T, 200001)
    x = chirp(t, A, f0, f1, T)
    assert np.allclose(x, A * np.sin(2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * T))),
                       rtol=0, atol=1e-12 * A)
    # Number of cycles = integral of f(t) = (f0 + f1) T / 2 = 12: 24 zero crossings (+ t=0).
    crossings = np.count_nonzero(np.diff(np.signbit(x[1:])))
    assert crossings == 23  # 24 half-cycles; the one at t = T is the last sample itself


def test_multisine_rms_and_reproducibility():
    t = np.arange(20000) / 20000.0  # 1 s, a common period of tones at 1..10 Hz
    x = multisine(t, 2e-6, 1.0, 10.0, 10, seed=7)
    assert math.isclose(float(np.sqrt(np.mean(x**2))), 2e-6, rel_tol=1e-9)
    assert np.array_equal(x, multisine(t, 2e-6, 1.0, 10.0, 10, seed=7))
    assert not np.allclose(x, multisine(t, 2e-6, 1.0, 10.0, 10, seed=8))
    # Spectrum: energy only at the ten tones.
    spec = np.abs(np.fft.rfft(x))
    tones = np.flatnonzero(spec > 1e-6 * spec.max())
    assert list(tones) == list(range(1, 11))


def test_multisine_single_tone():
    t = np.arange(1000) / 1000.0
    x = multisine(t, 1e-6, 3.0, 3.0, 1, seed=0)
    assert math.isclose(float(np.sqrt(np.mean(x**2))), 1e-6, rel_tol=1e-9)


def test_make_signal_dispatch_matches_functions():
    t = np.linspace(0.0, 1.0, 11)
    assert np.array_equal(make_signal("rectified_sine", t), rectified_sine(t))
    assert np.array_equal(make_signal("Rectified-Sine", t, amplitude_m=1e-6),
                          rectified_sine(t, 1e-6))
    assert np.array_equal(make_signal("multisine", t, amplitude_rms=1e-6, f_min_Hz=1,
                                      f_max_Hz=5, n_tones=5, seed=3),
                          multisine(t, 1e-6, 1, 5, 5, 3))
    assert set(SIGNALS) == {"rectified_sine", "sine", "triangle", "staircase", "chirp",
                            "multisine"}


@pytest.mark.parametrize("name, kwargs, fragment", [
    ("square", {}, "unknown signal"),
    ("sine", {"amplitude_m": 1e-6}, "missing argument"),
    ("sine", {"amplitude_m": 1e-6, "frequency_Hz": 1.0, "freq": 2.0}, "unknown argument"),
    ("sine", {"amplitude_m": 1e-6, "frequency_Hz": -1.0}, "frequency_Hz must be > 0"),
    ("rectified_sine", {"amplitude_m": "big"}, "must be a number"),
    ("multisine", {"amplitude_rms": 1e-6, "f_min_Hz": 5, "f_max_Hz": 1, "n_tones": 3,
                   "seed": 0}, "f_max_Hz"),
    ("multisine", {"amplitude_rms": 1e-6, "f_min_Hz": 1, "f_max_Hz": 5, "n_tones": 2.5,
                   "seed": 0}, "n_tones"),
    ("staircase", {"levels_m": [], "step_duration_s": 0.1}, "levels_m"),
])
def test_make_signal_errors_are_one_line(name, kwargs, fragment):
    with pytest.raises(StudioError) as err:
        make_signal(name, [0.0, 0.1], **kwargs)
    msg = str(err.value)
    assert "\n" not in msg
    assert fragment in msg


# ------------------------------------------------------------------------------------------
# five-point derivatives (thesis eq. 47-48)


def _poly(coeffs, t):
    return sum(c * t**k for k, c in enumerate(coeffs))


def _dpoly(coeffs, t, order):
    p = np.polynomial.polynomial.polyder(np.asarray(coeffs, dtype=float), order)
    return np.polynomial.polynomial.polyval(t, p)


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_first_derivative_exact_for_degree_up_to_4(degree):
    rng = np.random.default_rng(degree)
    coeffs = rng.normal(size=degree + 1)
    h = 0.1
    t = -0.7 + h * np.arange(23)
    d = five_point_derivative(_poly(coeffs, t), h)
    # Exact up to rounding everywhere, ends included (the one-sided formulas are five-point too).
    assert np.allclose(d, _dpoly(coeffs, t, 1), rtol=0, atol=1e-11)


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4, 5])
def test_second_derivative_exact_for_degree_up_to_5(degree):
    rng = np.random.default_rng(10 + degree)
    coeffs = rng.normal(size=degree + 1)
    h = 0.1
    t = -0.7 + h * np.arange(23)
    d = five_point_second_derivative(_poly(coeffs, t), h)
    assert np.allclose(d, _dpoly(coeffs, t, 2), rtol=0, atol=1e-9)


def test_first_derivative_is_not_exact_for_degree_5():
    # Sanity check that the test above is not vacuous: x^5 has a nonzero O(h^4) error.
    h = 0.1
    t = h * np.arange(20)
    d = five_point_derivative(t**5, h)
    assert np.max(np.abs(d - 5 * t**4)) > 1e-6


def _observed_order(deriv, exact, part):
    # sin(2t) on [0.3, 2.3]: no derivative of order 5-7 vanishes at either end, so the leading
    # h^4 term dominates already at these steps; smaller steps would let round-off (eps / h^2
    # for the second derivative) spoil the measured order.
    errs = []
    for h in (0.02, 0.01, 0.005):
        t = 0.3 + h * np.arange(int(round(2.0 / h)) + 1)
        e = np.abs(deriv(np.sin(2.0 * t), h) - exact(t))
        errs.append(e[part].max())
    return [math.log2(errs[i] / errs[i + 1]) for i in range(len(errs) - 1)]


_D1 = lambda t: 2.0 * np.cos(2.0 * t)  # noqa: E731
_D2 = lambda t: -4.0 * np.sin(2.0 * t)  # noqa: E731


@pytest.mark.parametrize("deriv, exact", [(five_point_derivative, _D1),
                                          (five_point_second_derivative, _D2)])
@pytest.mark.parametrize("part", [slice(2, -2), slice(0, 2), slice(-2, None), slice(None)],
                         ids=["interior", "start", "end", "all"])
def test_error_order_is_four(deriv, exact, part):
    orders = _observed_order(deriv, exact, part)
    for p in orders:
        assert 3.5 <= p <= 4.5, orders


def test_derivative_keeps_length_and_rejects_short_or_bad_input():
    assert five_point_derivative(np.arange(5.0), 1.0).shape == (5,)
    assert five_point_second_derivative(np.arange(6.0), 1.0).shape == (6,)
    for call, n in ((five_point_derivative, 4), (five_point_second_derivative, 5)):
        with pytest.raises(StudioError, match="at least"):
            call(np.arange(float(n)), 1.0)
    with pytest.raises(StudioError, match="h must be"):
        five_point_derivative(np.arange(10.0), 0.0)
    with pytest.raises(StudioError, match="NaN"):
        five_point_derivative(np.array([0, 1, np.nan, 3, 4, 5.0]), 1.0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=5, max_size=5),
       st.floats(1e-3, 1.0))
def test_first_derivative_exact_for_random_quartics(coeffs, h):
    t = h * np.arange(12)
    x = _poly(coeffs, t)
    d = five_point_derivative(x, h)
    scale = max(1.0, float(np.max(np.abs(x)))) / h
    assert np.allclose(d, _dpoly(coeffs, t, 1), rtol=0, atol=1e-10 * scale)


def test_thesis_feedforward_derivatives_on_dsp_reference():
    # The thesis' DSP reference 1e-4 sin(pi t / 4): derivatives to about h^4 accuracy.
    h = 1e-3
    t = time_grid(8.0, h)
    x = sine(t, 1e-4, 0.125)
    w = np.pi / 4
    assert np.allclose(five_point_derivative(x, h), 1e-4 * w * np.cos(w * t), rtol=0, atol=1e-12)
    assert np.allclose(five_point_second_derivative(x, h), -1e-4 * w**2 * np.sin(w * t),
                       rtol=0, atol=1e-9)
