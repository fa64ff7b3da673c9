"""The report's last-period rows (studio.report.build): the RMS over the horizon's last
reference period, read off the series, and the repetitive tuner's steady state."""

from __future__ import annotations

import numpy as np

from studio.report.build import _last_period_rows, _period_samples


def _results(signal: str, options: dict, Ts_s: float, n: int) -> dict:
    return {"problem": {"spec": {"Ts_s": Ts_s, "reference": {"signal": signal,
                                                             "options": options}},
                        "derived": {"n_samples": n}}}


def test_the_last_period_rms_is_that_of_the_series_last_samples():
    Ts, f = 1e-3, 10.0  # 100 samples per period
    n = 350
    res = _results("triangle", {"amplitude_m": 1e-6, "frequency_Hz": f}, Ts, n)
    assert _period_samples(res) == 100
    rng = np.random.default_rng(1)
    t = np.arange(n) * Ts
    r = np.sin(2 * np.pi * f * t) * 1e-6
    nominal = {"t_s": t, "r_m": r, "x_m": r + 1e-9 * rng.standard_normal(n)}
    worst = {"t_s": t, "r_m": r, "x_m": r + 3e-9 * rng.standard_normal(n)}
    c = {"timeseries": {"nominal": "a", "worst": "b"}, "tune": {"extra": {}}}
    rows = _last_period_rows(res, c, {"a": nominal, "b": worst})
    assert len(rows) == 1
    want = [np.sqrt(np.mean((s["r_m"][-100:] - s["x_m"][-100:]) ** 2)) * 1e9
            for s in (nominal, worst)]
    got = [float(v) for v in rows[0][1].split(" nm")[0].split(" / ")]
    assert np.allclose(got, want, rtol=1e-3)
    # the repetitive tuner's steady state is stated with its period count
    c["tune"]["extra"] = {"rc": {"steady_periods": 12, "steady_settled": True,
                                 "worst_last_period_rms_m": 2.8e-9,
                                 "nominal_last_period_rms_m": 2.6e-9}}
    rows = _last_period_rows(res, c, {"a": nominal, "b": worst})
    assert "12 periods" in rows[1][1] and "2.8 / 2.6 nm" in rows[1][1]


def test_no_row_for_an_aperiodic_or_too_short_reference():
    assert _period_samples(_results("staircase", {"levels_m": [0.0, 1e-6],
                                                  "step_duration_s": 0.1}, 1e-3, 400)) is None
    # one and a half periods: no "last period" once learned
    assert _period_samples(_results("triangle", {"amplitude_m": 1e-6, "frequency_Hz": 10.0},
                                    1e-3, 150)) is None
