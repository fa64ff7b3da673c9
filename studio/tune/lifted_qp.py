"""An independent optimum of the feedforward on the linear part of the stage: a convex QP.

On a linear stage the optimal feedforward (:mod:`studio.tune.optimal_ff`) is the quadratic
programme

    ``min (1/N) sum_k (x_k - r_k)^2   s.t.   u_min <= v_j <= u_max``,

``x_k`` the position of the exact zero-order-hold model (:meth:`studio.models.plant.LinearParams.zoh`)
driven by the commands ``v_j`` applied ``d`` samples later (0 V before), plus a known
voltage-equivalent input ``w_k`` acting without delay.  :func:`lifted_qp` solves it with cvxpy
(Clarabel) on the sparse state-space form ``s_{k+1} = Ad s_k + Bd (u_k + w_k)``, positions in um
so that the solver's tolerances mean something; it is the same problem as the dense lifted form
``x = G v + F w`` and scales to horizons of many thousand samples.

For a hysteretic stage :func:`hysteretic_offset_V` gives the ``w`` of the hysteretic force taken
along the reference (the state of a displacement-driven model advanced along ``r``, its force as
the voltage ``-Fh / T``): the QP is then the optimum of a stage whose hysteresis follows the
reference exactly, an approximation of the nonlinear problem, exact only where ``x = r``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.errors import StudioError
from studio.models.plant import voltage_for
from studio.tune.optimal_ff import voltage_bounds

__all__ = ["lifted_qp", "hysteretic_offset_V"]

#: positions and velocities of the QP in um and um/s
_SCALE = 1e6


def lifted_qp(problem, extra_V=None, overrides: dict | None = None) -> tuple[np.ndarray, float]:
    """The range-constrained least-squares feedforward of the linear ZOH model.

    Parameters
    ----------
    problem : studio.problem.Problem
    extra_V : array_like, shape (N,), optional
        A known voltage-equivalent input over each period, acting without delay, V (None: none).
    overrides : dict, optional
        Plant-parameter overrides of the linear part (a scenario), e.g. ``{"gain_N_per_V": ..}``.

    Returns
    -------
    v_V : numpy.ndarray, shape (N - d - 1,)
        The free commands (command ``j`` applied from ``t_{j+d}``), V.
    rms_m : float
        The QP's RMS of ``x - r`` over the horizon, m (its own linear model).

    Raises
    ------
    studio.errors.StudioError
        ``extra_V`` of the wrong length, or the solver failing.
    """
    import cvxpy as cp

    lp = _linear(problem, overrides)
    Ad, Bd, _ = lp.zoh(problem.Ts_s)
    t = problem.time_s()
    r = problem.reference_m(t)
    N, d = len(t), int(problem.sensor.delay_samples)
    n = N - d - 1
    w = np.zeros(N) if extra_V is None else np.asarray(extra_V, float).ravel()
    if len(w) != N:
        raise StudioError(f"lifted QP: extra_V has {len(w)} samples, the horizon {N}")
    lo, hi = voltage_bounds(problem)
    v = cp.Variable(n)
    s = cp.Variable((2, N))
    u = cp.hstack([np.zeros(d), v]) if d else v  # over periods 0 .. N-2
    b = (_SCALE * Bd)[:, None]
    dyn = [s[:, 0] == 0, s[:, 1:] == Ad @ s[:, :-1] + b @ cp.reshape(u + w[:-1], (1, N - 1),
                                                                     order="C")]
    cost = cp.sum_squares(s[0, :] - _SCALE * r) / N
    prob = cp.Problem(cp.Minimize(cost), dyn + [v >= lo, v <= hi])
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise StudioError(f"lifted QP: the solver failed ({str(exc).splitlines()[0][:100]})"
                          ) from None
    if v.value is None:
        raise StudioError(f"lifted QP: no solution ({prob.status})")
    e = s.value[0] / _SCALE - r
    return np.clip(np.asarray(v.value, float), lo, hi), float(np.sqrt(np.mean(e ** 2)))


def hysteretic_offset_V(problem, overrides: dict | None = None, plant=None) -> np.ndarray:
    """The hysteretic force along the reference as a voltage over each period, ``-Fh / T`` (V).

    The hysteresis state starts at 0 and is advanced sample by sample along ``r``
    (:meth:`studio.models.hysteresis.Hysteresis.advance`); the value over period ``k`` is the
    mean of the forces at ``t_k`` and ``t_{k+1}`` (the last period holds).

    Parameters
    ----------
    problem : studio.problem.Problem
    overrides : dict, optional
        Plant-parameter overrides (a scenario).
    plant : studio.models.plant.Plant, optional
        Default ``problem.plant()``.

    Returns
    -------
    numpy.ndarray, shape (N,)
        V; zeros for a stage without hysteresis.

    Raises
    ------
    studio.errors.StudioError
        A voltage-driven hysteresis model (its force is not a function of the position alone).
    """
    plant = plant or problem.plant()
    N = len(problem.time_s())
    h = plant.hysteresis
    if h is None:
        return np.zeros(N)
    if h.driver != "x":
        raise StudioError(f"the hysteretic force along the reference needs a displacement-driven "
                          f"model, not '{h.name}'")
    p = plant.param_vector(overrides)
    names = plant.param_names
    ph = p[[names.index(k) for k in h.param_names]]
    q, dw = ca.SX.sym("q", h.n_state), ca.SX.sym("dw")
    pp = ca.SX.sym("p", len(ph))
    step = ca.Function("along_r", [q, dw, pp], [h.advance(q, dw, pp, plant.sign_eps),
                                                h.force(q, ca.sign(dw), pp, p)])
    r = problem.reference_m(problem.time_s())
    dr = np.diff(r, append=r[-1])
    sweep = step.mapaccum("along_r_all", N)
    _, fh = sweep(np.zeros(h.n_state), dr[None, :], np.tile(ph[:, None], (1, N)))
    # mapaccum's second output is each step's force at its start state: Fh(t_k)
    fh = np.asarray(fh, float).ravel()
    mid = 0.5 * (fh + np.append(fh[1:], fh[-1]))
    return np.asarray(voltage_for(-mid, p), float)


def _linear(problem, overrides):
    """The problem's linear parameters with a scenario's overrides of M, D, K and T."""
    lp = problem.linear
    if not overrides:
        return lp
    import dataclasses

    from studio.models.plant import PLANT_KEYS

    changes = {PLANT_KEYS.get(k, k): float(v) for k, v in overrides.items()
               if PLANT_KEYS.get(k, k) in ("M_kg", "D_Ns_per_m", "K_N_per_m", "T_N_per_V")}
    return dataclasses.replace(lp, **changes)
