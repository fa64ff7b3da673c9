"""``studio bench sim``: the thesis benchmark simulated by the studio against python-control.

The thesis benchmark (10 s at 10 kHz, the problem's full I/O chain) simulated by the studio for
one scenario and for 64 at once, against python-control's ``input_output_response`` on the same
plant and the same applied voltage, and against the same generated loop step called from a
hand-written C loop (:mod:`studio.bench.hand_loop`).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import numpy as np

from studio.bench.hand_loop import run_hand_loop
from studio.errors import StudioError
from studio.numerics.c_loop import C_LOOP_FLAGS
from studio.numerics.compile import CompileError
from studio.numerics.compile import threads as n_threads

__all__ = ["run_bench_sim", "pc_plant", "zoh_input", "PC_DEFAULT", "PC_TIGHT"]

#: solve_ivp settings of the python-control runs: its defaults, and tight ones for agreement
PC_DEFAULT = {"method": "RK45", "kwargs": {}}
PC_TIGHT = {"method": "LSODA", "kwargs": {"rtol": 1e-8, "atol": 1e-14}}

#: 64 scenarios at most this many times one (scaled for another count)
BATCH_TARGET = 40.0


# -- the python-control reference ---------------------------------------------------------------

def pc_plant(problem):
    """The problem's stage as a python-control ``nlsys`` with a numpy right-hand side.

    ``M x'' + D x' + K x = T u - Fh`` with the second-order Dahl force (state ``[x, v, q1, q2]``,
    driving input ``sgn(v)``), or without hysteresis (state ``[x, v]``); output: the state.
    Written here from the equations, not from the studio's CasADi model.
    """
    import control

    lin = problem.linear
    M, D, K, T = lin.M_kg, lin.D_Ns_per_m, lin.K_N_per_m, lin.T_N_per_V
    model = problem.hysteresis_model
    if model == "none":
        def rhs(t, z, u, params):
            return np.array([z[1], (T * u[0] - D * z[1] - K * z[0]) / M])
        n = 2
    elif model == "dahl2":
        h = problem.hysteresis_params
        a1, a2, b1, b0 = h["a1_per_m"], h["a2_per_m2"], h["b1_N_per_m"], h["b0_N"]

        def rhs(t, z, u, params):
            x, v, q1, q2 = z
            s = np.sign(v)
            fh = b1 * q1 + s * b0 * q2
            return np.array([v, (T * u[0] - fh - D * v - K * x) / M, q2 * v,
                             (-a2 * q1 - s * a1 * q2 + s) * v])
        n = 4
    else:
        raise StudioError(f"bench sim compares with python-control for hysteresis 'dahl2' or "
                          f"'none', not {model!r}; choose such a problem", where=problem.path)
    return control.nlsys(rhs, None, inputs=1, states=n, outputs=n, name="stage")


def zoh_input(t_s, u_V):
    """Time and input arrays that python-control's linear interpolation turns into a zero-order
    hold: each value is repeated just before the next sample (1e-9 of a step earlier)."""
    t_s, u_V = np.asarray(t_s, float), np.asarray(u_V, float)
    eps = 1e-9 * (t_s[1] - t_s[0])
    T2 = np.empty(2 * t_s.size - 1)
    U2 = np.empty(2 * t_s.size - 1)
    T2[0::2], T2[1::2] = t_s, t_s[1:] - eps
    U2[0::2], U2[1::2] = u_V, u_V[:-1]
    return T2, U2


def _pc_run(sys, t_s, u_V, setting):
    import control

    T2, U2 = zoh_input(t_s, u_V)
    t0 = time.perf_counter()
    resp = control.input_output_response(sys, T2, U2, X0=np.zeros(sys.nstates), t_eval=t_s,
                                         solve_ivp_method=setting["method"],
                                         solve_ivp_kwargs=dict(setting["kwargs"]))
    return time.perf_counter() - t0, np.asarray(resp.states)[0]


# -- the studio side ------------------------------------------------------------------------

def _scenario_draws(problem, n: int, seed: int) -> list[dict]:
    """Nominal plus ``n - 1`` uniform draws within the problem's variation (like ``montecarlo``)."""
    from studio.models.plant import PLANT_KEYS

    v = problem.variation
    names = [PLANT_KEYS.get(k, k) for k in v.parameters]
    nominal = problem.plant_params()
    rel = v.relative if v.relative > 0 else 0.02
    draws = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(max(n - 1, 0), len(names)))
    return [{}] + [{k: nominal[k] * (1 + rel * c) for k, c in zip(names, row)} for row in draws]


