"""Systematic tuning of a controller over the problem's scenario set.

``tune(problem, "imc", filter_order=2)`` chooses the controller's tunable parameters to minimise
the worst-case (or mean) RMS tracking error over the nominal plant and its parameter-variation
scenarios, with the problem's full I/O chain in the loop:

- ``optimizer="gradient"`` (default): SLSQP on the epigraph form ``min t s.t. J_s(z) <= t`` for the
  worst case (L-BFGS-B on the mean), with exact CasADi derivatives through the simulation;
- ``optimizer="pso"``: the studio's particle swarm, all particles per iteration in one mapped call;
- integer choices (the IMC filter order when not given) by enumeration.

After optimising, :func:`evaluate` re-simulates the whole horizon with exact quantisers for every
scenario; those are the numbers reported.  Constraints checked there: the fraction of samples at
the voltage limits (``max_saturation_fraction``) and, when the controller has a linearisation,
gain and phase margins of the nominal loop (``min_gain_margin_dB``, ``min_phase_margin_deg``).
"""

from __future__ import annotations

import time

import numpy as np
from scipy import optimize

from studio.controllers.registry import (FILTER_ORDER, FILTER_SHAPE, TABLE_HOSTS,
                                         build_controller, with_table_feedforward)
from studio.errors import DesignError, SolverError
from studio.progress import bar as progress_bar
from studio.tune.objective import Scaling, TuningObjective, aggregate
from studio.tune.result import MAX_SATURATION_FRACTION, TuneResult, design_record

#: reported constraints (defaults; a tuning run states the values it used)
MIN_GAIN_MARGIN_DB = 6.0
MIN_PHASE_MARGIN_DEG = 30.0
#: the modulus margin ``min |1 + L|`` a loop with several gain crossovers must keep: it
#: guarantees a gain margin of at least 6 dB (``1/(1 - 0.5)``) and a phase margin of at least
#: 29 deg (``2 asin(0.5/2)``) at every crossover, whatever the phase's wrapping
MIN_STABILITY_MARGIN = 0.5
#: controllers whose loop crosses 0 dB several times by design, checked by the modulus margin
#: instead of the first-crossover margins: the damping filter of ``damped-pi`` crosses near the
#: resonance with the loop's phase near +20 deg, which the phase margin reports as -160 deg
#: (the angle of -L) although that crossover is 160 deg away from -1
MODULUS_MARGIN = ("damped-pi",)

FILTER_ORDERS = (2, 3, 4)


def default_horizon_s(problem) -> float:
    """Tuning horizon: three periods of a periodic reference (start-up transient plus two steady
    periods), at most the problem's duration; the full horizon is always used for reporting."""
    period = problem.reference_period_s()
    if period is None:
        return problem.reference.duration_s
    return min(problem.reference.duration_s, 3.0 * period)


def evaluate(problem, controller, scenarios: list[dict] | None = None, executor=None,
             table_V=None) -> dict:
    """Full-horizon closed-loop metrics with exact quantisers, per scenario.

    ``table_V`` (V, ``(N,)``) is the voltage table of a controller with one
    (:func:`studio.controllers.registry.with_table_feedforward`), played by every scenario.

    Returns
    -------
    dict with ``rms_m``, ``pp_m`` (lists per scenario, scenario 0 nominal), ``u_min_V``,
    ``u_max_V``, ``saturation_fraction`` (nominal: samples at a voltage limit / all samples).
    """
    from studio.tune.executor import InProcessExecutor

    scen = scenarios if scenarios is not None else problem.scenarios()
    ex = executor or InProcessExecutor()
    if table_V is None:
        return ex.evaluate(problem, controller, scen)
    return ex.evaluate(problem, controller, scen, table_V=table_V)


def _margins(problem, controller, memo: dict | None = None) -> dict:
    """Gain and phase margins of the nominal linearised loop (empty when not applicable);
    ``memo`` keeps them per controller and parameter values (the tuned design's margins are
    asked for by the margin check and again for the result)."""
    from studio.controllers.analysis import loop_analysis

    from studio.controllers.registry import NO_LOOP_ANALYSIS

    if controller.name in NO_LOOP_ANALYSIS:
        return {"available": False, "reason": NO_LOOP_ANALYSIS[controller.name]}
    key = (controller.name, tuple(sorted((k, repr(v)) for k, v in controller.params.items())),
           repr(getattr(controller, "options", None)))
    if memo is not None and key in memo:
        return dict(memo[key])
    try:
        d = loop_analysis(controller).to_dict()
    except Exception as exc:  # noqa: BLE001 - a controller without a meaningful linearisation
        keep = {"available": False, "reason": str(exc).splitlines()[0][:200]}
    else:
        keep = {k: v for k, v in d.items() if not isinstance(v, (list, dict))}
        keep["available"] = True
        if controller.name in MODULUS_MARGIN:
            keep["criterion"] = "modulus"
    if memo is not None:
        memo[key] = dict(keep)
    return keep


