"""Every hysteresis family, with and without creep, fitted to one measured record: the model table.

:func:`model_table` answers the practitioner's first question about a new stage, "which model
should I design on?", with numbers: each family (first- and second-order Dahl, voltage-driven
Bouc-Wen, Prandtl-Ishlinskii) is fitted by output-error least squares to the same training window
and scored on a later validation window, once without creep and once with a sum of first-order
creep modes a decade apart (:class:`~studio.models.creep.Creep`).  The table holds validation
RMS, the fitted values, and which model wins by how much; nothing in it is set by hand for a
particular record.

The stage around the hysteresis is the one a slow record determines (see
:func:`studio.identify.parameters.quasi_static_mechanics`): ``K`` held at a nominal value (only
ratios to it matter), ``M, D`` quasi-static with ``D`` fitted (the displacement lags the voltage),
``T`` fitted, starting from the record's static gain.  Each family starts from its own
:meth:`~studio.models.hysteresis.Hysteresis.start_values` scaled to the record, refined by the
equation-error fit.  The creep variant starts from the family's fit without creep and creep gains
of zero (fitted non-negative), so it is never worse on the training window than its parent; its
time constants are held (a few seconds of record do not determine them).

A candidate may carry a structural mode (``mode_start``, e.g. from
:func:`studio.identify.frf.locate_mode` on a multisine record): the mode sits between the
actuator and the measured position, starts from the given frequency and damping ratio, and both
are fitted with the rest.
"""

from __future__ import annotations

import math
import time

import numpy as np

from studio.errors import StudioError
from studio.identify.data import record_slice
from studio.identify.lsq import LeastSquares
from studio.identify.parameters import quasi_static_mechanics
from studio.models.hysteresis import hysteresis_class
from studio.models.plant import LinearParams
from studio.models.prandtl_ishlinskii import pi_weight_names

__all__ = ["FAMILIES", "CREEP_TIME_CONSTANTS_S", "MODE_FIT", "stage_problem_dict", "fit_family",
           "split_windows", "model_table"]

#: hysteresis family -> the parameters fitted with ``D`` and ``T`` (the others keep their start)
FAMILIES = {
    "dahl1": ["sigma_N_per_m", "fc_N"],
    "dahl2": ["a1_per_m", "a2_per_m2", "b1_N_per_m"],
    "bouc-wen": ["alpha_d_m_per_V", "beta_per_V", "gamma_per_V", "n_exp"],
    "prandtl-ishlinskii": pi_weight_names(8),
}

#: the structural mode's parameters a candidate with a mode fits
MODE_FIT = ["mode_frequency_Hz", "mode_damping_ratio"]

#: time constants of the creep modes, s: a decade apart, from below the sample-to-sample lag of
#: a 1 Hz record to beyond its few seconds
CREEP_TIME_CONSTANTS_S = (0.1, 1.0, 10.0)

#: nominal stiffness, N/m (only the ratios T/K, Fh/K reach the displacement)
NOMINAL_K_N_PER_M = 1e5
#: the lag of the quasi-static mechanics' slower pole at the start, s
START_LAG_S = 1e-3


def static_gain_m_per_V(record) -> float:
    """Least-squares slope of displacement against voltage (with an offset), m/V."""
    u = np.asarray(record.u, dtype=float)
    A = np.column_stack([u, np.ones_like(u)])
    slope = float(np.linalg.lstsq(A, np.asarray(record.x_m, dtype=float), rcond=None)[0][0])
    if not (math.isfinite(slope) and slope > 0):
        raise StudioError(f"the record's displacement does not rise with the voltage (static "
                          f"gain {slope:.3g} m/V); check the sign of its columns", "record")
    return slope


def stage_problem_dict(record, model: str, hysteresis: dict | None = None,
                       linear: dict | None = None, creep: dict | None = None,
                       mode: dict | None = None) -> dict:
    """A problem-file table for fitting ``model`` to ``record``.

    Parameters
    ----------
    record : Record
        Sets the sampling period, the static gain and the scale of the start values.
    model : str
        Hysteresis model (a key of :data:`FAMILIES`).
    hysteresis : dict, optional
        The model's parameter values (default: its start values scaled to the record).
    linear : dict, optional
        ``mass_kg``, ``damping_Ns_per_m``, ``stiffness_N_per_m``, ``gain_N_per_V`` (default:
        quasi-static mechanics and the record's static gain).
    creep : dict, optional
        A ``[creep]`` table.
    mode : dict, optional
        A ``[mode]`` table (``frequency_Hz``, ``damping_ratio``).
    """
    if linear is None:
        K = NOMINAL_K_N_PER_M
        qs = quasi_static_mechanics(K, START_LAG_S)
        linear = {"mass_kg": qs["M_kg"], "damping_Ns_per_m": qs["D_Ns_per_m"],
                  "stiffness_N_per_m": K, "gain_N_per_V": static_gain_m_per_V(record) * K}
    if hysteresis is None:
        lin = LinearParams(linear["mass_kg"], linear["damping_Ns_per_m"],
                           linear["stiffness_N_per_m"], linear["gain_N_per_V"])
        stroke = max(float(np.ptp(record.x_m)), 1e-12)
        u_range = max(float(np.ptp(record.u)), 1e-12)
        hysteresis = hysteresis_class(model).start_values(lin, stroke, u_range)
        if model == "prandtl-ishlinskii":
            hysteresis = dict(hysteresis, n_operators=len(FAMILIES[model]))
    Ts = float(np.median(np.diff(record.t_s)))
    out = {"name": "record-fit", "seed": 0, "plant": dict(linear),
           "hysteresis": {"model": model, **hysteresis},
           "reference": {"signal": "sine", "amplitude_m": float(np.ptp(record.x_m)) / 4,
                         "frequency_Hz": 1.0, "duration_s": 1.0},
           "control": {"period_s": Ts}}
    if creep:
        out["creep"] = dict(creep)
    if mode:
        out["mode"] = dict(mode)
    return out


