"""Tuning of the repetitive controller ``rc`` as a :class:`~studio.tune.tuner.TuneResult`.

``rc`` is not tuned by the generic optimiser: :func:`studio.controllers.repetitive.tune_rc`
chooses its learning gain, phase lead and Q filter by a stability-ranked grid and simulation over
the scenarios (its base controller is not tuned).  :func:`tune_repetitive` runs it, rebuilds the
chosen controller from the options a parameters file records
(:func:`studio.controllers.rc_options.recorded_options`, checked step for step against the tuned
one), evaluates the rebuilt controller over the full horizon with exact quantisers like every
tuned controller, and returns a ``TuneResult`` (controller ``"rc"``, optimizer ``"grid"``) whose
``extra["rc"]`` holds the repetitive loop's own numbers: the small-gain factors, the Q filter's
cutoff, the last period's RMS errors and the period memory against two targets' RAM.

The repetitive loop has no single-loop margins (its delay line of one period crosses 0 dB at
every harmonic): ``margins`` says so, and the stability constraint is the small-gain condition
of :func:`~studio.controllers.repetitive.rc_stability` on every scenario.
"""

from __future__ import annotations

import time

import numpy as np

from studio.errors import DesignError

__all__ = ["rc_summary", "require_periodic", "tune_repetitive"]

#: the tuner's entries copied into ``extra["rc"]`` (when present)
SUMMARY_KEYS = ("q_cutoff_Hz", "worst_last_period_rms_m", "nominal_last_period_rms_m",
                "worst_rms_m", "nominal_rms_m", "steady_periods", "steady_settled",
                "per_period_worst_rms_m")


def require_periodic(problem) -> float:
    """The reference period of ``problem`` in s.

    Raises
    ------
    DesignError
        The reference is not periodic (one line naming the fix).
    """
    period = problem.reference_period_s()
    if period is None:
        raise DesignError(f"controller 'rc' repeats the reference's period; the problem's "
                          f"[reference] signal '{problem.reference.signal}' is not periodic: use "
                          "sine, triangle or rectified_sine, or another controller")
    return period


def _base(problem, base: str | None, base_options: dict | None):
    """The base controller object (None: the repetitive module's default base)."""
    from studio.controllers.registry import rc_base
    from studio.simulate import control_context

    if base is None:
        if base_options:
            raise DesignError("rc: base_options without a base; name the base controller")
        return None
    return rc_base(control_context(problem), base, None, base_options)


def _unstable_base(problem, base_ctrl, base: str | None) -> None:
    """Refuse a base whose own loop is unstable on the nominal stage (the repetitive loop needs
    a stable base), naming the option that chooses another.

    Raises
    ------
    DesignError
        The base loop is unstable.
    """
    from studio.controllers.analysis import is_stable
    from studio.controllers.registry import RC_BASES
    from studio.controllers.repetitive import default_base
    from studio.simulate import control_context

    ctrl = base_ctrl if base_ctrl is not None else default_base(control_context(problem))
    if not is_stable(ctrl):
        what = f"base '{base}'" if base else "the default base (feedforward + a PI sized by " \
                                             "the stage's resonance)"
        raise DesignError(f"rc: {what} does not stabilise this stage's loop, so no repetitive "
                          f"loop on it is stable; choose another base (studio tune rc --base, "
                          f"[flow] rc_base) among {', '.join(RC_BASES)}")


def rc_summary(tuned: dict, controller) -> dict:
    """``extra["rc"]`` of a tuning: the tuner's numbers, its stability dict and the memory.

    Parameters
    ----------
    tuned : dict
        What :func:`~studio.controllers.repetitive.tune_rc` returned.
    controller : studio.controllers.repetitive.RepetitiveController
        The rebuilt controller.
    """
    from studio.controllers.repetitive import memory_report

    out = {k: tuned[k] for k in SUMMARY_KEYS if k in tuned}
    st = tuned.get("stability") or {}
    out["stability"] = {k: v for k, v in st.items()}
    out["memory"] = memory_report(controller)
    out["candidates"] = [{k: v for k, v in c.items() if not k.startswith("_")}
                         for c in tuned.get("candidates", [])]
    return out


def _constraints(ev: dict, stability: dict) -> dict:
    from studio.tune.result import MAX_SATURATION_FRACTION

    return {"max_saturation_fraction": MAX_SATURATION_FRACTION,
            "saturation_ok": ev["saturation_fraction"] <= MAX_SATURATION_FRACTION,
            "rc_small_gain_max": 1.0,
            "rc_max_factor": stability.get("max_factor"),
            "rc_stable": bool(stability.get("stable", False))}


