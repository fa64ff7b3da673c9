"""Tests of studio.metrics: RMS, peak-to-peak, percentages, loop area, settling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from studio.errors import StudioError
from studio.metrics import (
    TrackingMetrics,
    loop_area,
    peak_to_peak,
    rms,
    settling_window,
    tracking_metrics,
)
from studio.signals import rectified_sine, time_grid


def test_rms_and_peak_to_peak_on_known_arrays():
    assert rms([3.0, -3.0, 3.0, -3.0]) == 3.0
    assert math.isclose(rms([1.0, 2.0, 3.0]), math.sqrt(14.0 / 3.0))
    assert peak_to_peak([1.0, -2.0, 0.5]) == 3.0
    assert peak_to_peak([5.0]) == 0.0
    t = np.arange(1000) / 1000.0
    assert math.isclose(rms(2.0 * np.sin(2 * np.pi * t)), 2.0 / math.sqrt(2.0), rel_tol=1e-12)


@pytest.mark.parametrize("a, b", [(1.0, 1.0), (150.0, 19.7e-6), (2.0, 0.5)])
def test_loop_area_of_ellipse(a, b):
    th = np.linspace(0.0, 2 * np.pi, 4001)[:-1]
    u, x = a * np.cos(th), b * np.sin(th)
    # A polygon inscribed in the ellipse: n/2 sin(2 pi/n) a b, within 1e-6 of pi a b here.
    assert math.isclose(loop_area(u, x), math.pi * a * b, rel_tol=1e-6)
    # Absolute area: the sense of traversal does not matter.
    assert math.isclose(loop_area(u[::-1], x[::-1]), math.pi * a * b, rel_tol=1e-6)


def test_loop_area_is_offset_invariant_and_zero_for_a_line():
    th = np.linspace(0.0, 2 * np.pi, 2001)
    u, x = 3.0 * np.cos(th), 2e-6 * np.sin(th)
    ref = loop_area(u, x)
    assert math.isclose(loop_area(u + 1e3, x - 1.68e-6), ref, rel_tol=1e-9)
    s = np.linspace(0.0, 1.0, 50)
    assert loop_area(np.r_[s, s[::-1]], 2e-6 * np.r_[s, s[::-1]]) == pytest.approx(0.0, abs=1e-18)
    assert loop_area([0.0, 1.0], [0.0, 1.0]) == 0.0


def test_tracking_metrics_rectified_sine_percentages():
    t = time_grid(10.0, 0.01)
    r = rectified_sine(t)
    e = 1e-6 * np.sin(2 * np.pi * 3 * t)  # known error: RMS 1/sqrt(2) um, p-p 2 um
    m = tracking_metrics(t, r, r - e)
    assert isinstance(m, TrackingMetrics)
    assert math.isclose(m.amplitude_m, 100e-6, rel_tol=1e-12)
    assert math.isclose(m.rms_m, 1e-6 / math.sqrt(2), rel_tol=1e-3)
    assert math.isclose(m.pp_m, 2e-6, rel_tol=1e-3)
    assert math.isclose(m.max_abs_m, 1e-6, rel_tol=1e-3)
    assert math.isclose(m.rms_pct, 100 * m.rms_m / 100e-6, rel_tol=1e-12)
    assert math.isclose(m.pp_pct, 2.0, rel_tol=1e-3)
    assert m.loop_area_Vm is None
    d = m.to_dict()
    assert set(d) >= {"rms_m", "pp_m", "max_abs_m", "rms_pct", "pp_pct", "loop_area_Vm"}
    assert d["rms_m"] == m.rms_m


def test_tracking_metrics_error_sign_and_window():
    t = time_grid(2.0, 0.01)
    r = np.sin(np.pi * t)
    x = r.copy()
    x[t < 0.5] += 1.0  # a transient, excluded by the window
    x[t >= 0.5] -= 0.1  # e = r - x = +0.1 afterwards
    m = tracking_metrics(t, r, x, t_start_s=0.5)
    assert m.t_start_s == 0.5 and m.n_samples == 151
    assert math.isclose(m.rms_m, 0.1, rel_tol=1e-12)
    assert m.pp_m == pytest.approx(0.0, abs=1e-15)


def test_tracking_metrics_loop_area_over_last_period():
    t = time_grid(3.0, 1e-3)
    u = 50.0 * np.cos(2 * np.pi * t)
    x = 10e-6 * np.sin(2 * np.pi * t)
    m = tracking_metrics(t, x, x, u_V=u, period_s=1.0)
    assert math.isclose(m.loop_area_Vm, math.pi * 50.0 * 10e-6, rel_tol=1e-5)
    with pytest.raises(StudioError, match="shorter than one period"):
        tracking_metrics(t, x, x, u_V=u, period_s=1.0, t_start_s=2.5)


def test_tracking_metrics_constant_reference_has_no_percentage():
    t = time_grid(1.0, 0.1)
    m = tracking_metrics(t, np.zeros_like(t), 1e-9 * np.ones_like(t))
    assert m.rms_pct is None and m.pp_pct is None


@pytest.mark.parametrize("case", ["length", "nan_r", "nan_u", "window", "unsorted"])
def test_tracking_metrics_errors(case):
    t = time_grid(1.0, 0.1)
    r = np.sin(t)
    x = r.copy()
    kwargs = {}
    if case == "length":
        x = x[:-1]
    elif case == "nan_r":
        r = r.copy()
        r[3] = np.nan
    elif case == "nan_u":
        kwargs["u_V"] = np.where(t > 0.5, np.inf, 0.0)
    elif case == "window":
        kwargs["t_start_s"] = 5.0
    elif case == "unsorted":
        t = t[::-1].copy()
    with pytest.raises(StudioError) as err:
        tracking_metrics(t, r, x, **kwargs)
    assert "\n" not in str(err.value)


def test_settling_window():
    t = np.arange(10.0)
    e = np.array([5, 3, 2, 0.5, 1.5, 0.5, 0.2, 0.1, 0.0, 0.0])
    assert settling_window(t, e, 1.0) == 5.0
    assert settling_window(t, e, 10.0) == 0.0
    assert settling_window(t, np.r_[e[:-1], 2.0], 1.0) is None
    with pytest.raises(StudioError):
        settling_window(t, e[:-1], 1.0)
    with pytest.raises(StudioError):
        settling_window(t, e, 0.0)


def test_helpers_reject_nan_and_mismatch():
    with pytest.raises(StudioError, match="NaN"):
        rms([1.0, np.nan])
    with pytest.raises(StudioError, match="length"):
        loop_area([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(StudioError, match="empty"):
        peak_to_peak([])