def _split(params: dict, model: str) -> tuple[dict, dict]:
    """Fitted plant parameters -> the problem's ``[plant]`` and ``[hysteresis]`` tables."""
    linear = {"mass_kg": params["M_kg"], "damping_Ns_per_m": params["D_Ns_per_m"],
              "stiffness_N_per_m": params["K_N_per_m"], "gain_N_per_V": params["T_N_per_V"]}
    hyst = {k: params[k] for k in hysteresis_class(model)({k: v for k, v in params.items()
                                                           if not k.startswith(("creep_",
                                                                                "mode_"))
                                                           }).param_names}
    if model == "prandtl-ishlinskii":
        hyst["n_operators"] = len([k for k in hyst if k.startswith("w")])
    return linear, hyst


def fit_family(train, validation, model: str, creep: bool, *, start: dict | None = None,
               skip_s: float = 1.0, max_iter: int = 40, substeps: int | None = 3,
               mode_start: dict | None = None):
    """Fit one family (optionally with creep, with a structural mode) to ``train`` and score it
    on ``validation``.

    Parameters
    ----------
    train, validation : Record
        Training and validation records (the initial state and the sensor offset are estimated
        on each).
    model : str
        A key of :data:`FAMILIES`.
    creep : bool
        Add creep modes at :data:`CREEP_TIME_CONSTANTS_S` and fit their gains.
    start : dict, optional
        Plant parameters (``M_kg`` ... and the hysteresis values) to start from, e.g. the fit
        without creep; default the family's start values.
    skip_s : float
        Seconds at the start of each window left out of the cost (the initial transient), s.
    max_iter : int
        Most residual evaluations.
    substeps : int, optional
        Sub-steps per sample of the fit's simulation; with a mode at least
        :func:`~studio.identify.parameters.mode_substeps` at its start frequency.
    mode_start : dict, optional
        ``mode_frequency_Hz``, ``mode_damping_ratio``: add a structural mode starting there
        and fit both (:data:`MODE_FIT`) with the rest.  Without it the candidate has the mode
        of ``start`` when that names one (the fit of the same family with its mode), else none.

    Returns
    -------
    IdentResult
    """
    from studio.identify.parameters import mode_substeps
    from studio.problem import parse_problem

    if model not in FAMILIES:
        raise StudioError(f"unknown model family {model!r}; choose one of {list(FAMILIES)}",
                          "model")
    creep_table = None
    if creep:
        n = len(CREEP_TIME_CONSTANTS_S)
        creep_table = {"model": "modes", "gains": [0.0] * n,
                       "time_constants_s": list(CREEP_TIME_CONSTANTS_S)}
    if mode_start is None and start is not None and all(k in start for k in MODE_FIT):
        mode_start = {k: start[k] for k in MODE_FIT}
    mode_table = None
    if mode_start is not None:
        missing = [k for k in MODE_FIT if k not in mode_start]
        if missing:
            raise StudioError(f"mode_start lacks {missing}; give both {MODE_FIT}", "mode_start")
        mode_table = {"frequency_Hz": float(mode_start["mode_frequency_Hz"]),
                      "damping_ratio": float(mode_start["mode_damping_ratio"])}
    if start is None:
        table = stage_problem_dict(train, model, creep=creep_table, mode=mode_table)
        # the equation error regresses the actuator's equation on the measured position, which
        # with a mode is the mode's output (its acceleration near the resonance is the mode's):
        # a biased start, so a candidate with a mode starts from the family's start values
        how = "auto" if mode_table is None else "problem"
    else:
        linear, hyst = _split(start, model)
        table = stage_problem_dict(train, model, hysteresis=hyst, linear=linear,
                                   creep=creep_table, mode=mode_table)
        how = "problem"
    try:
        problem = parse_problem(table)
    except StudioError as exc:  # a mode start that is not a mode
        if mode_table is None:
            raise
        raise StudioError(exc.message, "mode_start") from None
    fit = ["D", "T"] + FAMILIES[model]
    if creep:
        fit += [f"creep_g{i}" for i in range(1, len(CREEP_TIME_CONSTANTS_S) + 1)]
    if mode_table is not None:
        fit += MODE_FIT
        if substeps is not None:
            substeps = max(int(substeps), mode_substeps(problem.plant(), train.Ts_s))
    est = LeastSquares(model=model, start=how, skip_s=skip_s, estimate_initial_state=True,
                       max_iter=max_iter, substeps=substeps)
    return est.fit(problem, train, fit=fit, validation=validation)


