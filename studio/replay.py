"""The converged reference of a run: its applied voltage replayed open loop (see
:mod:`studio.simulate`, "Converged by construction").

:func:`replay` drives the plant with held voltages at many sub-steps (one sub-step accumulated
over the period, the horizon one compiled C loop per scenario); :func:`accuracy_check` compares a
run's true position with it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.numerics.c_loop import C_LOOP_SEGMENT_WORK, CLoop
from studio.numerics.compile import CompileError
from studio.numerics.horizon import horizon, map_scenarios, run_segmented, segment_steps

__all__ = ["replay", "accuracy_check", "clearly_inaccurate"]


def replay(plant, Ts_s: float, u_V: np.ndarray, p_plant: np.ndarray, substeps: int,
           integrator: str = "rk4") -> np.ndarray:
    """The true position (m) of ``plant`` driven open loop by held voltages, row k at ``t_k``.

    Parameters
    ----------
    plant : studio.models.plant.Plant
    Ts_s : float
        Period of the held voltage, s.
    u_V : numpy.ndarray, shape (S, N) or (N,)
        Voltage held over ``[t_k, t_k + Ts)``, V (a :class:`SimResult`'s ``u_V``).
    p_plant : numpy.ndarray, shape (n_par, S) or (n_par,)
        Plant parameters per scenario.
    substeps : int
        Sub-steps per period.
    integrator : {"rk4", "exp"}

    Returns
    -------
    numpy.ndarray, shape (S, N)
        ``x(t_k)``; row 0 the state at rest.
    """
    u = np.atleast_2d(np.asarray(u_V, float))
    pp = np.asarray(p_plant, float)
    pp = pp[:, None] if pp.ndim == 1 else pp
    S, n = u.shape
    # one sub-step accumulated over the period (a loop in the generated C), not the period
    # unrolled into hundreds of sub-steps: the same arithmetic, compiled in a fraction of the time
    sub = plant.functions(Ts_s / substeps, 1, integrator)
    nz = plant.n_state
    z, up, uk = ca.SX.sym("z", nz), ca.SX.sym("u_prev"), ca.SX.sym("u")
    p = ca.SX.sym("p", pp.shape[0])
    zj = sub["jump"](z, uk - up, p)
    inner = ca.Function("replay_inner", [z, uk, p], [sub["step"](z, uk, uk, p)])
    um, pm, wm = ca.MX.sym("u"), ca.MX.sym("p", pp.shape[0]), ca.MX.sym("w", nz + 1)
    acc = inner.mapaccum("replay_period", int(substeps))
    jump = ca.Function("replay_jump", [z, up, uk, p], [zj, plant.position(z)])
    zj_m, pos = jump(wm[:nz], wm[nz], um, pm)
    z_end = acc(zj_m, ca.repmat(um, 1, int(substeps)), pm)[:, -1]
    step = ca.Function("replay_step", [wm, um, pm], [ca.vertcat(z_end, um), pos])
    seg_work = None
    try:
        make = CLoop(step, per_step=(1,)).make(S)
        seg_work = C_LOOP_SEGMENT_WORK
    except CompileError:  # no compiler: the interpreter gives the same numbers
        mapped = {}

        def make(L):
            if L not in mapped:
                mapped[L] = map_scenarios(horizon(step, L, per_step=(1,), name="replay"), S)
            return mapped[L]

    # segments of about a second of work, so that Ctrl-C is seen (the same numbers as one call)
    work = (inner.n_instructions() * int(substeps) + jump.n_instructions()) * S
    # a mapped horizon takes the scenarios' per-step inputs side by side: (1, S * n)
    _, x = run_segmented(make, n, segment_steps(n, work, work=seg_work),
                         [np.zeros((nz + 1, S)), u.reshape(1, S * n), pp], per_step=(1,),
                         n_cols=S)
    return np.asarray(x).reshape(S, n)


#: :func:`clearly_inaccurate` replays at a quarter of the reference's RK4 sub-steps (``h
#: |lambda_fast| <= 0.2``): measured on the thesis, fast-scan and P-841 loops, such a replay is
#: at most 3.3e-13 m RMS off the reference at eight times the sub-steps, a third of
#: :data:`COARSE_MIN_TOLERANCE_M`
COARSE_FRACTION = 4
#: smallest tolerance (m RMS) for which a coarse replay may decide that a run is not converged
COARSE_MIN_TOLERANCE_M = 1e-12


def clearly_inaccurate(plant, Ts_s: float, result: "SimResult", p_plant: np.ndarray,
                       tolerance_m: float) -> bool:
    """Whether a run is off its converged reference by more than ``tolerance_m`` already by a
    coarse replay (``True`` only when it deviates from it by twice the tolerance).

    A run that is refined anyway needs no converged reference to be rejected: its deviation
    from a replay a quarter as fine (:data:`COARSE_FRACTION`), which is within a third of
    :data:`COARSE_MIN_TOLERANCE_M` of the converged one, exceeds the tolerance whenever it
    exceeds twice it.  ``False`` means "check it properly" (:func:`accuracy_check`): always for
    tolerances below that floor and for kinked hysteresis (whose reference is another
    integrator).
    """
    if tolerance_m < COARSE_MIN_TOLERANCE_M or (plant.hysteresis is not None
                                                and plant.hysteresis.kinked):
        return False
    n = max(1, plant.reference_substeps(Ts_s) // COARSE_FRACTION)
    d = result.x_m - replay(plant, Ts_s, result.u_V, p_plant, n, "rk4")
    with np.errstate(over="ignore", invalid="ignore"):
        rms = np.sqrt(np.mean(d ** 2, axis=1))
    return bool(np.max(rms) > 2.0 * tolerance_m)  # NaN (a diverged run): checked properly


def accuracy_check(plant, Ts_s: float, result: "SimResult", p_plant: np.ndarray,
                   substeps: int) -> dict:
    """Deviation of a run's true position from the converged reference replay (:func:`replay`).

    Returns
    -------
    dict
        ``reference`` (what it is), ``reference_substeps``, ``substeps`` (the run's),
        ``max_abs_dx_m`` and ``rms_dx_m`` (the largest over the scenarios), and per scenario
        ``scenario_rms_dx_m``.
    """
    if plant.hysteresis is not None and plant.hysteresis.kinked:
        # RK4 on a rate with kinks is first order (measured for play operators: 1e-10 m RMS
        # off at 568 sub-steps); the exponential integrator advances such a state exactly
        # along the travelled path, and 16 times the run's sub-steps converge it
        n_ref, method, integrator = 16 * substeps, "the exponential integrator", "exp"
    else:
        n_ref, method, integrator = plant.reference_substeps(Ts_s), "RK4", "rk4"
    ref = replay(plant, Ts_s, result.u_V, p_plant, n_ref, integrator)
    d = result.x_m - ref
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging run: inf, reported as such
        rms = np.sqrt(np.mean(d ** 2, axis=1))
    return {"reference": f"the applied voltage replayed open loop with {method}",
            "reference_substeps": int(n_ref), "substeps": int(substeps),
            "max_abs_dx_m": float(np.max(np.abs(d))), "rms_dx_m": float(np.max(rms)),
            "scenario_rms_dx_m": rms.tolist()}
