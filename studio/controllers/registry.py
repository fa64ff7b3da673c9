"""Controllers by name, for problem files, the command line and the tuner.

Each entry of :data:`CONTROLLERS` names the module and class of a controller; modules are imported
only when the controller is made, so a controller family that is missing (or fails to import)
only affects its own names.
"""

from __future__ import annotations

import importlib
import math

from studio.controllers.base import ControlContext, Controller
from studio.controllers.domains import Choice, PlainOptions, option_problem, short_repr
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
#: controllers beyond the thesis' for lightly damped stages and periodic scans: the damped
#: tracking loop (:mod:`studio.controllers.damping`) and the plug-in repetitive controller
#: (:mod:`studio.controllers.repetitive`, tuned by its own grid search and needing a periodic
#: reference)
SCAN_CONTROLLERS = ("damped-pi", "rc")
#: the controllers a user designs (tunes, compares, exports): the thesis', the plain PID and
#: :data:`SCAN_CONTROLLERS`
DESIGNABLE = THESIS_CONTROLLERS + ("pid",) + SCAN_CONTROLLERS
#: controllers that repeat the reference's period (refused on an aperiodic reference)
PERIODIC = ("rc",)
#: the controllers a repetitive controller can be plugged into (registry names)
RC_BASES = ("ff-pid", "pid", "imc", "imc2dof", "mimc", "fuzzy", "damped-pi")
#: the options of ``rc`` naming its base controller and the base's own options, as a parameters
#: file records them (:mod:`studio.controllers.rc_options`)
RC_BASE_KEY, RC_BASE_OPTIONS_KEY = "base", "base_options"
#: relative tolerance of a recorded ``rc`` period against the problem's, dimensionless
PERIOD_RTOL = 1e-9
#: controllers whose loop is not analysed as one linear loop (gain and phase margins, S and T),
#: and why: the tuner and the flow report the reason instead
NO_LOOP_ANALYSIS = {
    "rc": "a repetitive loop (a delay line of one period) crosses 0 dB at every harmonic and its "
          "linearisation has a state per sample of the period: its stability is the small-gain "
          "condition over every scenario (rc_stability, in the tuning's constraints)",
}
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
    delay).

    For ``"rc"`` the period defaults to the reference's; a recorded ``period_s`` must be the
    reference's, and ``base``/``base_options`` (a registry name and its options, as a
    parameters file records them, :mod:`studio.controllers.rc_options`) rebuild the base, its
    parameters taken from ``params``.  The controller's ``options`` are then those names, not
    the base object.

    Raises
    ------
    DesignError
        As :func:`make_controller`; for ``"rc"`` also an aperiodic reference or a recorded period
        that is not the reference's (one line naming the fix).
    """
    from studio.simulate import control_context

    if name != "rc":
        return make_controller(name, control_context(problem), params, **options)
    if "period_s" in options:
        check_rc_period(options["period_s"], problem)
    else:
        period = problem.reference_period_s()
        if period is None:
            raise DesignError("controller 'rc' repeats the reference's period; the problem's "
                              f"reference '{problem.reference.signal}' is not periodic (use "
                              "sine, triangle or rectified_sine)")
        options["period_s"] = period
    ctx = control_context(problem)
    ctrl = make_controller(name, ctx, params, **rc_constructor_options(ctx, params, options))
    ctrl.options = {k: v for k, v in options.items() if not isinstance(v, Controller)}
    return ctrl


def option_domains(name: str) -> dict:
    """The structural options a parameters file may record for controller ``name``: its class's
    ``option_domains`` and, for ``"rc"``, its base by name and the base's options."""
    extra = {}
    if name == "rc":
        extra = {RC_BASE_KEY: Choice(RC_BASES), RC_BASE_OPTIONS_KEY: PlainOptions()}
    return {**controller_class(name).option_domains, **extra}


def registry_name(controller: Controller) -> str:
    """The registry name of ``controller``'s class (its own ``name`` when that is registered
    for the class).

    Raises
    ------
    DesignError
        The class is not in :data:`CONTROLLERS`.
    """
    own = getattr(controller, "name", None)
    if own in CONTROLLERS and controller_class(own) is type(controller):
        return own
    for name, (module, cls) in CONTROLLERS.items():
        if type(controller).__module__ == module and type(controller).__name__ == cls:
            return name
    raise DesignError(f"controller class {type(controller).__name__} is not registered; a "
                      "parameters file cannot name it")


def rc_base(context: ControlContext, name: str, params: dict | None,
            options: dict | None = None) -> Controller:
    """The base ``name`` of a repetitive controller for ``context``, its parameters taken from
    ``params`` (the repetitive controller's, which hold the base's under their own names).

    Raises
    ------
    DesignError
        ``name`` not in :data:`RC_BASES`, or an unknown or inadmissible base option.
    """
    options = dict(options or {})
    if name not in RC_BASES:
        raise DesignError(f"rc: base {name!r} cannot carry a repetitive controller; use one of "
                          f"{', '.join(RC_BASES)}")
    domains = controller_class(name).option_domains
    for key, value in options.items():
        if key not in domains:
            raise DesignError(f"rc: base {name!r} has no option {key!r} (known: "
                              f"{list(domains)})")
        problem = option_problem(domains[key], value)
        if problem is not None:
            raise DesignError(f"rc: base option {key}: {problem}")
    template = make_controller(name, context, None, **options)
    own = {k: params[k] for k in template.param_names if params and k in params}
    return make_controller(name, context, own, **options) if own else template


def rc_constructor_options(context: ControlContext, params: dict | None, options: dict) -> dict:
    """The keywords of :class:`~studio.controllers.repetitive.RepetitiveController` for recorded
    ``options``: ``base`` (a name) and ``base_options`` become the base controller
    (:func:`rc_base`); every other option is passed as it is (an object ``base`` too)."""
    opts = dict(options)
    base = opts.pop(RC_BASE_KEY, None)
    base_opts = opts.pop(RC_BASE_OPTIONS_KEY, None) or {}
    if isinstance(base, str):
        opts[RC_BASE_KEY] = rc_base(context, base, params, base_opts)
    elif base is not None:
        opts[RC_BASE_KEY] = base
    elif base_opts:
        raise DesignError("rc: base_options without base; name the base controller too")
    return opts


def check_rc_period(recorded_s, problem) -> None:
    """Refuse a repetitive controller made for period ``recorded_s`` (s) on ``problem`` when the
    problem's reference is aperiodic or has another period (it learns one period).

    Raises
    ------
    DesignError
        One line naming the option and the fix.
    """
    period = problem.reference_period_s()
    if period is None:
        raise DesignError(f"controller 'rc' (period_s = {short_repr(recorded_s)} s) repeats the "
                          f"reference's period; the problem's reference "
                          f"'{problem.reference.signal}' is not periodic: use a sine, triangle "
                          "or rectified_sine reference")
    if isinstance(recorded_s, bool) or not isinstance(recorded_s, (int, float)):
        raise DesignError(f"rc: period_s must be a number of s, got {short_repr(recorded_s)}")
    value = float(recorded_s)
    if not math.isfinite(value) or abs(value - period) > PERIOD_RTOL * period:
        raise DesignError(f"rc: period_s = {short_repr(recorded_s)} s is not the problem's "
                          f"reference period {period!r} s (the controller learns one period); "
                          "re-tune it for this problem")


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
