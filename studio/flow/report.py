"""The report of ``studio run``: REPORT.md, report.html, results.json, manifest.json, figures.

A report directory is meant to be committed: it holds each result once and names no file of
the machine that made it (paths are relative to the report or to the repository)::

    REPORT.md, report.html      the report (the HTML links the PNGs of figures/)
    results.json                every number of the run
    manifest.json               versions, platform, commit, seeds, wall times, hashes
    figures/<name>.png          each figure once
    timeseries/<c>.parquet      controller c, nominal plant, full rate
    timeseries/<c>_worst.parquet     the same in c's worst scenario (index and overrides in the
                                file's metadata and in results.json, controllers.<c>.worst_scenario)
    identification/{train,validation,validation_fit}.parquet
    c/best/<prefix>/, c/dsp/<prefix>/    the exported and verified C
    timeseries/ilc.parquet, timeseries/ilc_worst.parquet, ilc/tables.parquet, ilc/table.json
                                with "ilc" in [flow] controllers: the last learning trial and
                                the learned tables (:mod:`studio.flow.learning`; results.json
                                ``ilc``)
    timeseries/optimal-ff.parquet, timeseries/optimal-ff_worst.parquet, optimal-ff/table.json
                                with "optimal-ff" in [flow] controllers: the nominal optimal
                                feedforward played open loop, and its table
                                (:mod:`studio.flow.optimal`; results.json ``optimal_ff``)

Every series is zstd-compressed Parquet (:func:`studio.outputs.write_parquet`) and its columns are
hashed in ``manifest.json`` (``hash.timeseries``), as are ``results.json`` and each of its
sections; ``studio run --check DIR`` (:mod:`studio.flow.check`) runs the flow again and compares.
"""

from __future__ import annotations

import json
import time
from datetime import datetime, timezone
from pathlib import Path

from studio.flow.stages import validation_fits
from studio.outputs import json_safe, read_parquet, write_parquet

__all__ = ["TuneView", "write_report"]

class TuneView:
    """Attribute view of a cached tuning result, for :class:`studio.tune.compare.Comparison`."""

    def __init__(self, d: dict):
        self._d = d

    def __getattr__(self, name):
        try:
            return self._d[name]
        except KeyError:
            raise AttributeError(name) from None

    def to_dict(self) -> dict:
        return dict(self._d)


def write_report(problem, options, results, runner, staging: Path, cache, t_start, t_report):
    """Write the report's documents, figures and series into ``staging``.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem of the run.
    options : studio.flow.options.FlowOptions
        Its flow settings.
    results : dict
        ``results.json`` (the run's numbers).
    runner : studio.flow.runner.Runner
        The stage runner (its records are the manifest's stages).
    staging : pathlib.Path
        The report directory being built; the stages' files are in it already.
    cache : studio.flow.cache.StageCache or None
        The stage cache (its directory goes into the manifest).
    t_start, t_report : float
        ``time.perf_counter()`` at the start of the run and of the report, s.

    Returns
    -------
    dict
        ``manifest.json``.
    """
    from studio.report.build import build_document
    from studio.report.html import render_html
    from studio.report.manifest import build_manifest
    from studio.report.markdown import render_markdown

    series = {}
    for name in results["controllers"]:
        for rel in results["controllers"][name]["timeseries"].values():
            series[rel] = read_parquet(staging / rel)
    learned = results.get("ilc")
    if learned is not None:
        for rel in (*learned["timeseries"].values(), learned["tables"]):
            series[rel] = read_parquet(staging / rel)
    optimal = results.get("optimal_ff")
    if optimal is not None:
        for rel in optimal["timeseries"].values():
            series[rel] = read_parquet(staging / rel)
    records = {}
    for part in ("train", "validation"):
        rel = f"identification/{part}.parquet"
        records[part] = series[rel] = read_parquet(staging / rel)
    fits = validation_fits(problem, results, records["validation"])
    rel = "identification/validation_fit.parquet"
    write_parquet(staging / rel, fits, metadata={
        "format": "piezo-studio/validation-fit/1", "problem": problem.name,
        "columns": "the validation record (t_s, input, x_m) and the displacement (m) of the "
                   "least-squares (x_lsq_m) and swarm (x_pso_m) models simulated on its input"})
    series[rel] = fits

    doc = build_document(problem, options, results, series)
    figdir = staging / "figures"
    figdir.mkdir(exist_ok=True)
    for fig in doc.figures:
        (figdir / f"{fig.name}.png").write_bytes(fig.png)
    (staging / "REPORT.md").write_text(render_markdown(doc), encoding="utf-8")
    (staging / "report.html").write_text(render_html(doc), encoding="utf-8")
    (staging / "results.json").write_text(
        json.dumps(json_safe(results), indent=1, allow_nan=False) + "\n", encoding="utf-8")

    seeds = {"problem": problem.seed, "record": results["identification"]["record"]["seeds"],
             "pso": problem.seed, "sensor_noise": problem.seed, "tuning": problem.seed}
    if learned is not None:
        seeds["ilc_trials"] = learned["seeds"]
    stages = list(runner.records)
    stages.append({"name": "report", "key": None, "cached": False,
                   "wall_s": time.perf_counter() - t_report})
    manifest = build_manifest(
        problem=problem, stages=stages, total_wall_s=time.perf_counter() - t_start,
        results=json_safe(results), timeseries=series,
        seeds=seeds,
        options=options.to_dict(), cache_dir=cache.root if cache is not None else None,
        finished_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"))
    (staging / "manifest.json").write_text(
        json.dumps(json_safe(manifest), indent=1, allow_nan=False) + "\n",
        encoding="utf-8")
    return manifest