def margins_ok(m: dict) -> bool:
    """Stable, and the stated margins where the loop has crossovers (None: no crossover); for
    a loop checked by its modulus margin (``criterion = "modulus"``, :data:`MODULUS_MARGIN`),
    stable with ``min |1 + L| >= MIN_STABILITY_MARGIN``."""
    if not m.get("available"):
        return True
    if m.get("criterion") == "modulus":
        sm = m.get("stability_margin")
        return bool(m.get("stable", True) and sm is not None and sm >= MIN_STABILITY_MARGIN)
    gm, pm = m.get("gain_margin_dB"), m.get("phase_margin_deg")
    return bool(m.get("stable", True) and (gm is None or gm >= MIN_GAIN_MARGIN_DB)
                and (pm is None or pm >= MIN_PHASE_MARGIN_DEG))


def _enforce_margins(problem, factory, scaling, z0, z, steps: int = 12, memo=None):
    """Keep the margin constraints: if the optimum violates them, back off along the segment from
    the (feasible) starting design towards the optimum, to the furthest feasible point found by
    bisection.  Returns ``(z, note)``; ``memo`` as in :func:`_margins`."""
    if margins_ok(_margins(problem, factory(scaling.to_params(z)), memo)):
        return z, ""
    if not margins_ok(_margins(problem, factory(scaling.to_params(z0)), memo)):
        return z, "margin constraints violated, also at the starting design"
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if margins_ok(_margins(problem, factory(scaling.to_params(z0 + mid * (z - z0))), memo)):
            lo = mid
        else:
            hi = mid
    return z0 + lo * (z - z0), f"margin constraints active: backed off to {lo:.3f} of the step"


#: objective (m) given to the optimiser for a design whose simulation diverges
DIVERGED_RMS_M = 1e-3


def _gradient(obj: TuningObjective, z0: np.ndarray, objective: str, max_iter: int, history,
              progress: bool = False):
    with progress_bar("tuning (gradient)", None, enabled=progress) as bar:
        return _gradient_steps(obj, z0, objective, max_iter, history, bar)


def _gradient_steps(obj: TuningObjective, z0: np.ndarray, objective: str, max_iter: int,
                    history, bar):
    """:func:`_gradient`'s optimisation; ``bar`` counts the evaluations."""
    zl, zu = obj.scaling.z_lower, obj.scaling.z_upper
    scale = 1e9  # optimise in nm: SLSQP's tolerances are absolute
    best = {"z": None, "f": np.inf}

    def fj(z):
        J, dJ = obj.value_and_jacobian(z)
        if not (np.all(np.isfinite(J)) and np.all(np.isfinite(dJ))):
            # an unstable trial design: a large finite cost pushes the optimiser back, where an
            # inf or NaN would end SLSQP with garbage
            J = np.where(np.isfinite(J), J, DIVERGED_RMS_M)
            dJ = np.zeros_like(dJ)
        f = aggregate(J, objective)
        history.append((obj.evaluations, f))
        if f < best["f"]:
            best.update(z=np.array(z, float), f=f)
        bar.advance(1, note=f"tuning (gradient): {objective} RMS {1e9 * best['f']:.3f} nm")
        return J * scale, dJ * scale

    cache = {}

    def cached(z):
        key = tuple(np.round(z, 15))
        if key not in cache:
            cache.clear()
            cache[key] = fj(z)
        return cache[key]

    if objective == "mean":
        res = optimize.minimize(lambda z: float(np.mean(cached(z)[0])), z0,
                                jac=lambda z: np.mean(cached(z)[1], axis=0), method="L-BFGS-B",
                                bounds=list(zip(zl, zu)), options={"maxiter": max_iter})
        z_end, ok, msg = res.x, bool(res.success), str(res.message)
    else:
        J0 = cached(z0)[0]
        x0 = np.concatenate([z0, [float(np.max(J0))]])
        nz = len(z0)
        cons = {"type": "ineq",
                "fun": lambda v: v[nz] - cached(v[:nz])[0],
                "jac": lambda v: np.hstack([-cached(v[:nz])[1], np.ones((len(J0), 1))])}
        res = optimize.minimize(lambda v: v[nz], x0, jac=lambda v: np.r_[np.zeros(nz), 1.0],
                                method="SLSQP", constraints=[cons],
                                bounds=list(zip(zl, zu)) + [(0, None)],
                                options={"maxiter": max_iter, "ftol": 1e-4})
        z_end, ok, msg = res.x[:nz], bool(res.success), str(res.message)
    f_end = aggregate(cached(z_end)[0] / scale, objective)
    if best["z"] is not None and best["f"] < f_end:
        # SLSQP may end on a worse (or diverged) point than one it visited: keep the best seen
        return best["z"], ok, f"{msg}; best design seen kept"
    return z_end, ok, msg


