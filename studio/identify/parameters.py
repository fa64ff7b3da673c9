"""Parameters of an identification: names, the plant to fit, positivity, sub-steps.

The user names parameters as on the command line (``M``, ``mass_kg``, ``M_kg``, ``a1_per_m``);
:func:`resolve_fit` maps them to the plant's parameter names.  :func:`make_plant` gives the plant
to identify (the problem's, or with another hysteresis model started from that model's own
start values), :func:`default_substeps` the integrator sub-steps a record needs.
"""

from __future__ import annotations

import math

import numpy as np

from studio.errors import StudioError
from studio.models.hysteresis import hysteresis_class, make_hysteresis
from studio.models.plant import PLANT_PARAM_NAMES, LinearParams, Plant

__all__ = ["SHORT_NAMES", "resolve_fit", "default_fit", "default_hysteresis_params",
           "make_plant", "with_params", "quasi_static_mechanics", "default_substeps",
           "mode_substeps", "MODE_H_OMEGA"]


#: Short names accepted by ``--fit`` for the linear parameters.
SHORT_NAMES = {"M": "M_kg", "D": "D_Ns_per_m", "K": "K_N_per_m", "T": "T_N_per_V"}


def resolve_fit(names, param_names: list[str], where: str = "--fit") -> list[str]:
    """Map user names (``M``, ``mass_kg``, ``M_kg``, ``a1_per_m`` ...) to parameter names.

    Parameters
    ----------
    names : iterable of str or str
        Parameter names; a string is split at commas.
    param_names : list of str
        The plant's parameter names (``Plant.param_names``).
    where : str
        Named in the error message.

    Returns
    -------
    list of str
        Parameter names in the order of ``param_names`` (duplicates removed).

    Raises
    ------
    StudioError
        For an unknown or empty name, or an empty list.
    """
    from studio.models.plant import PLANT_KEYS

    if isinstance(names, str):
        names = names.split(",")
    out = []
    for raw in names:
        name = str(raw).strip()
        if not name:
            raise StudioError("empty parameter name; separate names with single commas, e.g. "
                              "M,D,K,T", where=where)
        full = SHORT_NAMES.get(name, PLANT_KEYS.get(name, name))
        if full not in param_names:
            raise StudioError(
                f"unknown parameter {name!r} for this model; choose from "
                f"{list(SHORT_NAMES)} or {param_names}", where=where)
        if full not in out:
            out.append(full)
    if not out:
        raise StudioError("no parameter to fit; name at least one, e.g. M,D,K,T", where=where)
    return [n for n in param_names if n in out]


def default_hysteresis_params(model: str, linear: LinearParams, record=None) -> dict:
    """Start values of a hysteresis model the problem does not hold, scaled to a record (the
    model's own :meth:`~studio.models.hysteresis.Hysteresis.start_values`; without a record a
    100 um stroke and a 100 V range).

    Raises
    ------
    StudioError
        An unknown model, or one without start values.
    """
    stroke, u_range = 100e-6, 100.0
    if record is not None:
        stroke = max(float(np.ptp(record.x_m)), 1e-12)
        u_range = max(float(np.ptp(record.u)), 1e-12)
    try:
        return hysteresis_class(model).start_values(linear, stroke, u_range)
    except (KeyError, NotImplementedError) as exc:
        raise StudioError(f"{str(exc).strip(chr(39))}; choose one of "
                          f"{', '.join(_with_start_values())}", "--model") from None


def _with_start_values() -> list[str]:
    """The hysteresis models that can start an identification on their own."""
    from studio.models.hysteresis import MODELS, Hysteresis

    return [n for n in MODELS if hysteresis_class(n).start_values.__func__
            is not Hysteresis.start_values.__func__]


def make_plant(problem_or_plant, model: str | None = None, record=None,
               sign_eps="problem") -> Plant:
    """The plant to identify: the problem's, possibly with another hysteresis model.

    Parameters
    ----------
    problem_or_plant : Problem or Plant
        A loaded problem or a ready plant.
    model : str, optional
        Hysteresis model name; None keeps the problem's (or the plant's).  A model other than the
        problem's starts from :func:`default_hysteresis_params`.
    record : Record, optional
        Scales the default hysteresis parameters.
    sign_eps : "problem", None or float
        The sign used by the hysteresis model: the problem's choice (exact or smoothed), None for
        the exact sign, or a smoothing width (m/s, or V/s for a voltage-driven model).

    Returns
    -------
    Plant
    """
    if isinstance(problem_or_plant, Plant):
        plant = problem_or_plant
        eps = plant.sign_eps if sign_eps == "problem" else sign_eps
        current = plant.hysteresis.name if plant.hysteresis is not None else "none"
        if model is None or model == current:
            return Plant(plant.linear, plant.hysteresis, sign_eps=eps, creep=plant.creep,
                         mode=plant.mode)
        hyst = make_hysteresis(model, default_hysteresis_params(model, plant.linear, record))
        return Plant(plant.linear, hyst, sign_eps=eps, creep=plant.creep, mode=plant.mode)
    problem = problem_or_plant
    base = problem.plant()
    eps = base.sign_eps if sign_eps == "problem" else sign_eps
    if model is None or model == problem.hysteresis_model:
        return problem.design_stage().plant(eps)
    try:
        hyst = make_hysteresis(model, default_hysteresis_params(model, problem.linear, record))
    except KeyError as exc:
        raise StudioError(str(exc).strip("'\""), "--model") from None
    design = problem.design_stage()
    return Plant(problem.linear, hyst, sign_eps=eps, creep=design.creep(),
                 mode=design.mode())


