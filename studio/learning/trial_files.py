"""The files of an ILC run: every scenario's last trial, the learned tables, the learning law and
the nominal table as a wave-table file, so that every reported number re-derives from its
applied voltage."""

from __future__ import annotations

__all__ = ["write_trials"]


def write_trials(directory, result, problem, force: bool = False):
    """Write an ILC run (a :class:`studio.learning.ilc.ILCResult`) so that every number can be
    re-derived from its applied voltage
    (:func:`studio.scenario_runs.write_scenario_runs`): ``DIR/<index>.csv`` of the last trial,
    ``DIR/tables.csv`` (``t_s`` and every scenario's next table ``v<index>_V``),
    ``DIR/scenarios.json`` with the RMS of every trial, the noise seeds and the learning law, and
    ``DIR/table.json``: the nominal scenario's (index 0) learned table ``v0_V`` as a wave-table
    file (:mod:`studio.controllers.table_file`, source ``"ilc"``, base the feedback under the
    table, with its first table ``start_V`` and learned correction ``dv_V``), for ``studio
    codegen table --table DIR/table.json [--learning DIR]``."""
    from studio.controllers.table_file import table_document, table_text
    from studio.scenario_runs import write_scenario_runs

    res = result.last
    tables = {"t_s": res.t_s}
    tables.update({f"v{i}_V": result.tables_V[i] for i in range(len(result.scenarios))})
    doc = {"controller": "ilc", "base": result.controller, "start": result.start,
           "trials": int(result.rms_m.shape[0] - 1), "seeds": result.seeds,
           "design": result.design.to_dict()}
    per = [{"rms_m_per_trial": result.rms_m[:, i].tolist()}
           for i in range(len(result.scenarios))]
    if result.voltage_range_V is not None:
        doc.update({"voltage_range_V": list(result.voltage_range_V),
                    "bounded_steps": list(result.bounded_steps)})
    if result.reachable_rms_m is not None:
        doc["reachable_from_sample"] = int(result.design.shift)
        for i, d in enumerate(per):
            d["reachable_rms_m_per_trial"] = result.reachable_rms_m[:, i].tolist()
    summary = {"trials": doc["trials"], "start": result.start, "scenario": 0,
               "overrides": dict(result.scenarios[0]),
               "rms_m_per_trial": result.rms_m[:, 0].tolist(),
               "note": "the table after the last trial's update: what the next trial plays"}
    learned = {} if result.start_V is None else {"start_V": result.start_V[0],
                                                  "dv_V": result.dv_V[0]}
    wave = table_document(result.tables_V[0], problem, period_s=problem.Ts_s, source="ilc",
                          base=result.controller, result=summary, **learned)
    return write_scenario_runs(directory, res, problem, document=doc, per_scenario=per,
                               extra_csv={"tables.csv": tables},
                               extra_text={"table.json": table_text(wave)}, force=force,
                               what="ILC trials")
