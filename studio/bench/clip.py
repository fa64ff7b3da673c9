"""``studio bench clip``: the constrained optimal feedforward on the clip-limited triangle.

On ``problems/clip.toml`` (the thesis stage, a 2 Hz triangle over 0-100 um whose lower corners
ask the inverse model for below the -20 V limit, +-5 % corners on gain, stiffness and b1: 9
scenarios) two targets are measured, on a horizon cut to :data:`DURATION_S` (one lower corner at
0.5 s) because one solve of the whole second does not finish in minutes:

* T1: the nominal optimum of :func:`studio.tune.optimal_ff.optimal_feedforward` (started from
  the clipped inverse feedforward) within 5 % of an independent optimum of the same problem,
  the same NLP started from a constant mid-range voltage; alongside, the convex QP on the linear
  ZOH model with the hysteretic force taken along the reference
  (:func:`studio.tune.lifted_qp.lifted_qp`), its voltage simulated on the nonlinear model.
* T2: the worst scenario of the best loop built on the nominal optimal table within 10 % of the
  largest of the scenarios' own optima (each scenario's optimal feedforward computed knowing
  that scenario).  The loops: ``ff-pid`` tuned on the table (:func:`studio.tune.tuner.tune`
  with ``feedforward="optimal"``, the problem's whole I/O chain), and ``ilc`` started from the
  table, each scenario learning its own within the voltage range
  (:mod:`studio.learning.constrained`) over :data:`ILC_TRIALS` trials with the same I/O chain.
  The learning loop runs by default on horizons up to :data:`ILC_DEFAULT_MAX_SAMPLES` samples
  (its lifted design grows as N^3): ``problems/clip_fast.toml`` (the same stage and descent
  speed, ten times as fast over a tenth of the stroke, 1001 samples) is the case where both
  loops are measured.

Every optimum's RMS is re-derived by simulating its voltage open loop with
:func:`studio.simulate.simulate` (:class:`studio.controllers.open_loop.OpenLoopVoltage`, the
problem's delay, no quantisation or noise), over the whole horizon (``x - r`` at every sample).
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

from studio.errors import DesignError, StudioError

__all__ = ["run_bench_clip", "open_loop_rms", "DURATION_S", "MAX_ITER", "PROBLEM"]

#: horizon of every solve and simulation, s (the first lower corner of the triangle is at 0.5 s)
DURATION_S = 0.6
#: IPOPT iterations per optimal-feedforward solve
MAX_ITER = 300
#: IPOPT's tolerance of the solves started from the inverse feedforward (its default)
TOL = 1e-9
#: the default problem
PROBLEM = "problems/clip.toml"
#: the tuned loop
CONTROLLER = "ff-pid"
#: the learning loop started from the nominal optimal table, and its trials
ILC = "ilc"
ILC_TRIALS = 10
#: the longest horizon on which the learning loop runs by default: its lifted design grows as
#: N^3 (measured at 6001 samples: one learning filter 87 s, each contraction check 16-60 s)
ILC_DEFAULT_MAX_SAMPLES = 2001


def _ilc_loop(prob, table_V, scenarios, trials, seed, out, force, say) -> dict:
    """ILC (no feedback under the table) started from the nominal optimal table ``table_V``
    (V): each scenario learns its own table within the voltage range
    (:mod:`studio.learning.constrained`) over ``trials`` trials with the problem's whole I/O
    chain; the trials are written under ``<out stem>/ilc/`` so that every RMS re-derives from
    its applied voltage."""
    from studio.learning.ilc import run_ilc
    from studio.learning.trial_files import write_trials

    directory = out.with_suffix("") / ILC
    res = run_ilc(prob, "ff", trials=int(trials), start="optimal", start_table_V=table_V,
                  scenarios=scenarios, seed=seed, progress=say)
    write_trials(directory, res, prob, force=force)
    d = res.design.to_dict()
    d.pop("candidates")
    return {"controller": ILC, "base": "ff", "feedforward": "optimal (nominal table, the "
            "first table of every scenario)", "trials": int(trials),
            "rms_m": [float(v) for v in res.rms_m[-1]],
            "worst_rms_m_per_trial": res.rms_m.max(axis=1).tolist(),
            "bounded_steps": len(res.bounded_steps), "voltage_range_V": list(res.voltage_range_V),
            "design": d, "runs": str(directory), "wall_s": float(res.wall_s)}


def open_loop_rms(problem, u_cmd_V, scenarios: list[dict]) -> np.ndarray:
    """RMS of ``x - r`` (m) of the commanded voltage ``u_cmd_V`` (V, (N,)) played open loop.

    Simulated by :func:`studio.simulate.simulate` with
    :class:`~studio.controllers.open_loop.OpenLoopVoltage` on the design model, the problem's
    delay and no quantisation, noise or clip (the voltage is the one at the actuator).

    Parameters
    ----------
    problem : studio.problem.Problem
    u_cmd_V : array_like, shape (N,)
        Commanded voltage of every sample, V (applied ``delay_samples`` later).
    scenarios : list of dict
        Plant-parameter overrides per scenario.

    Returns
    -------
    numpy.ndarray, shape (S,)
        m.
    """
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.simulate import IOChain, control_context, simulate

    io = IOChain(delay_samples=int(problem.sensor.delay_samples))
    res = simulate(problem, OpenLoopVoltage(control_context(problem, io)),
                   r_ctrl=np.asarray(u_cmd_V, float), scenarios=scenarios, io=io,
                   plant=problem.plant())
    r = problem.reference_m(problem.time_s())
    return np.sqrt(np.mean((res.x_m - r[None, :]) ** 2, axis=1))


def _free_inverse_min_V(problem) -> float:
    """The lowest voltage the inverse feedforward asks for without the range, V."""
    from studio.controllers.feedforward import FeedForward
    from studio.simulate import IOChain, control_context, simulate

    ctx = dataclasses.replace(control_context(problem), u_min_V=-1e6, u_max_V=1e6)
    res = simulate(problem, FeedForward(ctx),
                   io=IOChain(delay_samples=int(problem.sensor.delay_samples)),
                   plant=problem.plant(), converge=False)
    return float(np.min(res.u_cmd_V[0]))


def _solve_record(res, sim_rms_m: float) -> dict:
    """What a solve reports: IPOPT's status, iterations and wall time (s), RMS values (m)."""
    return {"status": res.status, "iterations": int(res.iterations), "wall_s": float(res.wall_s),
            "evaluations": int(res.evaluations), "hessian": res.hessian, "start": res.start,
            "predicted_rms_m": float(res.rms_m[0]), "start_rms_m": float(res.start_rms_m[0]),
            "simulated_rms_m": float(sim_rms_m), "at_bounds": res.at_bounds}


