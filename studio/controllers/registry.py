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
#: what ``studio codegen`` exports: the designable controllers and a wave table (``table``, from
#: a file of :mod:`studio.controllers.table_file`)
CODEGEN = DESIGNABLE + ("table",)
#: controllers whose structure takes a filter order (the IMC family)
FILTER_ORDER = ("imc", "imc2dof", "imc2dof-filter", "mimc")
#: controllers whose filter also takes a shape (``filter="lowpass"`` or ``"slow-pole"``)
FILTER_SHAPE = ("imc", "imc2dof")


#: controllers whose set-point path (a ``feedforward=`` slot) a table can take, and how to build
#: each with one: registry name -> (registry name of the host, its structural options)
TABLE_HOSTS: dict[str, tuple[str, dict]] = {
    "ff": ("table", {}),
    "ff-pid": ("ff-pid", {}),
    "pid": ("ff-pid", {}),
    "imc": ("imc", {}),
    "imc2dof": ("imc", {}),
    "fuzzy": ("fuzzy", {}),
}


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


def _host(controller: Controller) -> Controller:
    """Mark ``controller`` as taking the table's two reference rows."""
    controller.n_reference = 2
    controller._fun = None
    return controller


def with_table_feedforward(name: str, context: ControlContext, params: dict | None = None,
                           **options) -> Controller:
    """The controller ``name`` with a voltage table as its set-point path.

    Parameters
    ----------
    name : str
        One of :data:`TABLE_HOSTS` (``"ff"`` gives the table alone).
    context : ControlContext
    params : dict, optional
        The feedback part's parameters; the inverse model's ``ff_*`` parameters of a tuned
        controller are dropped (the table replaces that model).
    **options
        The host's structural options (``filter_order=`` for ``imc``/``imc2dof``, ...).

    Returns
    -------
    Controller
        With ``n_reference = 2``; its name is ``"<name>+table"`` spelled ``<name>-table``, and
        ``table_base = name`` (what rebuilds it elsewhere, with its ``params`` and ``options``).

    Raises
    ------
    DesignError
        A controller without a set-point path (``mimc``, ``imc2dof-filter``, ...).
    """
    from studio.controllers.table import TableFeedForward

    if name not in TABLE_HOSTS:
        raise DesignError(f"controller '{name}' has no set-point path a voltage table can take; "
                          f"use one of {', '.join(TABLE_HOSTS)}")
    host, extra = TABLE_HOSTS[name]
    table = TableFeedForward(context)
    if host == "table":
        return table
    own = {k: v for k, v in (params or {}).items() if not k.startswith("ff_")}
    opts = dict(extra, **options)
    opts.pop("feedforward", None)
    if host == "ff-pid":
        opts.pop("with_feedforward", None)
    ctrl = make_controller(host, context, own or None, feedforward=table, **opts)
    ctrl.name = f"{name}-table"
    ctrl.table_base = name
    ctrl.options = {k: v for k, v in opts.items()}
    return _host(ctrl)