def _warm_start(obj: TuningObjective, z0, objective: str, seed, history, progress):
    """A finite starting design: the default if its loop converges, else the best of a short
    particle-swarm search over the bounds (an unstable default gives no usable gradient)."""
    J0 = obj.value(z0)
    if np.all(np.isfinite(J0)):
        return z0, ""
    z, _, _ = _pso(obj, z0, objective, 8, seed, history, progress)
    if not np.all(np.isfinite(obj.value(z))):
        raise DesignError(f"tuning {obj.controller.name}: no stable design found near the "
                          "default or in a short global search; narrow the controller's bounds "
                          "or check the problem's plant and I/O chain")
    return z, "the default design diverges on this problem: started from a swarm search; "


def _pso(obj: TuningObjective, z0, objective: str, max_iter: int, seed, history, progress):
    from studio.optim.pso import ParticleSwarm

    def cost(Z):
        J = obj.batch(Z)
        f = np.max(J, axis=1) if objective == "worst" else np.mean(J, axis=1)
        history.append((obj.evaluations, float(np.min(f))))
        return f

    pso = ParticleSwarm(max_iter=max_iter, stall_iterations=max(10, max_iter // 4), seed=seed,
                        progress=progress)
    res = pso.minimize(cost, obj.scaling.z_lower, obj.scaling.z_upper, x0=z0[None, :])
    return res.x, bool(res.converged), res.message


def _design_cost(result: TuneResult, objective: str) -> float:
    """The design objective of a tuned result on the design model and its uncertainty (m)."""
    rms = result.design["scenario_rms_m"]
    return float(np.max(rms) if objective == "worst" else np.mean(rms))


def tune(problem, name: str, *, filter_order: int | None = None, filter_type: str | None = None,
         objective: str = "worst",
         optimizer: str = "gradient", seed: int | None = None, horizon_s: float | None = None,
         max_iter: int | None = None, executor=None, progress: bool = False,
         jit: bool = True, feedforward: str = "inverse",
         table_V: np.ndarray | None = None, base: str | None = None) -> TuneResult:
    """Tune controller ``name`` for ``problem``; see the module docstring.

    ``"rc"`` is tuned by its own grid search (:func:`studio.tune.repetitive.tune_repetitive`,
    on the worst scenario): ``optimizer``, ``seed``, ``horizon_s``, ``max_iter`` and ``jit`` do
    not apply to it and are not used.

    Parameters
    ----------
    problem : studio.problem.Problem
    name : str
        Controller name: ``ff``, ``ff-pid``, ``imc``, ``imc2dof``, ``mimc``, ``fuzzy`` (or ``pid``).
    filter_order : int, optional
        IMC filter order; when None for an IMC-family controller, 2, 3 and 4 are each tuned and
        the best kept.
    filter_type : {"lowpass", "slow-pole"}, optional
        IMC filter shape (``imc``, ``imc2dof``): ``1/(lambda s + 1)^n`` (default) or
        ``(beta s + 1)/(lambda s + 1)^n``, which also cancels the stage's slow pole in the
        disturbance response (n >= 3).
    objective : {"worst", "mean"}
        Aggregation of the RMS error over scenarios.
    optimizer : {"gradient", "pso"}
    seed : int, optional
        Seed of the PSO and the sensor-noise sequence (default: the problem's seed).
    horizon_s : float, optional
        Simulated time of the objective, s (default: :func:`default_horizon_s`).
    max_iter : int, optional
        Optimiser iterations (default 40 gradient, 60 PSO).
    feedforward : {"inverse", "optimal"}
        The set-point path the feedback is tuned with: the controller's inverse-model
        feedforward, or a voltage table (``ff-pid``, ``pid``, ``imc``, ``imc2dof``, ``fuzzy``,
        :func:`studio.controllers.registry.with_table_feedforward`): the optimal voltage of the
        nominal design model (:func:`studio.tune.optimal_ff.optimal_feedforward`), computed once
        before tuning and played by every scenario of the objective and of the evaluation.
    table_V : numpy.ndarray, optional
        That table, ``(N,)`` in V over the problem's horizon (default: computed here).
    base : str, optional
        ``"rc"`` only: the base controller's registry name (default the repetitive module's).
    """
    if name == "rc":
        return _tune_rc(problem, filter_order=filter_order, filter_type=filter_type,
                        objective=objective, executor=executor, progress=progress,
                        feedforward=feedforward, table_V=table_V, base=base)
    if base is not None:
        raise DesignError(f"a base controller applies to rc, not to {name!r}")
    if feedforward not in ("inverse", "optimal"):
        raise DesignError(f"feedforward must be 'inverse' or 'optimal', got {feedforward!r}")
    if feedforward == "optimal":
        if name not in TABLE_HOSTS or name == "ff":
            hosts = [n for n in TABLE_HOSTS if n != "ff"]
            raise DesignError(f"controller {name!r} has no feedback to tune on a voltage table; "
                              f"use one of {', '.join(hosts)}")
        if table_V is None:
            from studio.tune.optimal_ff import optimal_feedforward

            table_V = optimal_feedforward(problem, scenarios=[{}]).u_cmd_V
    elif table_V is not None:
        raise DesignError("a voltage table (table_V) needs feedforward='optimal'")
    if objective not in ("worst", "mean"):
        raise DesignError(f"objective must be 'worst' or 'mean', got {objective!r}")
    if optimizer not in ("gradient", "pso"):
        raise DesignError(f"optimizer must be 'gradient' or 'pso', got {optimizer!r}")
    imc_family = name in FILTER_ORDER
    if filter_order is not None and not imc_family:
        raise DesignError(f"--filter-order applies to {', '.join(FILTER_ORDER)}, not to {name!r}")
    if filter_type is not None and name not in FILTER_SHAPE:
        raise DesignError(f"--filter applies to {' and '.join(FILTER_SHAPE)}, not to {name!r}")
    if filter_type not in (None, "lowpass", "slow-pole"):
        raise DesignError(f"--filter must be 'lowpass' or 'slow-pole', got {filter_type!r}")
    if imc_family and filter_order is None:
        best = None
        orders = [n for n in FILTER_ORDERS if filter_type != "slow-pole" or n >= 3]
        for n in orders:
            r = tune(problem, name, filter_order=n, filter_type=filter_type, objective=objective,
                     optimizer=optimizer,
                     seed=seed, horizon_s=horizon_s, max_iter=max_iter, executor=executor,
                     progress=progress, jit=jit, feedforward=feedforward, table_V=table_V)
            # chosen by the design objective on the design model, never by the truth's RMS
            if best is None or _design_cost(r, objective) < _design_cost(best, objective):
                best = r
        best.message += f" (filter order chosen by enumeration over {orders})"
        return best

    options = {"filter_order": filter_order} if imc_family else {}
    if filter_type is not None:
        options["filter"] = filter_type
    if feedforward == "optimal":
        from studio.simulate import control_context

        ctx = control_context(problem)
        result = tune_factory(problem, lambda params=None: with_table_feedforward(
                                  name, ctx, params, **options),
                              name, options, objective=objective, optimizer=optimizer, seed=seed,
                              horizon_s=horizon_s, max_iter=max_iter, executor=executor,
                              progress=progress, jit=jit, table_V=table_V)
        # the named controller's parameters (a file loadable for it): the tuned feedback ones
        # over its defaults, the ff_* ones unused on the table
        result.params = {**build_controller(problem, name, None, **options).params,
                         **result.params}
        result.feedforward = "optimal"
        return result
    return tune_factory(problem, lambda params=None: build_controller(problem, name, params,
                                                                       **options),
                        name, options, objective=objective, optimizer=optimizer, seed=seed,
                        horizon_s=horizon_s, max_iter=max_iter, executor=executor,
                        progress=progress, jit=jit)


def _tune_rc(problem, *, filter_order, filter_type, objective, executor, progress, feedforward,
             table_V, base) -> TuneResult:
    """:func:`tune` of ``"rc"``: refuses the options its grid search has no use for."""
    from studio.tune.repetitive import tune_repetitive

    if filter_order is not None or filter_type is not None:
        raise DesignError("--filter-order and --filter apply to the IMC family, not to rc")
    if feedforward != "inverse" or table_V is not None:
        raise DesignError("rc plugs into its base's inverse-model feedforward; "
                          "feedforward='optimal' does not apply")
    return tune_repetitive(problem, base=base, objective=objective, executor=executor,
                           progress=progress)


def tune_factory(problem, factory, name: str, options: dict, *, objective: str = "worst",
                 optimizer: str = "gradient", seed: int | None = None,
                 horizon_s: float | None = None, max_iter: int | None = None, executor=None,
                 progress: bool = False, jit: bool = True, table_V=None) -> TuneResult:
    """Tune the controller made by ``factory(params) -> Controller`` (see :func:`tune`);
    ``table_V`` (V, ``(N,)``): the voltage table of a controller with one, played by every
    scenario."""
    t0 = time.perf_counter()
    controller = factory()
    bounds = controller.tunable()
    history: list = []
    # the design sees the design model and its uncertainty; the truth's scenarios only
    # evaluate the tuned design (the reported metrics)
    design = problem.design_view()
    scenarios = problem.scenarios()
    seed = problem.seed if seed is None else seed
    evaluations = 0
    converged, message = True, "nothing to tune: the controller has no tunable parameters"
    margin_memo: dict = {}
    if bounds:
        scaling = Scaling.from_bounds(bounds)
        obj = TuningObjective(design, controller, scaling, design.scenarios(),
                              horizon_s=horizon_s or default_horizon_s(problem), jit=jit, seed=seed,
                              table_V=table_V)
        z0 = scaling.to_z(controller.params)
        try:
            start_note = ""
            if optimizer == "gradient":
                z0, start_note = _warm_start(obj, z0, objective, seed, history, progress)
                z, converged, message = _gradient(obj, z0, objective,
                                                  40 if max_iter is None else max_iter, history,
                                                  progress)
                message = start_note + message
            else:
                z, converged, message = _pso(obj, z0, objective, 60 if max_iter is None else max_iter, seed, history,
                                             progress)
        except RuntimeError as exc:
            raise SolverError(f"tuning {name}: CasADi evaluation failed "
                              f"({str(exc).splitlines()[-1]})") from None
        evaluations = obj.evaluations
        z, note = _enforce_margins(problem, factory, scaling, z0, z, memo=margin_memo)
        if note:
            message = f"{message}; {note}"
        controller = factory(scaling.to_params(z))
    with progress_bar(f"evaluating {name} over {len(scenarios)} scenarios", None,
                      enabled=progress):
        ev = evaluate(problem, controller, scenarios, executor, table_V=table_V)
        ev_design = (ev if not problem.has_truth and design.scenarios() == scenarios
                     else evaluate(design, controller, design.scenarios(), executor,
                                   table_V=table_V))
    margins = _margins(problem, controller, margin_memo)
    cons = {"max_saturation_fraction": MAX_SATURATION_FRACTION,
            "saturation_ok": ev["saturation_fraction"] <= MAX_SATURATION_FRACTION}
    if margins.get("criterion") == "modulus":
        cons.update({"min_stability_margin": MIN_STABILITY_MARGIN,
                     "margins_ok": margins_ok(margins)})
    elif margins.get("available"):
        cons.update({"min_gain_margin_dB": MIN_GAIN_MARGIN_DB,
                     "min_phase_margin_deg": MIN_PHASE_MARGIN_DEG,
                     "margins_ok": margins_ok(margins)})
    rms = ev["rms_m"]
    return TuneResult(
        controller=name, options=options, params=dict(controller.params),
        tuned=list(bounds), objective=objective, optimizer=optimizer, rms_m=rms[0],
        pp_m=ev["pp_m"][0], worst_rms_m=float(np.max(rms)), mean_rms_m=float(np.mean(rms)),
        scenario_rms_m=list(rms), scenario_pp_m=list(ev["pp_m"]), u_min_V=ev["u_min_V"],
        u_max_V=ev["u_max_V"], saturation_fraction=ev["saturation_fraction"], margins=margins,
        constraints=cons, evaluations=evaluations, wall_s=time.perf_counter() - t0,
        converged=converged, message=message, history=[list(h) for h in history],
        design=design_record(design, ev_design["rms_m"]))
