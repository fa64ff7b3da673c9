"""Figures of the report, as PNG bytes, from plain arrays.

Every function takes the numbers that ``results.json`` and the series files of a report hold (SI
units) and returns a PNG, so each figure can be re-derived from the report's outputs.  Figures
are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas, never through
``pyplot``: no global state, no display needed.  Axes show micrometres, nanometres and volts,
the units a reader of the thesis' Fig. 39-52 expects.
"""

from __future__ import annotations

import io

import numpy as np

#: figure size (in) and resolution (dots per inch) of every figure
SIZE_IN = (7.0, 3.3)
DPI = 110


def _figure(size=SIZE_IN, bottom=0.15):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    # Fixed margins instead of a layout engine: constrained layout costs more than the drawing
    # itself, and every figure of a kind has the same labels anyway.
    fig.subplots_adjust(left=0.12, right=0.97, top=0.9, bottom=bottom)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    # No "Software" metadata: the bytes then depend on the drawing only.
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def hysteresis_loop(u_V, x_m, title: str) -> bytes:
    """The u-x loop: position (um) against the voltage at the actuator (V).

    Parameters
    ----------
    u_V : array_like
        Voltage at the actuator, V.
    x_m : array_like
        Position, m.
    title : str
        Figure title.
    """
    fig = _figure((5.0, 3.8), bottom=0.13)
    fig.subplots_adjust(left=0.15)
    ax = fig.add_subplot()
    ax.plot(np.asarray(u_V, float), 1e6 * np.asarray(x_m, float), lw=0.8)
    ax.set_xlabel("u (V)")
    ax.set_ylabel("x (um)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    return _png(fig)


def tracking(t_s, r_m, x_m, title: str) -> bytes:
    """Set-point tracking: reference and position (um) against time (s)."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(t_s, 1e6 * np.asarray(r_m, float), lw=1.2, label="reference r")
    ax.plot(t_s, 1e6 * np.asarray(x_m, float), lw=0.8, ls="--", label="position x")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("position (um)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, alpha=0.3)
    return _png(fig)


def tracking_error(t_s, e_m, title: str) -> bytes:
    """Tracking error ``e = r - x`` (nm) against time (s)."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(t_s, 1e9 * np.asarray(e_m, float), lw=0.7, color="C3")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("e = r - x (nm)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    return _png(fig)


def _db(mag) -> np.ndarray:
    m = np.asarray([np.nan if v is None else v for v in mag], float)
    with np.errstate(divide="ignore", invalid="ignore"):
        # |T| = 0 exactly for a loop without feedback: show it at the floor of the axis.
        return 20.0 * np.log10(np.maximum(m, 1e-12))


def sensitivity(f_Hz, S_mag, T_mag, title: str) -> bytes:
    """``|S|`` and ``|T|`` (dB) against frequency (Hz, logarithmic) up to the Nyquist frequency."""
    fig = _figure()
    ax = fig.add_subplot()
    f = np.asarray(f_Hz, float)
    s, t = _db(S_mag), _db(T_mag)
    ax.semilogx(f, s, lw=1.0, label="|S| sensitivity")
    ax.semilogx(f, t, lw=1.0, ls="--", label="|T| complementary")
    finite = np.concatenate([s[np.isfinite(s)], t[np.isfinite(t)]])
    if finite.size:
        lo = max(float(np.min(finite)), -120.0)
        hi = float(np.max(finite))
        ax.set_ylim(lo - 5.0, hi + 5.0)
    ax.set_xlabel("f (Hz)")
    ax.set_ylabel("magnitude (dB)")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize="small")
    ax.grid(True, which="both", alpha=0.3)
    return _png(fig)


def frf(f_Hz, G_data, G_model, title: str) -> bytes:
    """Magnitude (dB re 1 m/V) and phase (deg) of a record's FRF at its lines (markers) and of a
    model's (line), against frequency (Hz, logarithmic)."""
    fig = _figure(bottom=0.17)
    ax, ph = fig.subplots(2, 1, sharex=True)
    f = np.asarray(f_Hz, float)
    for G, style, label in ((np.asarray(G_data), dict(ls="", marker=".", ms=3), "record"),
                            (np.asarray(G_model), dict(lw=1.0), "identified model")):
        ax.semilogx(f, _db(np.abs(G)), label=label, **style)
        ph.semilogx(f, np.degrees(np.unwrap(np.angle(G))), **style)
    ax.set_ylabel("|G| (dB re 1 m/V)")
    ph.set_ylabel("phase (deg)")
    ph.set_xlabel("f (Hz)")
    ax.set_title(title)
    ax.legend(loc="lower left", fontsize="small")
    for a in (ax, ph):
        a.grid(True, which="both", alpha=0.3)
    return _png(fig)


