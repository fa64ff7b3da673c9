"""``studio bench scan``: the fast periodic scan, learning against fixed-structure loops.

On ``problems/scan.toml`` (the P-841-class stage, a 100 Hz triangle from rest, +-5 % corners on
gain, stiffness and b1) the same run measures the fixed-structure loops the studio designs
without tuning (the inverse feedforward ``ff``, the damped tracking loop ``damped-pi``), the
tuned repetitive controller ``rc`` and ``ilc`` after ``trials`` trials, each over every
scenario.  Targets (from the fast-scan requirements, measured, never asserted in a timed test):
``ilc`` worst RMS <= 1 nm after at most 10 trials and >= 50x below the best fixed-structure loop;
``rc`` worst <= 3 nm in steady state.  The RMS is over the whole horizon (``x - r`` at every
sample) unless named ``steady``: the last period.  For ``rc`` the steady state is measured on the
same reference extended until the per-period worst RMS has settled
(:func:`studio.controllers.repetitive.steady_state_run`; the curve and the period count are in
its row, its scenario runs are those of the extended horizon), because the problem's five
periods end while the repetitive loop is still learning.  Alongside stands the causal floor: the
samples before the first command can act (the loop's relative delay) leave ``x = 0`` whatever
any controller does; on this reference (it leaves 0 at full speed) they alone give 2.7 nm RMS
over the horizon.  So every row also carries the RMS over the samples a command can reach
(``reachable_*``: from sample ``shift`` on, the error lifted ILC is defined on and learns), and
the ILC targets are judged there, the whole-horizon numbers and the floor standing beside them.
Every scenario's run is written under ``<out stem>/<controller>/`` by
:func:`studio.scenario_runs.write_scenario_runs`, so every number re-derives from its voltage.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from studio.errors import StudioError

__all__ = ["run_bench_scan"]


def _rms(res) -> np.ndarray:
    return np.sqrt(np.mean((res.x_m - res.r_m[None, :]) ** 2, axis=1))


def _steady(res, n_period: int) -> np.ndarray:
    e = res.x_m[:, -n_period:] - res.r_m[None, -n_period:]
    return np.sqrt(np.mean(e ** 2, axis=1))


def _rc_design(best: dict) -> dict:
    """The tuned repetitive controller's structure and learning filter, JSON-ready."""
    rc = best["controller"]
    return {"lead_samples": rc.lead_samples, "q_sections": rc.q_sections,
            "q_filter": rc.q_filter, "q_cutoff_Hz": best["q_cutoff_Hz"],
            "learning": rc.learning, "inject": rc.inject,
            "learning_filter": best["learning_filter"], "stability": best["stability"],
            "contraction": best["contraction"],
            "predicted_steady_worst_rms_m": best["predicted_steady_worst_rms_m"],
            "candidates": best["candidates"]}


def _record_steady(row: dict, steady: dict) -> None:
    """The rc row's steady state from the extended run (the problem's own horizon ends before
    the repetitive loop has converged; its last period stays as ``horizon_last_period_*``)."""
    st = np.asarray(steady["steady_rms_m"])
    row.update({"horizon_last_period_nominal_rms_m": row["steady_nominal_rms_m"],
                "horizon_last_period_worst_rms_m": row["steady_worst_rms_m"],
                "steady_nominal_rms_m": float(st[0]), "steady_worst_rms_m": float(st.max()),
                "steady_periods": steady["periods"], "steady_settled": steady["settled"],
                "steady_settle_change": steady["settle_change"],
                "steady_duration_s": steady["problem"].reference.duration_s,
                "steady_runs_horizon": "extended",
                "steady_per_period_worst_rms_m": steady["per_period_worst_rms_m"],
                "steady_per_period_nominal_rms_m": steady["per_period_nominal_rms_m"]})


