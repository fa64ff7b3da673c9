"""``studio bench sweep``: a Monte-Carlo sweep on a local Dask cluster against in-process threads.

The thesis feedforward + PID (``ff-pid``, its default parameters) on ``problems/thesis.toml``
with a shortened horizon (1 s of the reference by default), over :data:`N_SCENARIOS` scenarios:
the nominal plant and uniform draws within the problem's variation ranges
(:func:`studio.bench.sim._scenario_draws`).  The same scenarios are evaluated twice:

* in-process, :class:`studio.tune.executor.InProcessExecutor`: one :func:`studio.simulate.simulate`
  call, whose compiled C loop runs the scenarios on this machine's threads;
* on a local Dask cluster, :class:`studio.tune.executor.DaskExecutor` (worker processes on this
  machine, loopback only), the scenarios in chunks, one task each.

Both return the RMS tracking error of every scenario; the benchmark reports the wall times (the
cluster's start-up apart from its evaluation), their ratio, and whether the two RMS lists are the
same number for number.  A third run, in-process in the chunks of the Dask tasks one after the
other, separates what the chunking does from what the cluster does.  Nothing here is a target:
on one machine the cluster does the same arithmetic on the same cores plus its own overhead
(serialising the problem, rebuilding the loop per task, scheduling); its use is spreading a
study over machines (``--scheduler``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from studio.bench.sim import _scenario_draws
from studio.errors import StudioError

__all__ = ["run_bench_sweep", "N_SCENARIOS", "DURATION_S", "WORKERS", "CONTROLLER"]

#: scenarios of the sweep (the nominal one and uniform draws within the variation)
N_SCENARIOS = 1000
#: simulated horizon of every scenario, s (the reference's first second)
DURATION_S = 1.0
#: worker processes of the local Dask cluster
WORKERS = 2
#: the controller swept: the thesis' feedforward + PID with its default parameters
CONTROLLER = "ff-pid"
#: the default problem
PROBLEM = "problems/thesis.toml"


def _rms_summary(rms_m: list[float]) -> dict:
    """Nominal (scenario 0), worst and mean of the per-scenario RMS errors, m."""
    a = np.asarray(rms_m, float)
    k = int(np.argmax(a))
    return {"nominal_m": float(a[0]), "worst_m": float(a[k]), "worst_scenario": k,
            "mean_m": float(np.mean(a))}


def _max_relative_difference(a: list[float], b: list[float]) -> float:
    """Largest ``|a - b| / |a|`` over the scenarios (``|a - b|`` where ``a`` is 0), 1."""
    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape:
        return float("inf")
    d = np.abs(x - y)
    scale = np.where(x != 0, np.abs(x), 1.0)
    return float(np.max(d / scale)) if d.size else 0.0


def _environment() -> dict:
    import casadi
    import dask
    import distributed

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"python": platform.python_version(), "numpy": np.__version__,
            "casadi": casadi.__version__, "dask": dask.__version__,
            "distributed": distributed.__version__, "cpus": os.cpu_count(),
            "load_average": list(load) if load else None, "machine": platform.machine()}


def _shortened(problem, duration_s: float, seed: int):
    """``problem`` with a reference of ``duration_s`` s and the seed ``seed``."""
    ref = dataclasses.replace(problem.reference, duration_s=float(duration_s))
    return dataclasses.replace(problem, reference=ref, seed=int(seed))


def run_bench_sweep(out_path="results/bench/sweep.json", force: bool = False,
                    problem_path: str | None = None, *, problem=None, seed: int | None = None,
                    duration_s: float | None = None, n_scenarios: int = N_SCENARIOS,
                    workers: int = WORKERS, chunk: int | None = None,
                    verbose: bool = False) -> dict:
    """Sweep ``n_scenarios`` scenarios in-process and on a local Dask cluster; write the JSON.

    Parameters
    ----------
    out_path : str or os.PathLike
        The JSON result (refused before any work if it exists and ``force`` is False).
    force : bool
        Replace an existing result.
    problem_path : str or os.PathLike, optional
        Problem file (default ``problems/thesis.toml``); ignored when ``problem`` is given.
    problem : studio.problem.Problem, optional
        An already loaded problem instead of a file.
    seed : int, optional
        Seed of the scenario draws and of the sensor noise (default: the problem's).
    duration_s : float, optional
        Simulated horizon of every scenario, s (default :data:`DURATION_S`); the problem's
        reference is cut to it.
    n_scenarios : int
        Scenarios, nominal included (default :data:`N_SCENARIOS`).
    workers : int
        Worker processes of the local cluster (one thread each; default :data:`WORKERS`).
    chunk : int, optional
        Scenarios per Dask task (default: :class:`~studio.tune.executor.DaskExecutor`'s).
    verbose : bool
        Progress messages on stderr.

    Returns
    -------
    dict
        The JSON document: wall times in s (``inprocess``: one call and the chunked calls,
        ``dask``: start-up and evaluation), ``ratios``, ``results_equal`` and
        ``max_relative_difference`` (of the per-scenario RMS errors, Dask against in-process),
        ``rms`` (nominal, worst and mean over the scenarios, m), ``environment``, ``notes``.

    Raises
    ------
    StudioError
        ``n_scenarios`` or ``workers`` below 1, a horizon that is not positive, an existing
        result without ``force``, or ``dask.distributed`` not installed.
    """
    from studio.controllers.registry import build_controller
    from studio.numerics.compile import threads
    from studio.outputs import check_out_file, json_safe, write_text
    from studio.problem import load_problem
    from studio.tune.executor import DaskExecutor, InProcessExecutor

    if int(n_scenarios) < 1:
        raise StudioError(f"a sweep needs at least one scenario, got n_scenarios={n_scenarios}")
    if int(workers) < 1:
        raise StudioError(f"a local cluster needs at least one worker, got workers={workers}")
    duration = DURATION_S if duration_s is None else float(duration_s)
    if not duration > 0:
        raise StudioError(f"the sweep's horizon must be > 0 s, got {duration_s!r}")
    if chunk is not None and int(chunk) < 1:
        raise StudioError(f"a Dask task needs at least one scenario, got chunk={chunk}")
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        raise StudioError("bench sweep needs dask.distributed (pip install 'dask[distributed]')"
                          ) from None
    out = check_out_file(Path(out_path), force)  # fail before minutes of work, not after
    say = ((lambda msg: print(f"bench sweep: {msg}", file=sys.stderr, flush=True)) if verbose
           else (lambda msg: None))

    base = problem if problem is not None else load_problem(problem_path or PROBLEM)
    seed = base.seed if seed is None else int(seed)
    prob = _shortened(base, duration, seed)
    n_samples = int(prob.time_s().size)
    controller = build_controller(prob, CONTROLLER, None)
    scenarios = _scenario_draws(prob, int(n_scenarios), seed)
    n_threads = threads()

    executor = DaskExecutor(workers=int(workers)) if chunk is None else DaskExecutor(
        workers=int(workers), chunk=int(chunk))
    chunks = [scenarios[i:i + executor.chunk] for i in range(0, len(scenarios), executor.chunk)]

    say(f"{len(scenarios)} scenarios of {n_samples} samples ({duration:g} s), {controller.name}")
    local = InProcessExecutor()
    t0 = time.perf_counter()
    warm = local.evaluate(prob, controller, scenarios[:1])
    warmup_s = time.perf_counter() - t0
    say(f"warm-up (nominal scenario, builds the loop): {warmup_s:.2f} s")
    t0 = time.perf_counter()
    res_local = local.evaluate(prob, controller, scenarios)
    inprocess_s = time.perf_counter() - t0
    say(f"in-process, one call on {n_threads} thread(s): {inprocess_s:.2f} s")
    t0 = time.perf_counter()
    rms_chunked = [r for c in chunks for r in local.evaluate(prob, controller, c)["rms_m"]]
    chunked_s = time.perf_counter() - t0
    say(f"in-process, {len(chunks)} calls of {executor.chunk} (the Dask tasks' chunks, one "
        f"after the other): {chunked_s:.2f} s")
    try:
        say(f"starting a local Dask cluster of {workers} worker process(es)")
        t0 = time.perf_counter()
        executor._connect()
        startup_s = time.perf_counter() - t0
        say(f"cluster up in {startup_s:.2f} s; evaluating {len(chunks)} tasks of "
            f"{executor.chunk}")
        t0 = time.perf_counter()
        res_dask = executor.evaluate(prob, controller, scenarios)
        dask_s = time.perf_counter() - t0
    finally:
        executor.close()
    say(f"Dask: {dask_s:.2f} s ({dask_s / inprocess_s:.2f}x in-process, "
        f"{dask_s / chunked_s:.2f}x in-process in its chunks)")

    ratio, ratio_chunked = dask_s / inprocess_s, dask_s / chunked_s
    doc = {
        "benchmark": "sweep",
        "problem": prob.name,
        "problem_path": str(prob.path),
        "problem_sha256": prob.sha256,
        "seed": seed,
        "controller": controller.name,
        "controller_params": dict(controller.params),
        "n_scenarios": len(scenarios),
        "variation": {"parameters": list(prob.variation.parameters),
                      "relative": prob.variation.relative if prob.variation.relative > 0
                      else 0.02, "draws": "uniform, scenario 0 nominal"},
        "duration_s": duration,
        "Ts_s": prob.Ts_s,
        "n_samples": n_samples,
        "threads": n_threads,
        "inprocess": {"warmup_s": warmup_s, "evaluate_s": inprocess_s,
                      "per_scenario_s": inprocess_s / len(scenarios),
                      "chunked_evaluate_s": chunked_s, "chunked_calls": len(chunks)},
        "dask": {"workers": int(workers), "threads_per_worker": 1, "processes": True,
                 "host": "127.0.0.1", "chunk": executor.chunk, "tasks": len(chunks),
                 "startup_s": startup_s, "evaluate_s": dask_s,
                 "total_s": startup_s + dask_s,
                 "per_scenario_s": dask_s / len(scenarios)},
        "ratios": {"dask_evaluate_over_inprocess": ratio,
                   "dask_total_over_inprocess": (startup_s + dask_s) / inprocess_s,
                   "dask_evaluate_over_inprocess_chunked": ratio_chunked,
                   "inprocess_chunked_over_one_call": chunked_s / inprocess_s},
        "results_equal": res_local["rms_m"] == res_dask["rms_m"],
        "max_relative_difference": _max_relative_difference(res_local["rms_m"],
                                                            res_dask["rms_m"]),
        "chunked_results_equal": res_local["rms_m"] == rms_chunked,
        "warmup_nominal_equal": warm["rms_m"][0] == res_local["rms_m"][0],
        "rms": _rms_summary(res_local["rms_m"]),
        "notes": [
            "Wall times in s of one call each (time.perf_counter). inprocess.evaluate_s: "
            "InProcessExecutor.evaluate over all scenarios, one simulate() call whose compiled C "
            "loop runs the scenarios on `threads` threads, including its accuracy check (the "
            "applied voltage of every scenario replayed open loop) and building the loop "
            "function; the warm-up (the nominal scenario alone, not in the ratios) compiles the "
            "C loop first if it is not cached, so that no timed call pays for the compiler.",
            "inprocess.chunked_evaluate_s: the same scenarios in this process in the chunks of "
            "the Dask tasks, one InProcessExecutor.evaluate call per chunk, one after the other "
            "(each on `threads` threads): the cost of the chunking without the cluster.",
            "dask.startup_s: LocalCluster (worker processes, one thread each, loopback) and "
            "Client creation; dask.evaluate_s: DaskExecutor.evaluate, the scenarios in tasks of "
            "`chunk`, each task rebuilding the controller and the loop from its name and "
            "parameters in the worker and running one simulate() (whose C loop may use more "
            "than one thread), then gathering the per-scenario RMS.",
            "results_equal: the in-process and the Dask per-scenario RMS lists (r - x over the "
            "horizon, m) are the same number for number; max_relative_difference is the "
            "largest |a - b| / |a|; chunked_results_equal: the same for the chunked in-process "
            "run.",
            "rms: over the in-process results (nominal is scenario 0, the nominal plant).",
            "Both sides do the same arithmetic on the same cores: on one machine with few cores "
            "a local cluster can only add to it (serialising the problem, rebuilding the loop "
            "per task, scheduling); its value is scaling past one machine (DaskExecutor with "
            "--scheduler of a real cluster), not measured here. A difference on one machine is "
            "the per-call cost of the in-process path, which the chunked run isolates: here "
            f"the cluster took {ratio:.2f}x the one-call time and {ratio_chunked:.2f}x the "
            "chunked in-process time.",
            "Timings depend on the machine's load (environment.load_average, read at the end; "
            "other work may have shared the cores).",
        ],
        "environment": _environment(),
    }
    write_text(out, json.dumps(json_safe(doc), indent=2) + "\n", force=force)
    say(f"wrote {out}")
    return doc
