"""The controller to export: its options, its design for a problem, its description in the C.

:func:`controller_options` maps ``--filter-order`` onto the constructor of the IMC family,
:func:`build` designs the named controller for a problem with user errors as one-line messages,
and :func:`describe` writes the text of the generated files' headers: what the controller is,
how to call it (units, timing, reference preview) and its parameters.  :func:`input_limit` is the
bound on the inputs beyond which the generated step rejects a sample (see
:mod:`studio.codegen.export`).
"""

from __future__ import annotations

import textwrap

from studio.controllers.base import Controller
from studio.controllers.registry import FILTER_ORDER
from studio.errors import StudioError

__all__ = ["INPUT_LIMIT_FACTOR", "build", "controller_options", "describe", "input_limit"]

#: Margin of :func:`input_limit` over the largest position the problem knows.
INPUT_LIMIT_FACTOR = 10.0


def controller_options(name: str, filter_order: int | None = None,
                       options: dict | None = None) -> dict:
    """Structural options of a controller, with ``filter_order`` mapped to its constructor.

    Parameters
    ----------
    name : str
        Controller name.
    filter_order : int, optional
        IMC filter order: ``filter_order`` of ``imc`` and ``mimc``; both ``setpoint_order`` and
        ``disturbance_order`` of ``imc2dof`` (unless it takes ``filter_order`` itself).
    options : dict, optional
        Options already chosen (e.g. from a parameters file); a different order there is an
        error rather than silently replaced.

    Returns
    -------
    dict
        The options to pass to :func:`studio.controllers.registry.make_controller`.

    Raises
    ------
    StudioError
        ``filter_order`` for a controller outside the IMC family, below 2, or in conflict with
        ``options``.
    """
    import inspect

    from studio.controllers.registry import controller_class

    opts = dict(options or {})
    if filter_order is None:
        return opts
    if name not in FILTER_ORDER:
        raise StudioError(f"--filter-order applies to {', '.join(FILTER_ORDER)}, not to '{name}'")
    if filter_order < 2:
        raise StudioError(f"--filter-order {filter_order} is below the plant's relative degree "
                          "(2): the IMC controller would be improper; use 2 or more")
    accepted = inspect.signature(controller_class(name).__init__).parameters
    keys = (["filter_order"] if "filter_order" in accepted
            else [k for k in ("setpoint_order", "disturbance_order") if k in accepted])
    for k in keys:
        if k in opts and int(opts[k]) != filter_order:
            raise StudioError(f"--filter-order {filter_order} contradicts {k}={opts[k]} of the "
                              "parameters file (its parameters were tuned for that order)")
        opts[k] = int(filter_order)
    return opts


def build(problem, name: str, params: dict | None = None, options: dict | None = None):
    """The named controller designed for ``problem``, with user errors as one-line messages.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem.
    name : str
        Controller name (see :mod:`studio.controllers.registry`).
    params : dict, optional
        Parameter overrides (names with units).
    options : dict, optional
        Structural options.

    Returns
    -------
    studio.controllers.base.Controller

    Raises
    ------
    StudioError
        Unknown controller, unknown parameter or option, or an infeasible design.
    """
    from studio.controllers.registry import build_controller

    try:
        return build_controller(problem, name, params, **(options or {}))
    except TypeError as exc:
        raise StudioError(f"controller '{name}': bad options {sorted(options or {})} ({exc})") \
            from None


def _format_value(v) -> str:
    return f"{v:.9g}" if isinstance(v, float) else str(v)


def describe(problem, controller: Controller, options: dict) -> str:
    """Text for the generated files' headers: what the controller is and how to call it.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem it was designed for.
    controller : studio.controllers.base.Controller
        The controller.
    options : dict
        Its structural options.

    Returns
    -------
    str
        Several lines: origin, interface (units, timing, preview), parameters.
    """
    P = controller.preview_samples
    delay = getattr(controller.context, "delay_samples", 0)
    paras = [f"Controller '{controller.name}' designed for problem '{problem.name}'"]
    if problem.description:
        paras.append(f"Problem: {problem.description}.")
    paras.append(
        f"Call the step once per period Ts = {problem.Ts_s:g} s with y_m, the position measured "
        f"at t_k in m; it returns the voltage at the actuator in V for [t_k, t_k + Ts), clamped "
        f"to [{problem.actuator.u_min_V:g}, {problem.actuator.u_max_V:g}] V.  The design assumes "
        f"a computation delay of {delay} sample(s): the voltage computed from y(t_k) acts from "
        f"t_(k+{delay}).")
    if P > 0:
        paras.append(
            f"Reference preview: pass r_m = r(t_{{k+{P}}}), the reference {P} samples ahead of "
            "the measurement (the trajectory is known in advance).  The module keeps the last "
            "reference samples in its state and computes the reference velocity and "
            "acceleration online (five-point formulas), so there is no table of derivatives and "
            "no limit on the trajectory's length, and this code is the very function that was "
            "simulated and tuned.  The initial state is that of a stage at rest with the "
            "reference at 0.")
    else:
        paras.append("Pass r_m = r(t_k), the reference at the measurement's instant.")
    if options:
        paras.append("Options: " + ", ".join(f"{k}={v}" for k, v in options.items()) + ".")
    lines: list[str] = []
    for para in paras:
        lines += textwrap.wrap(para, width=92) + [""]
    lines.append("Parameters (SI, fixed at export):")
    lines += [f"  {k} = {_format_value(v)}" for k, v in controller.params.items()]
    return "\n".join(lines)



def input_limit(problem) -> tuple[float, str]:
    """Largest ``|r_m|``, ``|y_m|`` in m the exported step accepts, and why, for the header.

    The bound is :data:`INPUT_LIMIT_FACTOR` times the largest magnitude among the sensor's range
    and the problem's reference.  A working sensor cannot read beyond its range (its ADC clips)
    and no reference beyond it can be tracked or checked, so a larger sample is a fault; the
    factor leaves room for another trajectory or a re-zeroed sensor without a new export, and
    keeps the controllers' arithmetic (differences over ``Ts^2``, squares of positions) decades
    away from overflow, in single precision too.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem (sensor range, reference).

    Returns
    -------
    limit_m : float
        The bound, m.
    reason : str
        One sentence on how it was derived, for the generated header.
    """
    import numpy as np

    s = problem.sensor
    ref_m = float(np.max(np.abs(problem.reference_m()), initial=0.0))
    largest_m = max(abs(s.range_min_m), abs(s.range_max_m), ref_m)
    limit_m = INPUT_LIMIT_FACTOR * largest_m
    reason = (f"{INPUT_LIMIT_FACTOR:g} times the largest position of problem '{problem.name}' "
              f"(sensor range [{s.range_min_m:g}, {s.range_max_m:g}] m, reference peak "
              f"{ref_m:g} m): a working sensor reads nothing beyond its range, and the margin "
              "keeps the controller's arithmetic far from overflow.")
    return limit_m, reason
