"""``studio bench device``: learning on the GCS simulator against the simulated ILC trials.

On ``problems/scan.toml`` the same run (1) learns every variation scenario's table in simulation
(:func:`studio.learning.ilc.run_ilc`, what ``studio tune ilc`` reports) and (2) learns again
through the device path for every scenario: PIPython's ``GCSDevice`` over TCP to the studio's
GCS simulator of that scenario's stage (:mod:`studio.device`), the trials played, recorded,
updated on the host and uploaded, with the same learning law.  Target (the deployment
requirement): the device's RMS after the same number of trials within 10 % of the simulated
one, per scenario.  The device measures ``r - y`` (its sensor); the simulation reports
``r - x``; both are written, with the simulation's ``r - y`` beside them.

Every scenario's last device trial is written under ``<out stem>/<index>/`` (``0.csv``
``t_s,r_m,x_m,y_m,u_V``, ``device.json``, ``table.json``), the simulated trials under
``<out stem>/simulated/`` (:func:`studio.learning.trial_files.write_trials`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

__all__ = ["run_bench_device", "TOLERANCE"]

#: the device's RMS after N trials may differ from the simulated one by this fraction
TOLERANCE = 0.10
#: how long a simulated run may take beyond its duration, s (it is computed, not timed)
SIM_TIMEOUT_S = 600.0


def run_bench_device(out_path="results/bench/device.json", force: bool = False,
                     problem_path: str | None = None, max_iter: int | None = None,
                     progress=None) -> dict:
    """Run the benchmark and write its JSON (``max_iter``: ILC trials, default 10)."""
    from studio.device.deploy import learn_on_device, write_run
    from studio.device.server import DeviceServer
    from studio.device.session import DeviceSession, connect, disconnect
    from studio.device.simulator import SimulatedController
    from studio.learning.ilc import run_ilc
    from studio.learning.trial_files import write_trials
    from studio.outputs import check_out_file, check_target, write_text
    from studio.problem import load_problem

    out = Path(out_path)
    check_out_file(out, force)
    runs_dir = out.with_suffix("")
    check_target(runs_dir, force, what="the benchmark's runs")
    problem = load_problem(problem_path or "problems/scan.toml")
    trials = int(max_iter or 10)
    import sys

    def say(msg: str) -> None:
        if progress:
            print(f"  {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    sim = run_ilc(problem, "ff", trials=trials, progress=say)
    wall_sim = time.perf_counter() - t0
    write_trials(runs_dir / "simulated", sim, problem, force=force)
    rows = []
    t0 = time.perf_counter()
    for i, scen in enumerate(sim.scenarios):
        server = DeviceServer(SimulatedController(problem, scenario=i, realtime=False))
        server.start()
        try:
            dev = connect(sim=server)
            try:
                spec = dataclasses.replace(problem.device_spec(), timeout_s=SIM_TIMEOUT_S)
                session = DeviceSession(dev, spec, problem.Ts_s)
                got = learn_on_device(problem, session, trials=trials, design=sim.design)
                doc = {"action": "learn", "scenario": i, "overrides": scen, **got.to_dict(),
                       "files": "0.csv is the last trial"}
                write_run(runs_dir / str(i), problem, session, got.traces[-1:], doc,
                          table_V=got.tables_V[-1], force=force)
            finally:
                disconnect(dev)
        finally:
            server.close()
        sim_x, dev_y = float(sim.rms_m[-1, i]), float(got.rms_m[-1])
        sim_y = float(np.sqrt(np.mean((sim.last.r_m - sim.last.y_m[i]) ** 2)))
        rows.append({"scenario": i, "overrides": scen, "trials_played": len(got.rms_m),
                     "simulated_rms_m_per_trial": sim.rms_m[:, i].tolist(),
                     "device_rms_m_per_trial": list(got.rms_m),
                     "simulated_rms_m": sim_x, "simulated_rms_y_m": sim_y,
                     "device_rms_m": dev_y, "relative_difference": dev_y / sim_x - 1.0,
                     "within_tolerance": abs(dev_y / sim_x - 1.0) <= TOLERANCE,
                     "stopped": got.stopped})
        say(f"scenario {i}: device {dev_y * 1e9:.3f} nm, simulated {sim_x * 1e9:.3f} nm")
    wall_dev = time.perf_counter() - t0
    worst = max(abs(r["relative_difference"]) for r in rows)
    doc = {"benchmark": "device", "problem": problem.name, "problem_sha256": problem.sha256,
           "seed": problem.seed, "cpu_count": os.cpu_count(), "trials": trials,
           "design": {k: v for k, v in sim.design.to_dict().items() if k != "candidates"},
           "rms_of": {"simulated_rms_m": "r - x", "simulated_rms_y_m": "r - y",
                      "device_rms_m": "r - y (the recorder's position)"},
           "rows": rows, "wall_s": {"simulated": wall_sim, "device_all_scenarios": wall_dev},
           "targets": {"device_within_10pct_of_simulated": {
               "worst_relative_difference": worst, "tolerance": TOLERANCE,
               "meets": worst <= TOLERANCE}},
           "runs": str(runs_dir)}
    write_text(out, json.dumps(doc, indent=2, default=float) + "\n", force=force)
    return doc