def split_windows(record, train_fraction: float = 0.55, skip_s: float = 1.0,
                  lead_s: float = 0.25) -> tuple[tuple[float, float], tuple[float, float]]:
    """Training and validation windows of a record, from its excitation onward.

    The windows start ``lead_s`` before the voltage first leaves rest (``|u|`` above 1 % of its
    largest value), so the fit sees the rest offset; training takes the first
    ``train_fraction`` of what follows; validation starts ``skip_s`` before training ends, so
    its scored part (after its own ``skip_s``) begins where the training ends and does not
    overlap it.

    Returns
    -------
    ((float, float), (float, float))
        Training and validation windows, s (record times).
    """
    t = np.asarray(record.t_s, dtype=float)
    u = np.abs(np.asarray(record.u, dtype=float))
    moving = np.flatnonzero(u > 0.01 * float(np.max(u)))
    if moving.size == 0:
        raise StudioError("the record's voltage never leaves rest; nothing to identify", "record")
    start = max(float(t[0]), float(t[moving[0]]) - lead_s)
    end = float(t[-1])
    split = start + train_fraction * (end - start)
    if split - start <= 2 * skip_s or end - split <= skip_s:
        raise StudioError(f"the record is too short ({end - start:.3g} s after its onset) for "
                          f"windows with {skip_s} s left out of each", "record")
    return (start, split), (split - skip_s, end)


def model_table(record, train_s: tuple[float, float], validation_s: tuple[float, float], *,
                models=tuple(FAMILIES), skip_s: float = 1.0, max_iter: int = 40,
                substeps: int | None = 3, progress=None, mode_start: dict | None = None) -> dict:
    """Fit every family with and without creep; rank them by validation RMS.

    Parameters
    ----------
    record : Record
        The measured record.
    train_s, validation_s : (float, float)
        Training and validation windows, s (record times; each window's first ``skip_s`` is
        not scored).
    models : sequence of str
        Families to fit (keys of :data:`FAMILIES`).
    skip_s, max_iter, substeps
        See :func:`fit_family`.
    progress : callable, optional
        Called with one line per finished fit.
    mode_start : dict, optional
        Give every candidate a structural mode starting there (see :func:`fit_family`); the
        rows then say ``"mode": True``.

    Returns
    -------
    dict
        ``rows`` (one per family and creep option: ``model``, ``creep``, ``n_fitted``,
        ``fit_rms_m``, ``validation_rms_m``, ``converged``, ``wall_s``, ``params``),
        ``best`` (the row with the lowest validation RMS), ``runner_up`` (the next row, which
        may be the same family with or without creep), ``best_other_family`` (the best row of
        another family), ``margin`` (that row's validation RMS over the best's, minus one) and
        ``summary`` (one line).
    """
    train = record_slice(record, *train_s)
    valid = record_slice(record, *validation_s)
    rows = []
    for model in models:
        parent = None
        for creep in (False, True):
            t0 = time.perf_counter()
            r = fit_family(train, valid, model, creep, start=parent, skip_s=skip_s,
                           max_iter=max_iter, substeps=substeps, mode_start=mode_start)
            if not creep:
                parent = r.params
            row = {"model": model, "creep": creep, "n_fitted": len(r.fitted),
                   "fit_rms_m": r.fit_rms_m, "validation_rms_m": r.validation_rms_m,
                   "converged": bool(r.converged), "wall_s": time.perf_counter() - t0,
                   "params": {k: float(v) for k, v in r.params.items()}}
            if mode_start is not None:
                row["mode"] = True
            rows.append(row)
            if progress is not None:
                progress(f"{model}{' + creep' if creep else ''}: fit "
                         f"{r.fit_rms_m * 1e6:.4f} um, validation "
                         f"{r.validation_rms_m * 1e6:.4f} um ({row['wall_s']:.0f} s)")
    ranked = sorted(rows, key=lambda r: r["validation_rms_m"])
    best, runner = ranked[0], ranked[1] if len(ranked) > 1 else None
    # the runner-up of another family: "which family wins" is about the family, not about creep
    other = next((r for r in ranked if r["model"] != best["model"]), None)
    margin = other["validation_rms_m"] / best["validation_rms_m"] - 1.0 if other else None
    label = f"{best['model']}{' + creep' if best['creep'] else ''}"
    summary = (f"lowest validation RMS: {label} {best['validation_rms_m'] * 1e6:.4f} um"
               + (f", {margin * 100:.1f} % below the best other family ({other['model']}"
                  f"{' + creep' if other['creep'] else ''}, "
                  f"{other['validation_rms_m'] * 1e6:.4f} um)" if other else ""))
    return {"train_s": list(train_s), "validation_s": list(validation_s), "skip_s": skip_s,
            "creep_time_constants_s": list(CREEP_TIME_CONSTANTS_S), "rows": rows,
            "best": best, "runner_up": runner, "best_other_family": other,
            "margin": margin, "summary": summary}
