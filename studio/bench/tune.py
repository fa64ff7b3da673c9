"""``studio bench tune``: every controller tuned on the thesis problem, measured against the
thesis' Table 2 and Table 3 and the studio's own targets (written to ``results/bench/tune.json``).

Targets (measured, not asserted in a timed test): every tuned closed-loop controller better than
its thesis row in RMS, nominal and under +-2 %, and at least 10x better where the thesis row is
above 100 nm; the best controller <= 10 nm RMS nominal and <= 15 nm worst case under +-2 %;
``studio tune imc --filter-order 2`` under 60 s on 2 cores.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from studio.errors import StudioError


def run_bench_tune(out_path="results/bench/tune.json", force: bool = False,
                   problem_path: str = "problems/thesis.toml") -> dict:
    from studio.outputs import write_text
    from studio.problem import load_problem
    from studio.tune.compare import compare
    from studio.tune.tuner import tune

    from studio.outputs import check_out_file

    out = Path(out_path)
    if out.exists() and not force:
        raise StudioError("benchmark result exists; pass --force to overwrite it", where=str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    check_out_file(out, force)  # fail before minutes of work, not after
    problem = load_problem(problem_path)
    t0 = time.perf_counter()
    imc = tune(problem, "imc", filter_order=2)
    imc_wall = time.perf_counter() - t0
    comp = compare(problem)
    rows = comp.rows()
    best = min(rows, key=lambda r: r["rms_m"])
    best_var = min(rows, key=lambda r: r["worst_rms_m"])
    doc = {
        "problem": problem.name,
        "problem_sha256": problem.sha256,
        "cpu_count": os.cpu_count(),
        "tune_imc_filter_order_2": {"wall_s": imc_wall, "target_wall_s": 60.0,
                                    "meets_target": imc_wall < 60.0, "rms_m": imc.rms_m,
                                    "worst_rms_m": imc.worst_rms_m, "params": imc.params},
        "rows": rows,
        "targets": {
            "every_controller_better_than_thesis_nominal": all(r["better_nominal"] for r in rows),
            "every_controller_better_than_thesis_variation": all(r["better_variation"]
                                                                 for r in rows),
            "ten_x_where_thesis_above_100nm": all(r["ten_x_where_above_100nm"] for r in rows),
            "best_nominal": {"controller": best["controller"], "rms_m": best["rms_m"],
                             "target_m": 10e-9, "meets": best["rms_m"] <= 10e-9},
            "best_worst_case": {"controller": best_var["controller"],
                                "worst_rms_m": best_var["worst_rms_m"], "target_m": 15e-9,
                                "meets": best_var["worst_rms_m"] <= 15e-9},
        },
        "wall_s": {name: r.wall_s for name, r in comp.results.items()},
    }
    write_text(out, json.dumps(doc, indent=2, default=float) + "\n", force=force)
    return doc