def convergence(histories: dict, title: str = "Identification: convergence") -> bytes:
    """Best fit RMS (m, logarithmic) against model evaluations, one line per method.

    Parameters
    ----------
    histories : dict
        Label -> list of ``[evaluations, best_rms_m]`` rows.
    """
    fig = _figure()
    ax = fig.add_subplot()
    for label, rows in histories.items():
        arr = np.asarray([[np.nan if v is None else v for v in r] for r in rows], float)
        if arr.size == 0:
            continue
        ok = np.isfinite(arr[:, 1]) & (arr[:, 1] > 0)
        ax.semilogy(arr[ok, 0], arr[ok, 1], marker=".", ms=3, lw=1.0, label=label)
    ax.set_xlabel("model evaluations")
    ax.set_ylabel("best fit RMS (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, which="both", alpha=0.3)
    return _png(fig)


def identification_fit(t_s, x_meas_m, models: dict, title: str) -> bytes:
    """Measured displacement and model outputs (um, top) and their residuals (nm, bottom).

    Parameters
    ----------
    t_s : array_like
        Time, s.
    x_meas_m : array_like
        Measured displacement, m.
    models : dict
        Label -> simulated displacement (m) of an estimated model.
    """
    fig = _figure((7.0, 4.6), bottom=0.11)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    fig.subplots_adjust(hspace=0.12, top=0.93)
    xm = np.asarray(x_meas_m, float)
    ax1.plot(t_s, 1e6 * xm, lw=1.2, color="k", label="measured")
    for i, (label, x) in enumerate(models.items()):
        x = np.asarray(x, float)
        ax1.plot(t_s, 1e6 * x, lw=0.8, ls="--", color=f"C{i}", label=label)
        ax2.plot(t_s, 1e9 * (x - xm), lw=0.6, color=f"C{i}", label=label)
    ax1.set_ylabel("x (um)")
    ax1.set_title(title)
    ax1.legend(loc="upper right", fontsize="small")
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("model - measured (nm)")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    return _png(fig)


def comparison(rows: list[dict], title: str = "RMS tracking error: studio and thesis") -> bytes:
    """Bars of the nominal and worst-case RMS error (m, logarithmic) beside the thesis' values.

    Parameters
    ----------
    rows : list of dict
        :meth:`studio.tune.compare.Comparison.rows` entries.
    """
    fig = _figure((7.0, 3.6), bottom=0.1)
    ax = fig.add_subplot()
    names = [r["controller"] for r in rows]
    x = np.arange(len(names))
    w = 0.2

    def col(key):
        return np.asarray([np.nan if r.get(key) is None else r[key] for r in rows], float)

    ax.bar(x - 1.5 * w, col("rms_m"), w, label="studio, nominal")
    ax.bar(x - 0.5 * w, col("worst_rms_m"), w, label="studio, worst under variation")
    ax.bar(x + 0.5 * w, col("thesis_rms_m"), w, label="thesis, nominal")
    ax.bar(x + 1.5 * w, col("thesis_var_rms_m"), w, label="thesis, under +-2 %")
    ax.set_yscale("log")
    ax.set_xticks(x, names)
    ax.set_ylabel("RMS error (m)")
    ax.set_title(title)
    ax.legend(fontsize="x-small", ncols=2)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    return _png(fig)


def learning_convergence(rms_m_per_trial, labels, title: str = "Learning: convergence") -> bytes:
    """RMS tracking error (nm, logarithmic) against the trial, one line per scenario.

    Parameters
    ----------
    rms_m_per_trial : array_like, shape (trials + 1, S)
        RMS of ``x - r`` over the horizon after every trial (row 0: the starting table), m.
    labels : sequence of str
        One label per scenario (column).
    title : str
        Figure title.
    """
    rms = np.asarray([[np.nan if v is None else v for v in row] for row in rms_m_per_trial],
                     float)
    fig = _figure()
    fig.subplots_adjust(right=0.78)
    ax = fig.add_subplot()
    trials = np.arange(rms.shape[0])
    for i, label in enumerate(labels):
        ok = np.isfinite(rms[:, i]) & (rms[:, i] > 0)
        ax.semilogy(trials[ok], 1e9 * rms[ok, i], marker=".", ms=3,
                    lw=1.6 if i == 0 else 0.8, color="k" if i == 0 else f"C{i % 10}",
                    label=label)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("RMS error (nm)")
    ax.set_title(title)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="x-small")
    ax.grid(True, which="both", alpha=0.3)
    return _png(fig)


def wave_table(t_s, table_V, r_m, title: str) -> bytes:
    """A voltage table (V, left axis) and the reference (um, right axis) against time (s).

    Parameters
    ----------
    t_s : array_like
        Time, s.
    table_V : array_like
        The table's command at every sample, V.
    r_m : array_like
        Reference position, m.
    title : str
        Figure title.
    """
    fig = _figure()
    fig.subplots_adjust(right=0.88)
    ax = fig.add_subplot()
    ax.plot(t_s, np.asarray(table_V, float), lw=0.9, color="C0", label="table v (V)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("table voltage (V)", color="C0")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(t_s, 1e6 * np.asarray(r_m, float), lw=0.9, ls="--", color="C1",
             label="reference r (um)")
    ax2.set_ylabel("reference (um)", color="C1")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize="small")
    return _png(fig)
