"""The learning stage of ``studio run``: iterative learning control of a voltage table.

``[flow] controllers`` naming ``"ilc"`` adds the stage ``learn:ilc``: :func:`stage_learn_ilc`
runs :func:`studio.learning.ilc.run_ilc` on the model the controllers are designed on (the same
rule as the tuning and simulation stages: the problem's model or the identified one), the
trials on the truth in every variation scenario, with ``[flow] ilc_trials`` trials on the table
host ``[flow] ilc_base`` (its tuned parameters if it is a feedback controller).  Its files, in
the report's layout::

    timeseries/ilc.parquet, timeseries/ilc_worst.parquet
                        the last trial, nominal and in its worst scenario (the columns and
                        metadata of every controller's series, :func:`studio.flow.stages.write_series`)
    ilc/tables.parquet  t_s (s) and every scenario's learned table v<index>_V (V): the table
                        after the last trial's update, what the next trial plays
    ilc/table.json      the nominal table as a wave-table file (:mod:`studio.controllers.table_file`),
                        for ``studio codegen table --table``
"""

from __future__ import annotations

import numpy as np

from studio.flow.options import ILC, FlowOptions
from studio.flow.runner import StageContext
from studio.flow.stages import worst_scenario, write_series
from studio.outputs import write_parquet

__all__ = ["TABLES_FORMAT", "TABLES_FILE", "TABLE_FILE", "SERIES", "stage_learn_ilc"]

#: format tag (file metadata ``format``) of ``ilc/tables.parquet``
TABLES_FORMAT = "piezo-studio/ilc-tables/1"
#: where the stage's files go in a report
TABLES_FILE = "ilc/tables.parquet"
TABLE_FILE = "ilc/table.json"
SERIES = {"nominal": f"timeseries/{ILC}.parquet", "worst": f"timeseries/{ILC}_worst.parquet"}


def _rms(res) -> np.ndarray:
    """RMS of ``x - r`` over the horizon per scenario, m (as :func:`run_ilc` reports it)."""
    return np.sqrt(np.mean((res.x_m - res.r_m[None, :]) ** 2, axis=1))


