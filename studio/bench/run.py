"""``studio bench run``: the design loop's wall times, cold and warm, as a user meets them.

Each command runs as its own process (``python -m studio.cli ...``, the interpreter's start-up
and every import included), with ``$STUDIO_CACHE_DIR`` a fresh directory of this benchmark:

* ``studio tune imc --filter-order 2``: *cold* (nothing compiled yet), then *warm* (the same
  command again: every compiled kernel comes from the cache);
* ``studio run PROBLEM``: *cold* (empty cache: every kernel compiled, every stage computed),
  then *warm* with ``--no-cache`` (every kernel from the cache, every stage computed again: the
  cost of a new design without the compiler), and *hot* (the stage cache too: an unchanged
  flow read back, for information).

The warm and hot reports must carry the cold report's numbers: the manifests' result hashes
(:func:`studio.report.manifest.numeric_hash` of ``results.json``, of its sections and of every
series file) are compared, and every one that differs is named.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from studio.errors import StudioError

__all__ = ["run_bench_run", "TARGETS_S"]

#: the targets, s on 2 cores: tune imc cold / warm, studio run cold / warm
TARGETS_S = {"tune_imc_cold": 8.0, "tune_imc_warm": 3.0, "run_cold": 90.0, "run_warm": 45.0}

#: the longest any one command may take, s (a hung run fails the benchmark, not the machine)
TIMEOUT_S = 3600


def _timed(argv: list[str], env: dict, log) -> float:
    """Wall time of ``python -m studio.cli *argv``, s; a failure is a :class:`StudioError`."""
    log("studio " + " ".join(argv))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "studio.cli", *argv], env=env,
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise StudioError(f"'studio {' '.join(argv)}' failed (exit {proc.returncode}): {last}")
    log(f"  {wall:.1f} s")
    return wall


def _hashes(report: Path) -> dict:
    """The manifest's result hashes of a report, flattened to ``{name: hash}``."""
    h = json.loads((report / "manifest.json").read_text())["hash"]
    flat = {"results": h.get("results")}
    for group in ("sections", "timeseries"):
        for k, v in (h.get(group) or {}).items():
            flat[f"{group}/{k}"] = v
    return flat


def _differing(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _stage_walls(report: Path) -> dict:
    stages = json.loads((report / "manifest.json").read_text())["stages"]
    return {s["name"]: {"wall_s": s.get("wall_s"), "cached": s.get("cached")} for s in stages}


def run_bench_run(out_path="results/bench/run.json", force: bool = False,
                  problem_path: str | None = None, *, verbose: bool = False) -> dict:
    """Time ``studio tune imc --filter-order 2`` and ``studio run`` cold and warm.

    Parameters
    ----------
    out_path : str or Path
        JSON result.
    force : bool
        Replace an existing result.
    problem_path : str, optional
        Problem of ``studio run`` and of the tuning (default ``problems/thesis.toml``).
    verbose : bool
        Progress messages on stderr.

    Returns
    -------
    dict
        The JSON document: wall times (s), the targets and whether each is met, the stage wall
        times of every run, whether the warm and hot reports carry the cold one's hashes.
    """
    from studio.outputs import check_out_file, json_safe, write_text
    from studio.problem import load_problem

    log = (lambda msg: print(f"bench run: {msg}", file=sys.stderr)) if verbose else (lambda m: None)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    check_out_file(out, force)  # fail before minutes of work, not after
    problem_path = str(problem_path or "problems/thesis.toml")
    problem = load_problem(problem_path)
    walls, hashes, stages = {}, {}, {}
    with tempfile.TemporaryDirectory(prefix="studio-bench-run-") as tmp:
        env = dict(os.environ, STUDIO_CACHE_DIR=str(Path(tmp) / "cache"))
        env.pop("CI", None)  # the same work as a user's run (CI only changes the display)
        tune = ["tune", "imc", "--filter-order", "2", "--problem", problem_path, "--json"]
        walls["tune_imc_cold"] = _timed(tune, env, log)
        walls["tune_imc_warm"] = _timed(tune, env, log)
        # the tuning's kernels are now cached; a cold run starts from an empty cache again
        env["STUDIO_CACHE_DIR"] = str(Path(tmp) / "cache-run")
        for kind, extra in (("cold", []), ("warm", ["--no-cache"]), ("hot", [])):
            report = Path(tmp) / f"report-{kind}"
            walls[f"run_{kind}"] = _timed(["run", problem_path, "--out", str(report), "--quiet",
                                           *extra], env, log)
            hashes[kind] = _hashes(report)
            stages[kind] = _stage_walls(report)
    same = {kind: _differing(hashes["cold"], hashes[kind]) for kind in ("warm", "hot")}
    targets = {k: {"wall_s": walls[k], "target_s": t, "met": walls[k] <= t}
               for k, t in TARGETS_S.items()}
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    doc = {
        "benchmark": "run",
        "problem": problem.name,
        "problem_path": problem_path,
        "problem_sha256": problem.sha256,
        "wall_s": walls,
        "targets": targets,
        "all_targets_met": all(t["met"] for t in targets.values()),
        "same_results": {"warm_equals_cold": not same["warm"], "hot_equals_cold": not same["hot"],
                         "differing": same, "n_hashes": len(hashes["cold"])},
        "stages": stages,
        "notes": [
            "Each command is a fresh process (interpreter start-up and imports included) with "
            "$STUDIO_CACHE_DIR a new directory of this benchmark; tune imc runs cold (nothing "
            "compiled) and then warm (the same command, its kernels cached); studio run runs "
            "cold from another empty cache, warm with --no-cache (kernels cached, every stage "
            "computed again) and hot (the stage cache too).",
            "same_results compares the manifests' result hashes (results.json, its sections, "
            "every series file) of the warm and hot reports with the cold one's.",
            "Timings depend on the machine's load (environment.load_average, read at the end).",
        ],
        "environment": {"python": platform.python_version(), "cpus": os.cpu_count(),
                        "load_average": list(load) if load else None,
                        "machine": platform.machine()},
    }
    write_text(out, json.dumps(json_safe(doc), indent=2) + "\n", force=force)
    return doc