def _environment() -> dict:
    import casadi
    import cvxpy

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"python": platform.python_version(), "numpy": np.__version__,
            "casadi": casadi.__version__, "cvxpy": cvxpy.__version__, "cpus": os.cpu_count(),
            "load_average": list(load) if load else None, "machine": platform.machine()}


def run_bench_clip(out_path="results/bench/clip.json", force: bool = False,
                   problem_path: str | None = None, *, problem=None, seed: int | None = None,
                   duration_s: float | None = None, max_iter: int | None = None,
                   tune_max_iter: int | None = None, hessian: str = "lbfgs", qp: bool = True,
                   ilc_trials: int | None = None, verbose: bool = False) -> dict:
    """Measure the two clip-limited targets and write the JSON (see the module docstring).

    Parameters
    ----------
    out_path : str or os.PathLike
        The JSON result (refused before any work if it exists and ``force`` is False).
    force : bool
        Replace an existing result.
    problem_path : str or os.PathLike, optional
        Problem file (default ``problems/clip.toml``); ignored when ``problem`` is given.
    problem : studio.problem.Problem, optional
        An already loaded problem instead of a file.
    seed : int, optional
        Seed of the tuning's sensor noise (default: the problem's).
    duration_s : float, optional
        Horizon, s (default :data:`DURATION_S`); the problem's reference is cut to it.
    max_iter : int, optional
        IPOPT iterations per optimal-feedforward solve (default :data:`MAX_ITER`).
    tune_max_iter : int, optional
        Iterations of the loop's tuning (default: the tuner's).
    hessian : {"auto", "gauss-newton", "lbfgs"}
        The solves' Hessian (default L-BFGS: on 6001 samples one Gauss-Newton Jacobian takes
        about 45 s).
    qp : bool
        Also solve the QP on the linear part (T1's second comparison).
    ilc_trials : int, optional
        Trials of the learning loop on the nominal optimal table (T2's second loop; 0: none;
        default :data:`ILC_TRIALS` on horizons up to :data:`ILC_DEFAULT_MAX_SAMPLES` samples,
        none above, the reason recorded in ``t2.not_designed``).  Its trials are written beside
        the JSON (``<out stem>/ilc/``).
    verbose : bool
        Progress messages on stderr.

    Returns
    -------
    dict
        The JSON document (RMS values in m, times in s).

    Raises
    ------
    StudioError
        A horizon that is not positive, an iteration count below 1, an existing result without
        ``force``, or a failing solve.
    """
    from studio.outputs import check_out_file, check_target, json_safe, write_text
    from studio.problem import load_problem
    from studio.tune.lifted_qp import hysteretic_offset_V, lifted_qp
    from studio.tune.optimal_ff import optimal_feedforward, voltage_bounds
    from studio.tune.tuner import tune

    duration = DURATION_S if duration_s is None else float(duration_s)
    if not duration > 0:
        raise StudioError(f"bench clip: the horizon must be > 0 s, got {duration_s!r}")
    iters = MAX_ITER if max_iter is None else int(max_iter)
    if iters < 1:
        raise StudioError(f"bench clip: max_iter must be >= 1, got {max_iter!r}")
    out = check_out_file(Path(out_path), force)  # fail before minutes of work, not after
    say = ((lambda msg: print(f"bench clip: {msg}", file=sys.stderr, flush=True)) if verbose
           else (lambda msg: None))
    t_start = time.perf_counter()
    base = problem if problem is not None else load_problem(problem_path or PROBLEM)
    seed = base.seed if seed is None else int(seed)
    ref = dataclasses.replace(base.reference, duration_s=min(duration, base.reference.duration_s))
    prob = dataclasses.replace(base, reference=ref, seed=seed)
    n_samples = int(prob.time_s().size)
    scen = [dict(s) for s in prob.scenarios()]
    skipped_ilc = None
    if ilc_trials is None:
        ilc_trials = ILC_TRIALS if n_samples <= ILC_DEFAULT_MAX_SAMPLES else 0
        if not ilc_trials:
            skipped_ilc = (f"not run by default on {n_samples} samples (above "
                           f"ILC_DEFAULT_MAX_SAMPLES = {ILC_DEFAULT_MAX_SAMPLES}: the lifted "
                           "design grows as N^3); pass ilc_trials (--ilc-trials N) to run it")
    if ilc_trials:
        check_target(out.with_suffix("") / ILC, force, "ILC trials")
    lo, hi = voltage_bounds(prob)
    free_min = _free_inverse_min_V(prob)
    say(f"{n_samples} samples ({ref.duration_s:g} s), {len(scen)} scenarios; the free inverse "
        f"asks for down to {free_min:.2f} V (range [{lo:g}, {hi:g}] V)")

    def solve(what, scenario, **kw):
        res = optimal_feedforward(prob, scenarios=[scenario], objective="mean", max_iter=iters,
                                  hessian=hessian, **kw)
        sim = float(open_loop_rms(prob, res.u_cmd_V, [scenario])[0])
        say(f"{what}: {res.status}, {res.iterations} iterations, {res.wall_s:.1f} s, "
            f"simulated RMS {sim * 1e9:.4g} nm (predicted {res.rms_m[0] * 1e9:.4g} nm)")
        return res, sim

    # T1: the nominal optimum against a second start and the QP
    nominal, nominal_sim = solve("nominal optimum (inverse-ff start)", {})
    mid = 0.5 * (lo + hi)
    # IPOPT's tolerance is relative to the start's mean square; the constant start's is ~1e5
    # times the inverse feedforward's, so the tolerance is scaled to stop at the same absolute
    # accuracy (with the default it stops "acceptable" far from the optimum)
    mid_rms = float(open_loop_rms(prob, np.full(n_samples, mid), [{}])[0])
    tol_mid = TOL * (float(nominal.start_rms_m[0]) / mid_rms) ** 2
    indep, indep_sim = solve(f"independent optimum (constant {mid:g} V start, tol {tol_mid:.2g})",
                             {}, start_V=np.full(n_samples, mid), tol=tol_mid)
    rel = abs(nominal_sim - indep_sim) / indep_sim
    t1 = {"optimal_ff_rms_m": nominal_sim, "independent_rms_m": indep_sim,
          "relative_difference": rel, "independent_start_V": mid,
          "independent_start_rms_m": mid_rms, "independent_tol": tol_mid,
          "solves": {"optimal_ff": _solve_record(nominal, nominal_sim),
                     "independent": _solve_record(indep, indep_sim)}}
    if qp:
        t0 = time.perf_counter()
        v_qp, rms_qp = lifted_qp(prob, hysteretic_offset_V(prob))
        qp_wall = time.perf_counter() - t0
        u_qp = np.concatenate([v_qp, np.full(n_samples - len(v_qp), v_qp[-1])])
        qp_sim = float(open_loop_rms(prob, u_qp, [{}])[0])
        t1["qp"] = {"linear_model_rms_m": rms_qp, "simulated_rms_m": qp_sim, "wall_s": qp_wall,
                    "relative_difference_to_optimal_ff": abs(nominal_sim - qp_sim) / qp_sim,
                    "solver": "cvxpy CLARABEL"}
        say(f"QP on the linear part: {qp_wall:.1f} s, its model {rms_qp * 1e9:.4g} nm, "
            f"simulated on the nonlinear stage {qp_sim * 1e9:.4g} nm")
    say(f"T1: optimal ff {nominal_sim * 1e9:.4g} nm, independent {indep_sim * 1e9:.4g} nm, "
        f"relative difference {100 * rel:.2f} %")

    # T2: every scenario's own optimum, then the loop on the nominal table
    own = [{"scenario": 0, "overrides": {}, "rms_m": nominal_sim,
            "solve": "the nominal optimum of T1"}]
    for i, s in enumerate(scen[1:], start=1):
        res, sim = solve(f"scenario {i} own optimum", s)
        own.append({"scenario": i, "overrides": s, "rms_m": sim,
                    "solve": _solve_record(res, sim)})
    say(f"tuning {CONTROLLER} on the nominal optimal table over {len(scen)} scenarios")
    t0 = time.perf_counter()
    loop = tune(prob, CONTROLLER, feedforward="optimal", table_V=nominal.u_cmd_V, seed=seed,
                max_iter=tune_max_iter)
    tune_wall = time.perf_counter() - t0
    table_rms = [float(v) for v in open_loop_rms(prob, nominal.u_cmd_V, scen)]
    own_rms = [o["rms_m"] for o in own]
    max_own = max(own_rms)
    loops = {CONTROLLER: {"controller": CONTROLLER, "feedforward": "optimal (nominal table)",
                          "rms_m": [float(v) for v in loop.scenario_rms_m],
                          "params": dict(loop.params), "converged": bool(loop.converged),
                          "message": loop.message, "evaluations": int(loop.evaluations),
                          "wall_s": tune_wall}}
    say(f"T2: {CONTROLLER} worst {max(loops[CONTROLLER]['rms_m']) * 1e9:.4g} nm, largest own "
        f"optimum {max_own * 1e9:.4g} nm ({tune_wall:.0f} s)")
    not_designed = {} if skipped_ilc is None else {ILC: skipped_ilc}
    if ilc_trials:
        try:
            loops[ILC] = _ilc_loop(prob, nominal.u_cmd_V, scen, ilc_trials, seed, out, force,
                                   say)
            say(f"T2: {ILC} worst {max(loops[ILC]['rms_m']) * 1e9:.4g} nm after {ilc_trials} "
                f"trials ({loops[ILC]['wall_s']:.0f} s)")
        except DesignError as exc:   # measured and kept: no learning law for this horizon
            not_designed[ILC] = str(exc)
            say(f"T2: {ILC} not designed: {exc}")
    best = min(loops, key=lambda k: max(loops[k]["rms_m"]))
    loop_rms = loops[best]["rms_m"]
    worst_loop = max(loop_rms)
    ratio = worst_loop / max_own
    say(f"T2: the best loop on the table is {best}: worst {worst_loop * 1e9:.4g} nm "
        f"(scenario {int(np.argmax(loop_rms))}), ratio {ratio:.3f}")

    doc = {
        "benchmark": "clip",
        "problem": prob.name, "problem_path": str(prob.path), "problem_sha256": prob.sha256,
        "seed": seed,
        "horizon": {"duration_s": float(ref.duration_s), "problem_duration_s":
                    float(base.reference.duration_s), "n_samples": n_samples, "Ts_s": prob.Ts_s,
                    "free_inverse_min_V": free_min, "clip_limited": bool(free_min < lo)},
        "voltage_range_V": [lo, hi], "n_scenarios": len(scen),
        "solver": {"max_iter": iters, "hessian": hessian, "objective": "mean (one scenario)"},
        "t1": t1,
        "t2": {"own_optimum_rms_m": own_rms, "own_optima": own, "loop_rms_m": loop_rms,
               "nominal_table_open_loop_rms_m": table_rms,
               "worst_loop_rms_m": worst_loop, "max_own_optimum_rms_m": max_own,
               "ratio_worst_loop_over_max_own_optimum": ratio, "best_loop": best,
               "loops": loops, "not_designed": not_designed,
               "ratio_per_loop": {k: max(v["rms_m"]) / max_own for k, v in loops.items()}},
        "targets": {"optimal_ff_within_5pct_of_independent": bool(rel <= 0.05),
                    "loop_worst_within_10pct_of_max_own_optimum": bool(ratio <= 1.10)},
        "nominal_u_cmd_V": [float(v) for v in nominal.u_cmd_V],
        "wall_s": time.perf_counter() - t_start,
        "notes": [
            f"Horizon cut to {ref.duration_s:g} s ({n_samples} samples) of the problem's "
            f"{base.reference.duration_s:g} s: one L-BFGS solve of the whole horizon (10 001 "
            "samples; its Gauss-Newton Jacobian exceeds GN_MAX_BYTES), timed separately on this "
            "machine before this run, had not finished after 171 s and 959 simulations (and "
            "on 6001 samples one Gauss-Newton Jacobian took about 45 s, hence L-BFGS); the first lower corner (0.5 s) stays in, where the free "
            f"inverse feedforward asks for {free_min:.2f} V (horizon.free_inverse_min_V).",
            f"Every solve: optimal_feedforward on one scenario (objective irrelevant), IPOPT with "
            f"the {hessian} Hessian, at most {iters} iterations; its status, iterations and wall "
            "time are stored; a solve stopped by the iteration limit is a feasible point, not a "
            "certified optimum.",
            "Every RMS of an optimum is re-derived by simulating its commanded voltage open loop "
            "with studio.simulate.simulate (OpenLoopVoltage, the problem's delay, no "
            "quantisation, noise or clip, the design model), x - r over every sample of the "
            "horizon; predicted_rms_m is the optimiser's own.",
            "T1: relative_difference = |optimal_ff - independent| / independent, the "
            "independent optimum being the same NLP started from a constant mid-range voltage "
            "instead of the clipped inverse feedforward, its IPOPT tolerance scaled by the "
            "ratio of the two starts' mean squares (independent_tol; the tolerance is relative "
            "to the start's objective). t1.qp: the QP on the linear ZOH model "
            "with the hysteretic force taken along the reference (an approximation of the "
            "nonlinear problem), its voltage then simulated on the nonlinear stage: a feasible "
            "voltage, so an upper bound of the optimum, not a target.",
            "T2: own_optimum_rms_m[s] is scenario s's optimal feedforward computed knowing s "
            "(scenario 0 reuses T1's nominal solve); t2.loops['ff-pid'].rms_m[s] is ff-pid tuned by "
            "studio.tune.tuner.tune(feedforward='optimal') on the nominal optimal table and "
            "evaluated over every scenario with the problem's whole I/O chain (DAC and ADC "
            "quantisation, 1 nm sensor noise, delay), which the own optima do not carry; "
            "t2.loops holds every loop built on the table: ff-pid as above, and ilc: each "
            "scenario learning its own table from the nominal optimal one over "
            "t2.loops.ilc.trials trials (no feedback, the same I/O chain, fresh noise every "
            "trial, every update kept within the voltage range), its last trial's RMS; its "
            "trials (applied voltage per scenario) under t2.loops.ilc.runs. loop_rms_m is the "
            "best loop's (t2.best_loop, the smallest worst case). "
            "ratio = max(loop_rms_m) / max(own_optimum_rms_m), target <= 1.10. "
            "nominal_table_open_loop_rms_m[s]: the nominal optimal voltage alone played open "
            "loop in scenario s (as the own optima: no quantisation or noise), a diagnostic of "
            "what the feedback adds or costs.",
            "Timings depend on the machine's load (environment.load_average, read at the end).",
        ],
        "environment": _environment(),
    }
    write_text(out, json.dumps(json_safe(doc), indent=2) + "\n", force=force)
    say(f"wrote {out}")
    return doc