def stage_learn_ilc(problem, options: FlowOptions, base_tuned: dict | None,
                    ctx: StageContext) -> dict:
    """Stage ``learn:ilc``: learn every scenario's voltage table over ``options.ilc_trials``
    trials and write the files of the module docstring into ``ctx.files_dir``.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem with the design model the flow's other stages use (trials run on its truth).
    options : FlowOptions
        ``ilc_trials`` and ``ilc_base``.
    base_tuned : dict or None
        The tuning result of ``options.ilc_base`` (None for ``"ff"``, the table alone).
    ctx : StageContext

    Returns
    -------
    dict
        ``base``, ``trials``, ``start``, ``rms_m_per_trial`` (trials + 1 rows of one RMS per
        scenario, m; row 0 the starting table), ``first_trial`` and ``nominal_rms_m`` /
        ``worst_rms_m`` (after the last trial, m), ``worst_scenario`` (index, overrides,
        metrics), ``metrics`` (nominal, last trial), ``design`` (gain, Q cutoff as a fraction of
        Nyquist and in Hz, ``rho_rel``, ``shift`` in samples, ``contraction`` and
        ``predicted_rms_m`` per scenario), ``seeds`` (sensor noise of every trial), the files;
        ``reachable_rms_m_per_trial`` / ``reachable_worst_rms_m`` (m): the same RMS from sample
        ``reachable_from_sample`` (the shift) on, the samples a command can reach, and
        ``causal_floor_rms_m``, what the samples before it alone give over the horizon.
    """
    from studio.controllers.table_file import table_document, table_text
    from studio.errors import StudioError
    from studio.learning.ilc import causal_floor_rms_m, run_ilc
    from studio.metrics import tracking_metrics

    base = options.ilc_base
    params = dict(base_tuned["params"]) if base_tuned is not None else None
    structure = dict(base_tuned.get("options") or {}) if base_tuned is not None else {}
    trials = int(options.ilc_trials)
    seen = [0]

    def progress(line: str) -> None:
        if line.startswith("ilc trial"):
            seen[0] += 1
        ctx.report(seen[0], trials + 1, line[:100])

    ctx.report(0, trials + 1, f"learn ilc on {base}: designing the learning law")
    # a base without feedback has |L| = 0 in its linearisation: expected, not news
    with np.errstate(divide="ignore", invalid="ignore"):
        res = run_ilc(problem, base, params, trials=trials, progress=progress, **structure)
    last = res.last
    rms_last = _rms(last)
    index = worst_scenario({"scenario_rms_m": rms_last.tolist()})
    scenarios = list(res.scenarios)
    series_dir = ctx.files_dir / "timeseries"
    series_dir.mkdir(parents=True)
    for label, i in (("nominal", 0), ("worst", index)):
        write_series(ctx.files_dir / SERIES[label], last, i, problem, ILC, label, i,
                     scenarios[i])
    (ctx.files_dir / "ilc").mkdir()
    tables = {"t_s": last.t_s}
    tables.update({f"v{i}_V": res.tables_V[i] for i in range(len(scenarios))})
    write_parquet(ctx.files_dir / TABLES_FILE, tables, metadata={
        "format": TABLES_FORMAT, "problem": problem.name, "base": base,
        "columns": "t_s: time (s); v<i>_V: scenario i's learned table (V), the command of "
                   "every sample after the last trial's update (what the next trial plays)"})
    summary = {"trials": trials, "start": res.start, "scenario": 0, "overrides": {},
               "rms_m_per_trial": res.rms_m[:, 0].tolist(),
               "note": "the table after the last trial's update: what the next trial plays"}
    wave = table_document(res.tables_V[0], problem, period_s=problem.Ts_s, source="ilc",
                          base=base, result=summary)
    (ctx.files_dir / TABLE_FILE).write_text(table_text(wave), encoding="utf-8")

    period = problem.reference_period_s()
    if period is not None and period > last.t_s[-1] - last.t_s[0]:
        period = None

    def metrics_of(row):
        try:
            return tracking_metrics(last.t_s, last.r_m, last.x_m[row], last.u_V[row],
                                    period_s=period).to_dict()
        except StudioError as exc:
            return {"available": False, "reason": str(exc)[:300]}

    design = res.design.to_dict()
    candidates = design.pop("candidates")
    design["candidates_checked"] = sum(1 for c in candidates if "contraction" in c)
    design["candidates"] = len(candidates)
    return {"controller": ILC, "base": base, "base_params": params or {},
            "base_options": structure, "start": res.start, "trials": trials,
            "rms_m_per_trial": res.rms_m.tolist(),
            "first_trial": {"nominal_rms_m": float(res.rms_m[0, 0]),
                            "worst_rms_m": float(np.max(res.rms_m[0]))},
            "nominal_rms_m": float(res.rms_m[-1, 0]), "worst_rms_m": res.worst_rms_m,
            "reachable_from_sample": int(res.design.shift),
            "reachable_rms_m_per_trial": res.reachable_rms_m.tolist(),
            "reachable_worst_rms_m": float(np.max(res.reachable_rms_m[-1])),
            "causal_floor_rms_m": causal_floor_rms_m(last.r_m, res.design.shift),
            "voltage_range_V": list(res.voltage_range_V),
            "bounded_steps": list(res.bounded_steps), "guard": dict(res.guard),
            "metrics": metrics_of(0),
            "worst_scenario": {"index": index, "overrides": scenarios[index],
                               "metrics": metrics_of(index)},
            "u_max_V": float(np.max(last.u_V)), "u_min_V": float(np.min(last.u_V)),
            "design": design, "seeds": list(res.seeds), "scenarios": scenarios,
            "accuracy": dict(last.accuracy),
            "timeseries": dict(SERIES), "tables": TABLES_FILE, "table_file": TABLE_FILE,
            "wall_s": res.wall_s}