def run_bench_scan(out_path="results/bench/scan.json", force: bool = False,
                   problem_path: str | None = None, max_iter: int | None = None,
                   progress=None) -> dict:
    """Run the benchmark and write its JSON (``max_iter``: ILC trials, default 10)."""
    from studio.controllers.registry import build_controller
    from studio.controllers.repetitive import memory_report, tune_rc
    from studio.learning.ilc import causal_floor_rms_m, rms_from_sample_m, run_ilc
    from studio.learning.trial_files import write_trials
    from studio.outputs import check_out_file, check_target, write_text
    from studio.problem import load_problem
    from studio.scenario_runs import write_scenario_runs
    from studio.simulate import simulate

    out = Path(out_path)
    check_out_file(out, force)
    runs_dir = out.with_suffix("")
    problem = load_problem(problem_path or "problems/scan.toml")
    period = problem.reference_period_s()
    if period is None:
        raise StudioError("bench scan needs a periodic reference", where=str(problem.path))
    n_period = int(round(period / problem.Ts_s))
    trials = int(max_iter or 10)
    for name in ("ff", "damped-pi", "rc", "ilc"):
        check_target(runs_dir / name, force, "scenario runs")
    say = (lambda s: print(s, flush=True)) if progress else (lambda s: None)
    scen = problem.scenarios()
    rows, wall, results = {}, {}, {}

    def record(name, res, extra=None):
        r, st = _rms(res), _steady(res, n_period)
        rows[name] = {"nominal_rms_m": float(r[0]), "worst_rms_m": float(r.max()),
                      "steady_nominal_rms_m": float(st[0]), "steady_worst_rms_m": float(st.max()),
                      "runs": str(runs_dir / name), **(extra or {})}
        results[name] = res
        say(f"{name}: worst {r.max() * 1e9:.3f} nm, steady worst {st.max() * 1e9:.3f} nm")

    for name in ("ff", "damped-pi"):
        t0 = time.perf_counter()
        ctrl = build_controller(problem, name)
        res = simulate(problem, ctrl, scenarios=scen)
        wall[name] = time.perf_counter() - t0
        write_scenario_runs(runs_dir / name, res, problem, force=force,
                            document={"params": dict(ctrl.params)})
        record(name, res)
    t0 = time.perf_counter()
    best = tune_rc(problem, scenarios=scen)
    wall["rc"] = time.perf_counter() - t0
    rc, steady = best["controller"], best["steady_run"]
    rc_design = _rc_design(best)
    # the steady state is measured on the reference extended until the per-period worst RMS
    # has settled; the runs written are those of the extended horizon, so it re-derives
    write_scenario_runs(runs_dir / "rc", steady["result"], steady["problem"], force=force,
                        document={"params": dict(rc.params), "duration_s":
                                  steady["problem"].reference.duration_s, **rc_design})
    own = simulate(problem, rc, scenarios=scen)
    record("rc", own, {"memory": memory_report(rc), "design": rc_design})
    _record_steady(rows["rc"], steady)
    say(f"rc: steady worst {rows['rc']['steady_worst_rms_m'] * 1e9:.3f} nm over "
        f"{steady['periods']} periods")
    t0 = time.perf_counter()
    ilc = run_ilc(problem, "ff", trials=trials, scenarios=scen, progress=say if progress else None)
    wall["ilc"] = time.perf_counter() - t0
    write_trials(runs_dir / "ilc", ilc, problem, force=force)
    record("ilc", ilc.last, {"trials": trials, "worst_rms_m_per_trial":
                             ilc.rms_m.max(axis=1).tolist(), "design": {
                                 k: v for k, v in ilc.design.to_dict().items()
                                 if k != "candidates"}})
    r = problem.reference_m()
    shift = ilc.design.shift
    floor = causal_floor_rms_m(r, shift)
    for name, res in results.items():   # the same samples for every row
        reach = rms_from_sample_m(res.r_m, res.x_m, shift)
        rows[name].update({"reachable_nominal_rms_m": float(reach[0]),
                           "reachable_worst_rms_m": float(reach.max())})
    rows["ilc"]["reachable_worst_rms_m_per_trial"] = ilc.reachable_rms_m.max(axis=1).tolist()
    fixed = min(rows[n]["worst_rms_m"] for n in ("ff", "damped-pi"))
    fixed_reach = min(rows[n]["reachable_worst_rms_m"] for n in ("ff", "damped-pi"))
    fixed_steady = min(rows[n]["steady_worst_rms_m"] for n in ("ff", "damped-pi"))
    ilc_reach = rows["ilc"]["reachable_worst_rms_m"]
    say(f"ilc from sample {shift}: worst {ilc_reach * 1e9:.3f} nm; the best fixed loop "
        f"{fixed_reach * 1e9:.3f} nm")
    doc = {
        "problem": problem.name, "problem_sha256": problem.sha256, "seed": problem.seed,
        "cpu_count": os.cpu_count(), "samples": int(r.size), "period_samples": n_period,
        "causal_floor_rms_m": floor, "reachable_from_sample": int(shift),
        "rows": rows, "wall_s": wall,
        "targets": {
            "ilc_worst_le_1nm": {"measured_over": f"samples {shift} to {r.size - 1} (reachable)",
                                 "reachable_worst_rms_m": ilc_reach, "target_m": 1e-9,
                                 "meets": ilc_reach <= 1e-9,
                                 "trials": trials,
                                 "whole_horizon_worst_rms_m": rows["ilc"]["worst_rms_m"],
                                 "whole_horizon_meets": rows["ilc"]["worst_rms_m"] <= 1e-9,
                                 "causal_floor_rms_m": floor,
                                 "whole_horizon_at_causal_floor_within_5pct":
                                     rows["ilc"]["worst_rms_m"] <= 1.05 * floor},
            "ilc_50x_below_best_fixed": {"measured_over": "the reachable samples",
                                         "ratio": fixed_reach / ilc_reach,
                                         "meets": fixed_reach >= 50 * ilc_reach,
                                         "whole_horizon_ratio": fixed / rows["ilc"]["worst_rms_m"],
                                         "steady_ratio": fixed_steady
                                         / rows["ilc"]["steady_worst_rms_m"]},
            "rc_steady_worst_le_3nm": {"steady_worst_rms_m": rows["rc"]["steady_worst_rms_m"],
                                       "target_m": 3e-9,
                                       "meets": rows["rc"]["steady_worst_rms_m"] <= 3e-9},
        },
    }
    write_text(out, json.dumps(doc, indent=2, default=float) + "\n", force=force)
    return doc
