"""Constrained optimal feedforward: the held voltage sequence that tracks a known reference best.

Over the problem's horizon ``t_k = k Ts``, ``k = 0 .. N-1``, the commanded voltages ``u_k`` (V)
are held over a period and applied from ``t_{k+d}`` (``d`` the loop delay; the stage is at rest
with 0 V before).  The optimum minimises the RMS of ``x(t_k) - r(t_k)`` over the whole horizon
(the studio's convention, :func:`studio.metrics.rms`), ``x`` the position of the *nonlinear*
design model (its hysteresis and creep included), subject to the actuator's range,

    ``max(u_min, g dac_min) <= u_k <= min(u_max, g dac_max)``   (``g`` the amplifier gain),

either for the worst scenario of the variation set (an epigraph variable ``t`` with ``S``
constraints ``ms_s(u) <= t``, ``ms_s`` the mean squared error of scenario ``s``) or for their mean.

It is solved by single shooting (:class:`studio.tune.shooting.Shooting`: the compiled period
accumulated over the horizon, exact gradients by an adjoint sweep) with IPOPT.  The Hessian is
the Gauss-Newton one, ``sum_s lambda_s (2/N) J_s^T J_s`` with ``J_s = dx/du`` of scenario ``s``
(exact for a linear stage, where IPOPT then converges in a few iterations), on horizons whose
Jacobians fit in memory, and IPOPT's limited-memory approximation on longer ones.  The start
is the inverse-model feedforward's voltage (:class:`studio.controllers.feedforward.FeedForward`,
or the static inverse for a model it cannot invert) clipped to the range.

Quantisation, noise and the sensor are not part of the problem: the voltage is the one at the
actuator, and the predicted RMS that of the true position.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from studio.errors import StudioError
from studio.tune.shooting import Shooting

__all__ = ["OptimalFeedforward", "optimal_feedforward", "voltage_bounds", "start_voltage",
           "OBJECTIVES", "HESSIANS"]

OBJECTIVES = ("worst", "mean")
HESSIANS = ("auto", "gauss-newton", "lbfgs")

#: largest Jacobian (bytes over all scenarios) the automatic choice builds a Gauss-Newton
#: Hessian from; longer horizons use the limited-memory approximation
GN_MAX_BYTES = 400_000_000

#: Levenberg-Marquardt damping of the Gauss-Newton Hessian, relative to its mean diagonal
GN_DAMPING = 1e-3

#: IPOPT's outcomes that leave a usable voltage (the iterate is feasible: bounds only, and the
#: epigraph constraints are kept feasible by the start)
_USABLE = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
           "Maximum_CpuTime_Exceeded", "Search_Direction_Becomes_Too_Small",
           "Feasible_Point_Found", "User_Requested_Stop"}


@dataclass
class OptimalFeedforward:
    """An optimal feedforward voltage and what the model predicts for it.

    Attributes
    ----------
    t_s : numpy.ndarray, shape (N,)
        Sample instants, s.
    u_cmd_V : numpy.ndarray, shape (N,)
        Commanded voltage at each sample (applied ``delay_samples`` later), V.
    rms_m : numpy.ndarray, shape (S,)
        Predicted RMS tracking error per scenario, m.
    start_rms_m : numpy.ndarray, shape (S,)
        The same for the start (the clipped inverse feedforward), m.
    scenarios : list of dict
        Plant-parameter overrides per scenario (nominal ``{}`` first when given so).
    objective : {"worst", "mean"}
    hessian : {"gauss-newton", "lbfgs"}
        The Hessian IPOPT used.
    u_min_V, u_max_V : float
        The bounds (the effective actuator range), V.
    delay_samples : int
    status : str
        IPOPT's return status.
    iterations : int
    wall_s : float
        Solve time (model build and start included), s.
    evaluations : int
        Simulations of the horizon (all scenarios at once).
    """

    t_s: np.ndarray
    u_cmd_V: np.ndarray
    rms_m: np.ndarray
    start_rms_m: np.ndarray
    scenarios: list
    objective: str
    hessian: str
    u_min_V: float
    u_max_V: float
    delay_samples: int
    status: str
    iterations: int
    wall_s: float
    evaluations: int = 0
    start: str = "ff"
    notes: dict = field(default_factory=dict)

    @property
    def worst_rms_m(self) -> float:
        """The largest predicted RMS over the scenarios, m."""
        return float(np.max(self.rms_m))

    @property
    def mean_rms_m(self) -> float:
        """The mean predicted RMS over the scenarios, m."""
        return float(np.mean(self.rms_m))

    @property
    def at_bounds(self) -> dict:
        """Samples of the free commands at the lower and upper bound (within 1 uV)."""
        u = self.u_cmd_V[:len(self.u_cmd_V) - self.delay_samples - 1]
        return {"lower": int(np.sum(u <= self.u_min_V + 1e-6)),
                "upper": int(np.sum(u >= self.u_max_V - 1e-6))}

    def to_dict(self) -> dict:
        """Plain values (lists and floats) for JSON."""
        return {"objective": self.objective, "hessian": self.hessian, "status": self.status,
                "iterations": int(self.iterations), "wall_s": float(self.wall_s),
                "evaluations": int(self.evaluations), "start": self.start,
                "u_min_V": float(self.u_min_V), "u_max_V": float(self.u_max_V),
                "delay_samples": int(self.delay_samples),
                "rms_m": [float(v) for v in self.rms_m],
                "start_rms_m": [float(v) for v in self.start_rms_m],
                "worst_rms_m": self.worst_rms_m, "mean_rms_m": self.mean_rms_m,
                "at_bounds": self.at_bounds, "scenarios": [dict(s) for s in self.scenarios],
                "t_s": [float(v) for v in self.t_s],
                "u_cmd_V": [float(v) for v in self.u_cmd_V], "notes": dict(self.notes)}


def voltage_bounds(problem) -> tuple[float, float]:
    """The effective actuator range (V): ``[u_min, u_max]`` within ``g [dac_min, dac_max]``."""
    a = problem.actuator
    g = a.amplifier_gain
    lo = max(a.u_min_V, min(g * a.dac_min_V, g * a.dac_max_V))
    hi = min(a.u_max_V, max(g * a.dac_min_V, g * a.dac_max_V))
    if not lo < hi:
        raise StudioError(f"the actuator range is empty: [{lo:g}, {hi:g}] V; check [actuator] "
                          "u_min_V, u_max_V, dac_min_V, dac_max_V and amplifier_gain")
    return float(lo), float(hi)


def start_voltage(problem, plant=None) -> tuple[np.ndarray, str]:
    """The inverse feedforward's commanded voltage (V, shape (N,)) and which inverse it is.

    The ``ff`` controller (:class:`~studio.controllers.feedforward.FeedForward`, delay
    compensated) simulated on an ideal chain with the problem's delay; for a model it cannot
    invert (voltage-driven hysteresis), the static inverse ``K r(t_{k+d}) / T``.  Not clipped.
    """
    from studio.controllers.registry import build_controller
    from studio.errors import DesignError
    from studio.simulate import IOChain, simulate

    d = problem.sensor.delay_samples
    try:
        ctrl = build_controller(problem, "ff")
    except DesignError:
        lp = problem.linear
        t = problem.time_s() + d * problem.Ts_s
        return lp.K_N_per_m * problem.reference_m(t) / lp.T_N_per_V, "static-inverse"
    res = simulate(problem, ctrl, io=IOChain(delay_samples=d), plant=plant or problem.plant(),
                   converge=False)
    return np.asarray(res.u_cmd_V[0], float), "ff"


class _Oracle:
    """The scaled mean squares of the scenarios, their Jacobian and the Gauss-Newton Hessian,
    cached per point; reports progress."""

    def __init__(self, model: Shooting, scale_m2: float, progress, t0: float):
        self.model = model
        self.scale = scale_m2
        self.progress = progress
        self.t0 = t0
        self.last_report = t0
        self.evaluations = 0
        self._gn_key = None
        self._gn = None

    def ms(self, v):
        self.evaluations += 1
        out = self.model.mean_squares(v) / self.scale
        self._report(out)
        return out

    def _report(self, ms_scaled):
        if self.progress is None:
            return
        now = time.perf_counter()
        if now - self.last_report < 2.0:
            return
        self.last_report = now
        info = {"elapsed_s": now - self.t0, "evaluations": self.evaluations,
                "worst_rms_m": math.sqrt(float(np.max(ms_scaled)) * self.scale)}
        if callable(self.progress):
            self.progress(info)
        else:
            print(f"optimal-ff: {info['elapsed_s']:.0f} s, {info['evaluations']} simulations, "
                  f"worst RMS {info['worst_rms_m'] * 1e9:.4g} nm", file=sys.stderr, flush=True)

    def _jacobians(self, v):
        key = np.ascontiguousarray(v).tobytes()
        if key != self._gn_key:
            e, J = self.model.jacobians(v)
            self._gn_key, self._gn = key, (e, J)
        return self._gn

    def jac(self, v, gauss_newton: bool):
        if gauss_newton:
            e, J = self._jacobians(v)
            return 2.0 * np.einsum("sk,skj->sj", e, J) / (self.model.N * self.scale)
        return self.model.gradients(v)[1] / self.scale

    def hessian(self, v, weights):
        """``sum_s weights_s (2/N) J_s^T J_s`` (scaled), (n, n)."""
        _, J = self._jacobians(v)
        Jw = J * np.sqrt(np.maximum(weights, 0.0))[:, None, None]
        Jw = Jw.reshape(-1, J.shape[2])
        H = 2.0 * (Jw.T @ Jw) / (self.model.N * self.scale)
        H[np.diag_indices_from(H)] += GN_DAMPING * float(np.mean(np.diag(H)))
        return H


class _MeanSquares(ca.Callback):
    """``ms(v) -> (S,)``: the scaled mean squares, with their Jacobian."""

    def __init__(self, oracle: _Oracle, n: int, gauss_newton: bool):
        ca.Callback.__init__(self)
        self.oracle, self.n, self.S, self.gn = oracle, n, oracle.model.S, gauss_newton
        self._jac = None
        self.construct("optff_ms", {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.S, 1)

    def eval(self, arg):
        return [ca.DM(self.oracle.ms(np.asarray(arg[0]).ravel()))]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _MeanSquaresJacobian(name, self.oracle, self.n, self.gn, opts)
        return self._jac


class _MeanSquaresJacobian(ca.Callback):
    """``(v, ms) -> d ms / d v`` (S, n)."""

    def __init__(self, name, oracle: _Oracle, n: int, gauss_newton: bool, opts):
        ca.Callback.__init__(self)
        self.oracle, self.n, self.S, self.gn = oracle, n, oracle.model.S, gauss_newton
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1) if i == 0 else ca.Sparsity.dense(self.S, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.S, self.n)

    def eval(self, arg):
        return [ca.DM(self.oracle.jac(np.asarray(arg[0]).ravel(), self.gn))]


class _GaussNewtonHessian(ca.Callback):
    """IPOPT's ``hess_lag(x, p, lam_f, lam_g)``: the upper triangle of the Gauss-Newton Hessian
    of the Lagrangian (the epigraph variable, if any, last and with a zero row)."""

    def __init__(self, oracle: _Oracle, n: int, n_x: int, n_g: int, worst: bool):
        ca.Callback.__init__(self)
        self.oracle, self.n, self.n_x, self.n_g, self.worst = oracle, n, n_x, n_g, worst
        self.construct("optff_hess_lag", {"enable_fd": False})

    def get_n_in(self):
        return 4

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.n_x, 1), ca.Sparsity.dense(0, 1),
                ca.Sparsity.dense(1, 1), ca.Sparsity.dense(self.n_g, 1)][i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.upper(self.n_x)

    def eval(self, arg):
        x = np.asarray(arg[0]).ravel()
        S = self.oracle.model.S
        if self.worst:
            # the multipliers of the epigraph constraints sum to 1 at the optimum; IPOPT's
            # first estimates may be near 0, and a Hessian near 0 makes wild steps, so the
            # weight short of 1 is spread over the scenarios
            w = np.maximum(np.asarray(arg[3]).ravel(), 0.0)
            w = w + max(0.0, 1.0 - float(np.sum(w))) / S
        else:
            w = np.full(S, float(arg[2]) / S)
        H = np.zeros((self.n_x, self.n_x))
        H[:self.n, :self.n] = self.oracle.hessian(x[:self.n], w)
        return [ca.triu(ca.DM(H))]


def optimal_feedforward(problem, *, scenarios: list[dict] | None = None, objective: str = "worst",
                        plant=None, max_iter: int | None = None, hessian: str = "auto",
                        start_V=None, tol: float = 1e-9, progress=None) -> OptimalFeedforward:
    """The commanded voltage sequence that minimises the RMS tracking error of the known
    reference on the nonlinear design model, within the actuator range (see the module
    docstring).

    Parameters
    ----------
    problem : studio.problem.Problem
    scenarios : list of dict, optional
        Design-model parameter overrides per scenario (default the design-side uncertainty,
        ``problem.design_view().scenarios()``; ``[{}]`` for the nominal model alone).
    objective : {"worst", "mean"}
        The largest RMS over the scenarios (epigraph form) or their mean squared error.
    plant : studio.models.plant.Plant, optional
        The model (default ``problem.plant()``, the design model).
    max_iter : int, optional
        IPOPT iterations (default 50 with the Gauss-Newton Hessian, 3000 with L-BFGS).
    hessian : {"auto", "gauss-newton", "lbfgs"}
        ``"auto"``: Gauss-Newton when the scenarios' Jacobians take at most
        :data:`GN_MAX_BYTES`, else L-BFGS.
    start_V : array_like, optional
        Start (commanded voltage, V, shape (N,)); default the clipped inverse feedforward
        (:func:`start_voltage`).
    tol : float
        IPOPT's tolerance (on the objective scaled to 1 at the start).
    progress : callable or bool, optional
        ``progress(info)`` about every 2 s with ``elapsed_s``, ``evaluations`` and
        ``worst_rms_m``; True: a line on stderr instead; None (default): silent.

    Returns
    -------
    OptimalFeedforward

    Raises
    ------
    studio.errors.StudioError
        An unknown objective or Hessian, an empty actuator range, or IPOPT failing.
    """
    t0 = time.perf_counter()
    if objective not in OBJECTIVES:
        raise StudioError(f"optimal feedforward: unknown objective '{objective}'; use one of "
                          f"{list(OBJECTIVES)}")
    if hessian not in HESSIANS:
        raise StudioError(f"optimal feedforward: unknown hessian '{hessian}'; use one of "
                          f"{list(HESSIANS)}")
    plant = plant or problem.plant()
    # the design-side uncertainty by default: overrides of the truth's scenarios applied to the
    # design model would hand the design the truth's values
    scen = list(problem.design_view().scenarios() if scenarios is None else scenarios) or [{}]
    t = problem.time_s()
    r = problem.reference_m(t)
    d = int(problem.sensor.delay_samples)
    lo, hi = voltage_bounds(problem)
    pp = np.stack([plant.param_vector(s) for s in scen], axis=1)
    sim = problem.simulation
    model = Shooting(plant, problem.Ts_s, r, pp, d, substeps=sim.substeps or None,
                     integrator=sim.integrator)
    n, S = model.n_free, model.S
    if start_V is None:
        u0, start = start_voltage(problem, plant)
    else:
        u0, start = np.asarray(start_V, float).ravel(), "given"
        if len(u0) != len(t):
            raise StudioError(f"optimal feedforward: the start has {len(u0)} samples, the "
                              f"horizon {len(t)}; pass one voltage per sample of time_s()")
    v0 = np.clip(u0[:n], lo, hi)
    ms0 = model.mean_squares(v0)
    if hessian == "auto":
        hessian = "gauss-newton" if S * model.N * n * 8 <= GN_MAX_BYTES else "lbfgs"
    gn = hessian == "gauss-newton"
    scale = float(np.max(ms0)) if np.max(ms0) > 0 else 1e-18
    oracle = _Oracle(model, scale, progress, t0)
    ms_fn = _MeanSquares(oracle, n, gn)

    worst = objective == "worst" and S > 1
    v = ca.MX.sym("u", n)
    if worst:
        tt = ca.MX.sym("t")
        x = ca.vertcat(v, tt)
        m = ms_fn(v)
        nlp = {"x": x, "f": tt, "g": m - tt}
        x0 = np.concatenate([v0, [float(np.max(ms0)) / scale * (1 + 1e-6)]])
        lbx = np.concatenate([np.full(n, lo), [0.0]])
        ubx = np.concatenate([np.full(n, hi), [np.inf]])
        bounds = {"lbg": -np.inf, "ubg": 0.0}
        n_x, n_g = n + 1, S
    else:
        x = v
        nlp = {"x": x, "f": ca.sum1(ms_fn(v)) / S}
        x0, lbx, ubx = v0, np.full(n, lo), np.full(n, hi)
        bounds = {}
        n_x, n_g = n, 0
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.tol": tol, "ipopt.acceptable_tol": 10 * tol, "ipopt.acceptable_iter": 5,
            "ipopt.max_iter": int(max_iter or (50 if gn else 3000))}
    keep = [ms_fn]
    if gn:
        hess = _GaussNewtonHessian(oracle, n, n_x, n_g, worst)
        keep.append(hess)
        opts["hess_lag"] = hess
    else:
        opts.update({"ipopt.hessian_approximation": "limited-memory",
                     "ipopt.limited_memory_max_history": 30})
    solver = ca.nlpsol("optimal_ff", "ipopt", nlp, opts)
    try:
        sol = solver(x0=x0, lbx=lbx, ubx=ubx, **bounds)
    except RuntimeError as exc:
        raise StudioError(f"optimal feedforward: IPOPT stopped with an error "
                          f"({str(exc).splitlines()[0][:120]}); check the problem's model and "
                          "limits, or try hessian='lbfgs'") from exc
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if not stats.get("success", False) and status not in _USABLE:
        raise StudioError(f"optimal feedforward: IPOPT failed ({status}) after "
                          f"{stats.get('iter_count', 0)} iterations; try another start, "
                          "hessian='lbfgs' or a larger max_iter")
    v_opt = np.clip(np.asarray(sol["x"]).ravel()[:n], lo, hi)
    rms = model.rms_m(v_opt)
    if not np.all(np.isfinite(rms)):
        raise StudioError("optimal feedforward: the optimum's simulation is not finite; check "
                          "the problem's model parameters")
    del keep
    return OptimalFeedforward(
        t_s=t, u_cmd_V=model.commanded(v_opt), rms_m=rms, start_rms_m=np.sqrt(ms0),
        scenarios=scen, objective=objective, hessian=hessian, u_min_V=lo, u_max_V=hi,
        delay_samples=d, status=status, iterations=int(stats.get("iter_count", 0)),
        wall_s=time.perf_counter() - t0, evaluations=oracle.evaluations, start=start,
        notes={"substeps": int(model.substeps), "integrator": sim.integrator,
               "free_commands": int(n)})
