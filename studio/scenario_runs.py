"""Every scenario of a run, written so that anyone can re-simulate each corner from its voltage.

``DIR/<index>.csv`` holds scenario ``index``'s ``t_s,r_m,x_m,y_m,u_V`` (row k: ``x(t_k)``, the
measurement ``y_k`` and the voltage applied over ``[t_k, t_k + Ts)``; ``repr`` floats, so a reload
is bit-identical) and ``DIR/scenarios.json`` each scenario's parameter overrides and RMS
tracking error (``x - r`` over the whole horizon), with the problem's name, hash and seed and
whatever the caller adds (the controller, its parameters, an ILC run's trials; more CSV or JSON
files, such as an ILC run's ``tables.csv`` and ``table.json``).  The directory is
staged and published at once (:class:`studio.outputs.StagedDirectory`): never half written, never
over an earlier run without ``force``.
"""

from __future__ import annotations

import json

import numpy as np

from studio.outputs import StagedDirectory, csv_text, json_safe

__all__ = ["write_scenario_runs"]


def write_scenario_runs(directory, result, problem, *, document: dict | None = None,
                        per_scenario: list[dict] | None = None, extra_csv: dict | None = None,
                        extra_text: dict | None = None, force: bool = False,
                        what: str = "scenario runs"):
    """Write ``result`` (a :class:`studio.simulate.SimResult` of S scenarios) into ``directory``.

    Parameters
    ----------
    directory : str or os.PathLike
    result : studio.simulate.SimResult
    problem : studio.problem.Problem
    document : dict, optional
        More top-level entries of ``scenarios.json``.
    per_scenario : list of dict, optional
        More entries for each scenario's record (one dict per scenario).
    extra_csv : dict, optional
        File name -> columns (name -> array) of more CSV files.
    extra_text : dict, optional
        File name -> text (UTF-8) of more files, already formatted (a JSON document, say).
    force : bool
        Replace an earlier run's files.
    what : str
        What the directory holds, for messages.

    Returns
    -------
    pathlib.Path
    """
    S = len(result.scenarios)
    rms = np.sqrt(np.mean((result.x_m - result.r_m[None, :]) ** 2, axis=1))
    records = []
    for i, s in enumerate(result.scenarios):
        rec = {"index": i, "file": f"{i}.csv", "overrides": dict(s), "rms_m": float(rms[i])}
        if per_scenario:
            rec.update(per_scenario[i])
        records.append(rec)
    doc = {"problem": problem.name, "problem_sha256": problem.sha256, "seed": problem.seed,
           "Ts_s": float(problem.Ts_s), "controller": result.controller,
           "columns": ["t_s", "r_m", "x_m", "y_m", "u_V"]}
    doc.update(document or {})
    doc["worst_rms_m"] = float(rms.max())
    doc["scenarios"] = records
    with StagedDirectory(directory, force=force, what=what) as stage:
        for i in range(S):
            (stage.path / f"{i}.csv").write_text(csv_text(
                {"t_s": result.t_s, "r_m": result.r_m, "x_m": result.x_m[i],
                 "y_m": result.y_m[i], "u_V": result.u_V[i]}))
        for name, cols in (extra_csv or {}).items():
            (stage.path / name).write_text(csv_text(cols))
        for name, text in (extra_text or {}).items():
            (stage.path / name).write_text(text, encoding="utf-8")
        (stage.path / "scenarios.json").write_text(json.dumps(json_safe(doc), indent=2) + "\n")
        return stage.publish()
