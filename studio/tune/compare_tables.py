"""The comparison's rows for the two voltage tables that are not tuned controllers: the table
learned over trials (``ilc``, :func:`studio.learning.ilc.run_ilc`) and the nominal optimal
feedforward played open loop (``optimal-ff``, :func:`studio.tune.optimal_ff.optimal_feedforward`).

Each becomes a :class:`~studio.tune.result.TuneResult` with the metrics of the evaluation
(:func:`studio.tune.executor.run_metrics`): for ``ilc`` those of its last trial (each scenario
playing its own learned table, the trial's fresh noise), for ``optimal-ff`` those of the nominal
optimum played by every scenario with the problem's noise seed, like any controller's evaluation.
"""

from __future__ import annotations

import time

import numpy as np

from studio.errors import StudioError

__all__ = ["TABLE_ROWS", "learned_result", "optimal_ff_result"]

#: comparison rows that are voltage tables, not designable controllers
TABLE_ROWS = ("ilc", "optimal-ff")
#: what a table's loop analysis says (it has no loop of its own)
NO_LOOP = {"available": False, "reason": "a voltage table played open loop: no loop of its own"}


def _result(name: str, options: dict, ev: dict, *, optimizer: str, evaluations: int,
            wall_s: float, converged: bool, message: str, extra: dict):
    from studio.tune.result import TuneResult

    rms = ev["rms_m"]
    return TuneResult(
        controller=name, options=options, params={}, tuned=[], objective="worst",
        optimizer=optimizer, rms_m=rms[0], pp_m=ev["pp_m"][0], worst_rms_m=float(max(rms)),
        mean_rms_m=float(np.mean(rms)), scenario_rms_m=list(rms), scenario_pp_m=ev["pp_m"],
        u_min_V=ev["u_min_V"], u_max_V=ev["u_max_V"],
        saturation_fraction=ev["saturation_fraction"], margins=dict(NO_LOOP), constraints={},
        evaluations=int(evaluations), wall_s=float(wall_s), converged=bool(converged),
        message=message, extra=extra)


def learned_result(problem, tuned: dict, trials: int | None = None, base: str | None = None):
    """The ``ilc`` row: every scenario's table learned over ``trials`` trials (default the
    problem's ``[flow] ilc_trials``) on ``base`` (default ``[flow] ilc_base``).

    Parameters
    ----------
    problem : studio.problem.Problem
    tuned : dict
        The comparison's results so far (name -> TuneResult): a feedback base is taken with
        its tuned parameters, so it must have been compared first.

    Raises
    ------
    StudioError
        A feedback base that is not among the controllers compared before ``ilc``.
    """
    from studio.flow.options import FlowOptions
    from studio.learning.ilc import run_ilc
    from studio.tune.executor import run_metrics

    flow = FlowOptions.from_problem(problem)
    trials = int(flow.ilc_trials if trials is None else trials)
    base = flow.ilc_base if base is None else base
    params = None
    if base != "ff":
        if base not in tuned:
            raise StudioError(f"ilc learns on the tuned '{base}' ([flow] ilc_base): list it "
                              f"before ilc in --controllers", where="--controllers")
        params = dict(tuned[base].params)
    options = dict(tuned[base].options) if base != "ff" else {}
    t0 = time.perf_counter()
    res = run_ilc(problem, base, params, trials=trials, **options)
    ev = run_metrics(problem, res.last)
    worst = res.rms_m.max(axis=1)
    return _result("ilc", {"base": base, "trials": trials}, ev, optimizer="ilc",
                   evaluations=trials + 1, wall_s=time.perf_counter() - t0, converged=True,
                   message=(f"learned over {trials} trials on {base}: worst RMS "
                            f"{worst[0] * 1e9:.4g} nm before, {worst[-1] * 1e9:.4g} nm after"),
                   extra={"ilc": {"worst_rms_m_per_trial": worst.tolist(),
                                  "design": res.design.to_dict()}})


def optimal_ff_result(problem, max_iter: int | None = None):
    """The ``optimal-ff`` row: the nominal optimal feedforward (IPOPT on the design model, the
    voltage limits and the delay) played open loop by every scenario with exact quantisers."""
    from studio.controllers.registry import with_table_feedforward
    from studio.simulate import control_context, simulate
    from studio.tune.executor import run_metrics

    from studio.tune.optimal_ff import optimal_feedforward

    t0 = time.perf_counter()
    opt = optimal_feedforward(problem, scenarios=[{}], max_iter=max_iter)
    table = with_table_feedforward("ff", control_context(problem), None)
    res = simulate(problem, table, scenarios=problem.scenarios(), table_V=opt.u_cmd_V,
                   states=False)
    ev = run_metrics(problem, res)
    return _result("optimal-ff", {}, ev, optimizer="ipopt", evaluations=opt.evaluations,
                   wall_s=time.perf_counter() - t0,
                   converged=opt.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"),
                   message=(f"IPOPT {opt.status} after {opt.iterations} iterations; nominal "
                            f"predicted {float(opt.rms_m[0]) * 1e9:.4g} nm"),
                   extra={"optimal_ff": {"status": opt.status, "iterations": opt.iterations,
                                         "predicted_rms_m": float(opt.rms_m[0])}})