def tune_repetitive(problem, *, base: str | None = None, base_options: dict | None = None,
                    objective: str = "worst", executor=None, grid: dict | None = None,
                    progress: bool = False):
    """Tune ``rc`` for ``problem`` with :func:`~studio.controllers.repetitive.tune_rc`.

    Parameters
    ----------
    problem : studio.problem.Problem
        A problem with a periodic reference.
    base : str, optional
        The base controller's registry name (one of
        :data:`studio.controllers.registry.RC_BASES`, its default parameters for the
        problem); default the repetitive module's own base.
    base_options : dict, optional
        The base's structural options.
    objective : {"worst"}
        The grid ranks by the worst scenario's last period; ``"mean"`` is refused.
    executor : optional
        Evaluates the scenarios of the final report (:mod:`studio.tune.executor`).
    grid : dict, optional
        Keywords of ``tune_rc`` (``gains``, ``leads``, ``sections``, ``q_a``, ``n_simulate``,
        ``harmonics``) narrowing its search.
    progress : bool
        Show a progress line on stderr.

    Returns
    -------
    studio.tune.tuner.TuneResult

    Raises
    ------
    DesignError
        Aperiodic reference, ``objective="mean"``, an unknown base, no stable candidate, or a
        tuned controller its recorded options do not rebuild.
    """
    from studio.controllers.rc_options import recorded_options, same_step
    from studio.controllers.registry import NO_LOOP_ANALYSIS, build_controller
    from studio.controllers.repetitive import tune_rc
    from studio.progress import bar as progress_bar
    from studio.tune.executor import InProcessExecutor
    from studio.tune.result import TuneResult, design_record

    t0 = time.perf_counter()
    require_periodic(problem)
    if objective != "worst":
        raise DesignError(f"rc is tuned for the worst scenario's last period; objective "
                          f"{objective!r} does not apply (use 'worst')")
    scenarios = problem.scenarios()
    # the grid is ranked on the design model and its uncertainty; the truth's scenarios only
    # evaluate the chosen controller
    design = problem.design_view()
    base_ctrl = _base(problem, base, base_options)
    with progress_bar("tuning rc (grid of gain, lead and Q filter)", None, enabled=progress):
        try:
            tuned = tune_rc(design, base_ctrl, scenarios=design.scenarios(), **(grid or {}))
        except DesignError as exc:
            _unstable_base(problem, base_ctrl, base)
            raise exc from None
    options = recorded_options(tuned["controller"], tuned)
    controller = build_controller(problem, "rc", tuned["params"], **options)
    if not same_step(controller, tuned["controller"]):
        raise DesignError(f"rc: the tuned controller is not rebuilt by its recorded options "
                          f"{sorted(options)}; a structural option is not exposed by the class")
    with progress_bar(f"evaluating rc over {len(scenarios)} scenarios", None, enabled=progress):
        ev = (executor or InProcessExecutor()).evaluate(problem, controller, scenarios)
    stability = tuned.get("stability") or {}
    rms = ev["rms_m"]
    n_cand = len(tuned.get("candidates", []))
    return TuneResult(
        controller="rc", options=options, params=dict(controller.params),
        tuned=[k for k in ("rc_gain",) if k in controller.params], objective="worst",
        optimizer="grid", rms_m=rms[0], pp_m=ev["pp_m"][0], worst_rms_m=float(np.max(rms)),
        mean_rms_m=float(np.mean(rms)), scenario_rms_m=list(rms), scenario_pp_m=list(ev["pp_m"]),
        u_min_V=ev["u_min_V"], u_max_V=ev["u_max_V"],
        saturation_fraction=ev["saturation_fraction"],
        margins={"available": False, "reason": NO_LOOP_ANALYSIS["rc"]},
        constraints=_constraints(ev, stability), evaluations=n_cand,
        wall_s=time.perf_counter() - t0, converged=bool(stability.get("stable", False)),
        message=(f"grid over gain, lead and Q sections: {n_cand} stable candidates simulated, "
                 f"lead {options.get('lead_samples')} samples, {options.get('q_sections')} Q "
                 f"sections, small-gain factor {stability.get('max_factor', float('nan')):.4g}"),
        extra={"rc": rc_summary(tuned, controller)},
        design={**design_record(design), "rms_m": tuned.get("nominal_rms_m"),
                "worst_rms_m": tuned.get("worst_rms_m")})