def with_params(plant: Plant, values: dict) -> Plant:
    """A copy of ``plant`` with some parameters replaced (names as ``Plant.param_names``)."""
    p = dict(zip(plant.param_names, plant.param_vector(values)))
    lin = LinearParams(**{k: p[k] for k in PLANT_PARAM_NAMES})
    hyst = None
    if plant.hysteresis is not None:
        hyst = type(plant.hysteresis)({k: p[k] for k in plant.hysteresis.param_names})
    creep = None
    if plant.creep is not None:
        creep = type(plant.creep).from_params({k: p[k] for k in plant.creep.param_names})
    mode = None
    if plant.mode is not None:
        mode = type(plant.mode)(p["mode_frequency_Hz"], p["mode_damping_ratio"])
    return Plant(lin, hyst, sign_eps=plant.sign_eps, creep=creep, mode=mode)


def quasi_static_mechanics(K_N_per_m: float, tau_s: float = 2e-4) -> dict:
    """Mass and damping that make the mechanics quasi-static (a lag of ``1.5 tau_s``).

    A real actuator's mechanics can be far faster than the sampling (the 5 kHz record of a piezo
    stack is quasi-static); the plant equation still needs ``M > 0``.  This places two real poles
    at ``1 / tau`` and ``2 / tau``: ``M = K tau^2 / 2``, ``D = 1.5 K tau``.

    Why not faster: the plant's integrator is exact for the linear part but couples the
    displacement-driven hysteretic force explicitly (predictor-corrector per sub-step).  When the
    mechanics settle within one sub-step and the hysteretic stiffness exceeds ``K`` (the real
    stage's Dahl fit does), that coupling is unstable; measured on the real record.  With the
    slower pole at ``1 / tau`` and sub-steps of ``tau / 4`` (see :class:`OutputError`) it is not,
    and the lag (0.3 ms at 2e-4 s, a 1.9 mrad phase at 1 Hz) is well below the fit errors.

    Parameters
    ----------
    K_N_per_m : float
        Stiffness, N/m.
    tau_s : float
        Time constant of the slower pole, s.

    Returns
    -------
    dict
        ``{"M_kg": ..., "D_Ns_per_m": ...}``.
    """
    return {"M_kg": K_N_per_m * tau_s ** 2 / 2.0, "D_Ns_per_m": 1.5 * K_N_per_m * tau_s}


#: sub-step times the structural mode's angular frequency, at most: the mode is driven by the
#: actuator's position taken linear over a sub-step, which errs by about ``(w h)^2 / 12`` at the
#: mode's frequency (measured against the FOH discretisation of the transfer function: 1.6 % at
#: ``w h = 0.44``, 0.1 % at 0.11); 0.1 keeps the error there below 1e-3
MODE_H_OMEGA = 0.1


def mode_substeps(plant: Plant, Ts_s: float) -> int:
    """Sub-steps per sample that resolve the plant's structural mode (1 without one): ``h w <=``
    :data:`MODE_H_OMEGA`."""
    if plant.mode is None:
        return 1
    w = 2.0 * math.pi * plant.mode.frequency_Hz
    return max(1, int(math.ceil(Ts_s * w / MODE_H_OMEGA - 1e-9)))


def default_substeps(plant: Plant, Ts_s: float) -> int:
    """Sub-steps per sample: the plant's own rule, at most a quarter of the slower pole's
    time constant (see :func:`quasi_static_mechanics` for why) and, with a structural mode,
    :func:`mode_substeps`."""
    slow = float(np.min(np.abs(plant.linear.poles_rad_per_s)))
    return max(plant.substeps_for(Ts_s), int(math.ceil(4.0 * Ts_s * slow - 1e-9)),
               mode_substeps(plant, Ts_s))


def default_fit(problem_or_plant, plant: Plant) -> list[str]:
    """The parameters to fit when none are named: the problem's ``[identification] fit``, else
    ``M, D, K, T``."""
    from studio.models.plant import PLANT_KEYS

    fit = ["M_kg", "D_Ns_per_m", "K_N_per_m", "T_N_per_V"]
    ident = getattr(problem_or_plant, "identification", None)
    if ident is not None and ident.fit:
        fit = [PLANT_KEYS.get(n, n) for n in ident.fit]
    return [n for n in fit if n in plant.param_names] or ["T_N_per_V"]