def _controller(problem, io):
    """The thesis' feedforward if it is available, else the static inverse."""
    from studio.controllers.open_loop import StaticInverse
    from studio.simulate import control_context

    ctx = control_context(problem, io)
    try:
        from studio.controllers.feedforward import FeedForward
    except ImportError:
        return StaticInverse(ctx)
    return FeedForward(ctx)


def _best_run(loop, args, repeats: int) -> tuple[float, list, np.ndarray]:
    """Best wall time of ``loop.run(*args, states=False)`` over ``repeats`` calls, s, the
    times, and the outputs ``(S, 4, N)``."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, out = loop.run(*args, states=False)
        times.append(time.perf_counter() - t0)
    return min(times), times, out


def run_bench_sim(problem, *, n_scenarios: int = 64, duration_s: float | None = None,
                  pc_duration_s: float = 1.0, pc_tight_duration_s: float = 0.1, jit: bool = True,
                  threads: int | None = None, seed: int | None = None, vm: bool = True,
                  repeats: int = 5, log=None) -> dict:
    """Time the studio's closed loop against python-control on the same problem.

    Parameters
    ----------
    problem : studio.problem.Problem
        A problem with Dahl2 (or no) hysteresis; the thesis' by default on the command line.
    n_scenarios : int
        Scenarios of the batch run (nominal plus random draws within the variation).
    duration_s : float, optional
        Simulated horizon of the studio runs, s (default: the problem's reference duration).
    pc_duration_s, pc_tight_duration_s : float
        Horizons of python-control with its default solver settings and with tight ones, s;
        its wall time is scaled per simulated second (it is far slower than the studio, and its
        cost per simulated second is constant on this periodic benchmark).
    jit : bool
        Compile the studio's loop (:class:`studio.simulate.ClosedLoop` ``jit=True``).
    threads : int, optional
        Threads of the batch map (default: the number of CPUs).
    seed : int, optional
        Seed of the noise and the scenario draws (default: the problem's).
    vm : bool
        Also time the interpreted loop (no JIT), for comparison.
    repeats : int
        Timed calls of one scenario and of the hand-written loop (the best counts); the batch
        gets half as many.
    log : callable, optional
        Progress messages.

    Returns
    -------
    dict
        The JSON document of ``results/bench/sim.json``: ``studio`` (build and run wall times,
        s), ``python_control`` (per setting: wall time, horizon, time per simulated second,
        agreement with the studio's trajectory), ``ratios``, ``targets``, ``notes``.
    """
    import casadi
    import control
    import scipy

    from studio.metrics import tracking_metrics
    from studio.simulate import ClosedLoop, IOChain, noise_sequences, reference_for_controller

    log = log or (lambda msg: None)
    seed = problem.seed if seed is None else int(seed)
    if duration_s is not None:
        problem = dataclasses.replace(problem, reference=dataclasses.replace(
            problem.reference, duration_s=float(duration_s)))
    sys = pc_plant(problem)  # fails early for an unsupported hysteresis model
    io = IOChain.from_problem(problem)
    plant = problem.truth_plant()
    ctrl = _controller(problem, io)
    t = problem.time_s()
    n = t.size
    duration = float(t[-1])
    rc = reference_for_controller(problem, ctrl, t)
    noise, dither = noise_sequences(n, io, seed)
    scen = _scenario_draws(problem, n_scenarios, seed)
    pp_all = np.stack([plant.param_vector(s) for s in scen], axis=1)
    pc_vec = ctrl.param_vector()
    threads = n_threads(threads)
    sim_opts = dict(substeps=problem.simulation.substeps or None,
                    integrator=problem.simulation.integrator)

    studio = {"controller": ctrl.name, "n_samples": int(n), "Ts_s": problem.Ts_s,
              "duration_s": duration, "n_scenarios": len(scen), "threads": threads,
              "integrator": sim_opts["integrator"], "repeats": int(repeats)}
    loop = ClosedLoop(plant, ctrl, io, problem.Ts_s, jit=jit, **sim_opts)
    studio["substeps"] = loop.substeps
    log(f"building the {'compiled' if jit else 'interpreted'} loop ({n} samples)")
    t0 = time.perf_counter()
    if loop.c_loop() is not None:
        loop.c_loop().n_threads = threads
    studio["build_s"] = time.perf_counter() - t0
    studio["jit"] = bool(jit and loop.jit_error is None)
    studio["jit_error"] = loop.jit_error
    studio["path"] = ("ClosedLoop.run: one compiled C loop per scenario (studio.numerics.c_loop)"
                      if studio["jit"] else "ClosedLoop.run: CasADi's interpreter")
    one = (rc, noise, dither, pp_all[:, 0], pc_vec)
    studio["single_s"], studio["single_runs_s"], out1 = _best_run(loop, one, repeats)
    t0 = time.perf_counter()
    loop.run(*one)
    studio["single_with_states_s"] = time.perf_counter() - t0
    log(f"one scenario: {studio['single_s']:.3f} s; {len(scen)} scenarios on {threads} thread(s)")
    batch = (rc, noise, dither, pp_all, pc_vec)
    studio["batch_s"], studio["batch_runs_s"], outS = _best_run(loop, batch, max(1, repeats // 2))
    studio["batch_per_scenario_s"] = studio["batch_s"] / len(scen)
    studio["batch_nominal_matches_single"] = bool(np.array_equal(outS[0], out1[0]))
    x_studio, u_applied = out1[0, 0], out1[0, 2]
    m = tracking_metrics(t, problem.reference_m(t), x_studio, u_applied)
    studio["nominal_rms_error_m"] = m.rms_m
    studio["nominal_pp_error_m"] = m.pp_m
    hand = None
    if studio["jit"]:
        log("timing the same step from a hand-written C loop")
        try:
            hand_s, out_h = run_hand_loop(loop.step_function(),
                                          [loop.initial_state(), np.atleast_2d(rc), noise,
                                           dither, pp_all[:, 0], pc_vec], n, repeats)
            hand = {"wall_s": hand_s, "repeats": int(repeats), "flags": list(C_LOOP_FLAGS),
                    "outputs_equal_studio": bool(np.array_equal(out_h, out1[0]))}
        except (CompileError, RuntimeError) as exc:
            hand = {"error": str(exc)}
    if vm and studio["jit"]:
        log("timing the interpreted loop for comparison")
        loop_vm = ClosedLoop(plant, ctrl, io, problem.Ts_s, jit=False, **sim_opts)
        t0 = time.perf_counter()
        loop_vm.step_function()
        studio["vm_build_s"] = time.perf_counter() - t0
        studio["vm_single_s"], _, outv = _best_run(loop_vm, one, 1)
        studio["vm_max_abs_diff_m"] = float(np.max(np.abs(outv[0, 0] - x_studio)))

    pcs = {}
    for name, setting, horizon in (("default", PC_DEFAULT, pc_duration_s),
                                   ("tight", PC_TIGHT, pc_tight_duration_s)):
        k = min(n, int(round(horizon / problem.Ts_s)) + 1)
        log(f"python-control ({name}: {setting['method']} {setting['kwargs'] or 'defaults'}) "
            f"over {t[k - 1]:.3g} s")
        wall, x_pc = _pc_run(sys, t[:k], u_applied[:k], setting)
        e = x_pc - x_studio[:k]
        pcs[name] = {"solve_ivp_method": setting["method"], "solve_ivp_kwargs": setting["kwargs"],
                     "horizon_s": float(t[k - 1]), "n_samples": int(k), "wall_s": wall,
                     "wall_per_simulated_s": wall / t[k - 1],
                     "agreement_rms_m": float(np.sqrt(np.mean(e ** 2))),
                     "agreement_max_abs_m": float(np.max(np.abs(e)))}
    studio_per_s = studio["single_s"] / duration
    ratios = {
        "single_speedup_vs_pc_default": pcs["default"]["wall_per_simulated_s"] / studio_per_s,
        "single_speedup_vs_pc_tight": pcs["tight"]["wall_per_simulated_s"] / studio_per_s,
        "batch_over_single": studio["batch_s"] / studio["single_s"],
    }
    if "vm_single_s" in studio:
        ratios["jit_speedup_vs_vm"] = studio["vm_single_s"] / studio["single_s"]
    if hand and "wall_s" in hand:
        ratios["speed_vs_hand_c_loop"] = hand["wall_s"] / studio["single_s"]
    ideal = len(scen) / max(1, min(threads, len(scen)))
    targets = {"single_at_least_20x_faster_than_pc": ratios["single_speedup_vs_pc_default"] >= 20,
               f"{len(scen)}_scenarios_at_most_{BATCH_TARGET:g}x_one":
                   ratios["batch_over_single"] <= BATCH_TARGET * len(scen) / 64,
               "at_least_half_the_hand_c_loop_speed":
                   ratios.get("speed_vs_hand_c_loop", 0.0) >= 0.5}
    targets["met"] = all(targets.values())
    load_avg = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "benchmark": "sim",
        "problem": problem.name,
        "problem_sha256": problem.sha256,
        "seed": seed,
        "studio": studio,
        "python_control": pcs,
        "hand_c_loop": hand,
        "ratios": dict(ratios, ideal_batch_over_single=ideal),
        "targets": targets,
        "notes": [
            "Wall times in s, the best of `repeats` calls (the batch: of half as many); the "
            "studio's are ClosedLoop.run (what simulate, the tuning objective and the ILC "
            "trials call) returning the outputs (x, y, u, u_cmd per sample) as numpy arrays "
            "and the loop state after the last step (single_with_states_s: one call that also "
            "returns the state at every sample); they exclude building/compiling (build_s, "
            "reported).",
            "hand_c_loop: CasADi's generated C of the same loop_step called from a plain C for "
            "loop in a program of its own, the same compiler flags, timed inside the program "
            "(best of `repeats`), outputs stored, the state in local buffers; its outputs are "
            "compared with the studio's to the bit (outputs_equal_studio).",
            "python-control is run on a shorter horizon than the studio and its wall time scaled "
            "per simulated second (wall_per_simulated_s); speedups compare time per simulated "
            "second.",
            "python-control gets the voltage the studio applied (after its DAC, clip and delay) "
            "as a zero-order hold (each value repeated 1e-9 of a step before the next sample, "
            "which its linear interpolation turns into a hold) and integrates the numpy "
            "right-hand side of the same plant with solve_ivp; 'default' is its default RK45 "
            "tolerance (rtol 1e-3), 'tight' LSODA with rtol 1e-8, atol 1e-14 m.",
            "Agreement: the studio's true position against python-control's on the same samples.",
            "The batch runs one C loop per scenario on `threads` threads (ctypes releases the "
            "GIL); its time is arithmetic, so its ratio to one scenario cannot go below "
            "scenarios / threads (32 for 64 scenarios on 2 CPUs; ideal_batch_over_single).",
            "Timings depend on the machine's load (environment.load_average).",
        ],
        "environment": {"python": platform.python_version(), "casadi": casadi.__version__,
                        "control": control.__version__, "scipy": scipy.__version__,
                        "numpy": np.__version__, "cpus": os.cpu_count(),
                        "load_average": list(load_avg) if load_avg else None,
                        "machine": platform.machine()},
    }


# -- command line --------------------------------------------------------------------------
