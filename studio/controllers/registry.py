"""Controllers by name, for problem files, the command line and the tuner.

Each entry of :data:`CONTROLLERS` names the module and class of a controller; modules are imported
only when the controller is made, so a controller family that is missing (or fails to import)
only affects its own names.
"""

from __future__ import annotations

import importlib

from studio.controllers.base import ControlContext, Controller
from studio.errors import DesignError

#: Controller name -> ``(module, class)``.
CONTROLLERS: dict[str, tuple[str, str]] = {
    "open-loop": ("studio.controllers.open_loop", "OpenLoopVoltage"),
    "static-inverse": ("studio.controllers.open_loop", "StaticInverse"),
    "ff": ("studio.controllers.feedforward", "FeedForward"),
    "ff-pid": ("studio.controllers.pid", "FeedForwardPID"),
    "pid": ("studio.controllers.pid", "PID"),
    "imc": ("studio.controllers.imc", "IMC"),
    "imc2dof": ("studio.controllers.imc", "FeedforwardIMC"),
    "imc2dof-filter": ("studio.controllers.imc", "IMC2DOF"),
    "mimc": ("studio.controllers.imc", "ModifiedIMC"),
    "fuzzy": ("studio.controllers.fuzzy", "FuzzyController"),
    "table": ("studio.controllers.table", "TableFeedForward"),
    "rc": ("studio.controllers.repetitive", "RepetitiveController"),
    "damped-pi": ("studio.controllers.damping", "DampedTracking"),
}


#: the thesis' controllers, in the order of its Table 2: what ``studio run`` and ``studio compare``
#: design by default
THESIS_CONTROLLERS = ("ff", "ff-pid", "imc", "imc2dof", "mimc", "fuzzy")
#: the controllers a user designs (tunes, compares, exports): the thesis' and the plain PID
DESIGNABLE = THESIS_CONTROLLERS + ("pid",)
#: controllers whose structure takes a filter order (the IMC family)
FILTER_ORDER = ("imc", "imc2dof", "imc2dof-filter", "mimc")
#: controllers whose filter also takes a shape (``filter="lowpass"`` or ``"slow-pole"``)
FILTER_SHAPE = ("imc", "imc2dof")


def controller_class(name: str) -> type:
    """The class registered as ``name``.

    Raises
    ------
    DesignError
        Unknown name, or its module or class is not available.
    """
    if name not in CONTROLLERS:
        raise DesignError(f"unknown controller '{name}'; choose one of: {', '.join(CONTROLLERS)}")
    module, cls = CONTROLLERS[name]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise DesignError(f"controller '{name}' is not available: {module} cannot be imported "
                          f"({exc})") from None
    try:
        return getattr(mod, cls)
    except AttributeError:
        raise DesignError(f"controller '{name}' is not available: {module} has no {cls}") from None


def make_controller(name: str, context: ControlContext, params: dict | None = None,
                    **options) -> Controller:
    """Build the controller called ``name`` for ``context``.

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLERS`: ``"open-loop"``, ``"static-inverse"``, ``"ff"``,
        ``"ff-pid"``, ``"pid"``, ``"imc"``, ``"imc2dof"``, ``"mimc"``, ``"fuzzy"``.
    context : ControlContext
        Control period (s), voltage limits (V), nominal model, delay (samples).
    params : dict, optional
        Parameter overrides (names with units, as in the controller's ``default_params``).
    **options
        Structural options of the controller's class (e.g. ``hold=`` for ``"ff"``,
        ``anti_windup=`` for ``"pid"``, ``filter_order=`` for the IMC family).  For ``"fuzzy"``
        the feedforward defaults to ``FeedForward(context)``; pass ``feedforward=None`` for
        fuzzy feedback alone.

    Returns
    -------
    Controller

    Raises
    ------
    DesignError
        Unknown name (the message lists the valid ones) or an unavailable controller family.

    Examples
    --------
    >>> from studio.problem import load_problem
    >>> from studio.simulate import control_context
    >>> ctx = control_context(load_problem("problems/thesis.toml"))  # doctest: +SKIP
    >>> ctrl = make_controller("ff-pid", ctx, {"kp_V_per_m": 5e7})  # doctest: +SKIP
    """
    cls = controller_class(name)
    if name == "imc2dof-filter" and "filter_order" in options:
        n = options.pop("filter_order")
        options.setdefault("setpoint_order", n)
        options.setdefault("disturbance_order", n)
    # the structural options that rebuild this controller elsewhere (a Dask worker, a parameters
    # file); a feedforward object given explicitly cannot be recorded and is left out
    recorded = {k: v for k, v in options.items() if k != "feedforward"}
    if name == "fuzzy" and "feedforward" not in options:
        from studio.controllers.feedforward import FeedForward

        options["feedforward"] = FeedForward(context)
    ctrl = cls(context, params, **options)
    ctrl.options = recorded
    return ctrl


def build_controller(problem, name: str, params: dict | None = None, **options) -> Controller:
    """The controller ``name`` designed for ``problem`` (:func:`make_controller` with the
    problem's :func:`studio.simulate.control_context`: period, voltage limits, nominal model,
    delay)."""
    from studio.simulate import control_context

    if name == "rc" and "period_s" not in options:
        period = problem.reference_period_s()
        if period is None:
            raise DesignError("controller 'rc' repeats the reference's period; the problem's "
                              "reference is not periodic (use sine, triangle or rectified_sine)")
        options["period_s"] = period
    return make_controller(name, control_context(problem), params, **options)
