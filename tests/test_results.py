"""The committed reports under results/ are what they claim: their time series (nominal and
worst scenario of every controller) are the truth's response to their own applied voltage,
within the simulation's 0.02 nm RMS, re-derived here with an integrator other than the one that
made them (classical RK4 at fine sub-steps against the exponential integrator at a few).

A truth whose hysteresis is kinked (play operators that stick and slide: Prandtl-Ishlinskii) is
the exception: RK4 on its rate form is only first-order accurate where an operator saturates
(see :class:`studio.models.prandtl_ishlinskii.PrandtlIshlinskii`), so its reference is the
exponential integrator, exact along each monotone leg, at four times its reference sub-steps
(each reversal located inside a sub-step)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REPORTS = sorted(p.parent for p in (ROOT / "results").glob("*/manifest.json"))
TOLERANCE_M = 2e-11


def _series(report: Path):
    m = json.loads((report / "manifest.json").read_text())
    for rel in sorted(m["hash"]["timeseries"]):
        if rel.startswith("timeseries/"):
            yield m, rel


CASES = [(r, rel) for r in REPORTS for _, rel in _series(r)]


@pytest.mark.slow
@pytest.mark.skipif(not CASES, reason="no committed report under results/")
@pytest.mark.parametrize("report, rel", CASES, ids=[f"{r.name}/{rel}" for r, rel in CASES])
def test_committed_series_replay_within_the_tolerance(report, rel):
    from studio.outputs import parquet_metadata, read_parquet
    from studio.problem import load_problem
    from studio.simulate import replay

    manifest = json.loads((report / "manifest.json").read_text())
    problem = load_problem(ROOT / manifest["problem"]["path"])
    cols = read_parquet(report / rel)
    meta = parquet_metadata(report / rel)
    overrides = json.loads(meta.get("scenario_overrides", "{}"))
    plant = problem.truth_plant()
    kinked = plant.hysteresis is not None and plant.hysteresis.kinked
    x = replay(plant, problem.Ts_s, cols["u_V"], plant.param_vector(overrides),
               (4 if kinked else 2) * plant.reference_substeps(problem.Ts_s),
               "exp" if kinked else "rk4")[0]
    rms = float(np.sqrt(np.mean((cols["x_m"] - x) ** 2)))
    stated = _stated_accuracy(report, rel, meta)
    if stated is not None and not stated["converged"]:
        # a run its own check could not converge within the sub-step cap (a loop the truth
        # destabilises, ringing at a platform mode): the report says so, with the deviation it
        # measured, and that deviation is what the independent replay must confirm
        assert "NOT within the tolerance" in (report / "REPORT.md").read_text()
        assert rms < 1.5 * stated["rms_m"], (
            f"{rel}: {rms:.3g} m RMS from the replay, the report states {stated['rms_m']:.3g} m")
        return
    assert rms < TOLERANCE_M, f"{rel}: {rms:.3g} m RMS from the replay of its own voltage"


def _stated_accuracy(report: Path, rel: str, meta: dict):
    """The accuracy ``results.json`` states for series ``rel`` (its own check against a replay,
    for the scenario the file holds), or None where it states none."""
    results = json.loads((report / "results.json").read_text())
    name, label = meta.get("controller"), meta.get("scenario")
    if name == "ilc":
        acc = (results.get("ilc") or {}).get("accuracy") or {}
        index = int(meta.get("scenario_index", 0))
        if not acc:
            return None
        per = acc.get("scenario_rms_dx_m") or [acc["rms_dx_m"]]
        return {"converged": bool(per[index] <= acc["tolerance_m"]), "rms_m": per[index]}
    acc = ((results.get("controllers") or {}).get(name) or {}).get("accuracy", {}).get(label)
    if not acc:
        return None
    return {"converged": bool(acc["converged"]), "rms_m": acc["rms_dx_m"]}
