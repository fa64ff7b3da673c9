"""The optimal-feedforward stage of ``studio run``: the voltage that minimises the tracking error
over the known trajectory, played open loop.

``[flow] controllers`` naming ``"optimal-ff"`` adds the stage ``optimize:optimal-ff``:
:func:`stage_optimal_ff` solves :func:`studio.tune.optimal_ff.optimal_feedforward` on the model
the controllers are designed on (nominal scenario: the design model's optimum; the DAC, the
amplifier's limits and the computation delay as constraints), then plays that table open loop
on the truth in every variation scenario with exact quantisers and the problem's sensor-noise
seed, like every controller's evaluation.  Its files, in the report's layout::

    timeseries/optimal-ff.parquet, timeseries/optimal-ff_worst.parquet
                        the table played nominally and in its worst scenario (the columns and
                        metadata of every controller's series, :func:`studio.flow.stages.write_series`)
    optimal-ff/table.json
                        the table as a wave-table file (:mod:`studio.controllers.table_file`),
                        for ``studio codegen table --table`` and ``studio device``
"""

from __future__ import annotations

import numpy as np

from studio.flow.options import OPTIMAL_FF, FlowOptions
from studio.flow.runner import StageContext
from studio.flow.stages import worst_scenario, write_series

__all__ = ["TABLE_FILE", "SERIES", "stage_optimal_ff"]

TABLE_FILE = f"{OPTIMAL_FF}/table.json"
SERIES = {"nominal": f"timeseries/{OPTIMAL_FF}.parquet",
          "worst": f"timeseries/{OPTIMAL_FF}_worst.parquet"}


def stage_optimal_ff(problem, options: FlowOptions, ctx: StageContext) -> dict:
    """Stage ``optimize:optimal-ff`` (see the module docstring).

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem with the design model the flow's other stages use.
    options : FlowOptions
    ctx : StageContext

    Returns
    -------
    dict
        ``solver`` (IPOPT's ``status``, ``iterations``, ``evaluations``, ``hessian``,
        ``wall_s``, ``predicted_rms_m`` and ``start_rms_m`` on the design model, m),
        ``scenario_rms_m`` and ``scenario_pp_m`` (the table on the truth per scenario, m),
        ``nominal_rms_m``, ``worst_rms_m``, ``mean_rms_m``, ``worst_scenario`` (index,
        overrides, metrics), ``metrics`` (nominal), ``u_min_V``/``u_max_V`` (applied),
        ``saturation_fraction`` (nominal), the files.
    """
    from studio.controllers.registry import with_table_feedforward
    from studio.controllers.table_file import table_document, table_text
    from studio.errors import StudioError
    from studio.metrics import tracking_metrics
    from studio.simulate import control_context, simulate
    from studio.tune.executor import run_metrics
    from studio.tune.optimal_ff import optimal_feedforward

    ctx.report(0, 2, "optimal feedforward: solving on the design model")
    opt = optimal_feedforward(problem, scenarios=[{}])
    ctx.report(1, 2, f"optimal feedforward: {opt.status}, playing it in every scenario")
    scenarios = problem.scenarios()
    table = with_table_feedforward("ff", control_context(problem), None)
    sim = simulate(problem, table, scenarios=scenarios, table_V=opt.u_cmd_V)
    ev = run_metrics(problem, sim)
    index = worst_scenario({"scenario_rms_m": ev["rms_m"]})
    (ctx.files_dir / "timeseries").mkdir(parents=True)
    for label, i in (("nominal", 0), ("worst", index)):
        write_series(ctx.files_dir / SERIES[label], sim, i, problem, OPTIMAL_FF, label, i,
                     scenarios[i])
    (ctx.files_dir / OPTIMAL_FF).mkdir()
    summary = {"scenario": 0, "overrides": {}, "status": opt.status,
               "predicted_rms_m": float(opt.rms_m[0]), "simulated_rms_m": ev["rms_m"][0]}
    wave = table_document(opt.u_cmd_V, problem, period_s=problem.Ts_s, source=OPTIMAL_FF,
                          base="ff", result=summary)
    (ctx.files_dir / TABLE_FILE).write_text(table_text(wave), encoding="utf-8")

    period = problem.reference_period_s()
    if period is not None and period > sim.t_s[-1] - sim.t_s[0]:
        period = None

    def metrics_of(row):
        try:
            return tracking_metrics(sim.t_s, sim.r_m, sim.x_m[row], sim.u_V[row],
                                    period_s=period).to_dict()
        except StudioError as exc:
            return {"available": False, "reason": str(exc)[:300]}

    rms = ev["rms_m"]
    return {"controller": OPTIMAL_FF,
            "solver": {"status": opt.status, "iterations": int(opt.iterations),
                       "evaluations": int(opt.evaluations), "hessian": opt.hessian,
                       "wall_s": float(opt.wall_s), "predicted_rms_m": float(opt.rms_m[0]),
                       "start_rms_m": float(opt.start_rms_m[0])},
            "scenario_rms_m": rms, "scenario_pp_m": ev["pp_m"],
            "nominal_rms_m": rms[0], "worst_rms_m": float(max(rms)),
            "mean_rms_m": float(np.mean(rms)), "metrics": metrics_of(0),
            "worst_scenario": {"index": index, "overrides": scenarios[index],
                               "metrics": metrics_of(index)},
            "u_min_V": ev["u_min_V"], "u_max_V": ev["u_max_V"],
            "saturation_fraction": ev["saturation_fraction"], "scenarios": scenarios,
            "accuracy": sim.accuracy, "timeseries": dict(SERIES), "table_file": TABLE_FILE}
