"""The output-error model shared by every identification method.

One record ``(t_k, u_k, x_k)``, ``k = 0..N``, and a :class:`~studio.models.plant.Plant` define the
model output ``y_k(p, c)``: the plant's named ``step(z, u_k, u_{k+1}, p)`` (voltage linear between
samples, i.e. a first-order hold, which suits a smoothly sampled measured voltage; with the
record's ``hold = "zoh"`` ``step(z, u_k, u_k, p)``, the voltage held over each period as a DAC or a
wave generator outputs it: on a stage resonating near the sampling rate the two differ by
some per cent in mass and damping) accumulated over
the record with ``mapaccum``, plus an optional constant sensor offset.  The fitness is the thesis'
eq. 25: the RMS of ``y_k - x_k`` over the samples after the first ``skip_s`` seconds.

Initial state
-------------
By default a record starts at rest: ``x = 0``, ``v = 0``, hysteresis state ``q = 0``, no offset.
With ``estimate_initial_state=True`` the unknowns ``c = [offset_m, q_1, ..., q_nq]`` join the
fitted parameters: the model output is ``x + offset_m``, the initial position is the first
measured sample minus the offset, the initial velocity a local line fit of the first samples,
and the hysteresis memory ``q0`` is free (a real record does not start in the virgin state: the
real stage rests at -1.68 um at 0 V).

Single shooting
---------------
The residual is one simulation from the initial state (single shooting).  Every model of the
studio is stable (the Dahl models in both directions, SPEC section 3; the mechanics are damped),
so sensitivities stay bounded over long records and no shooting nodes are needed; multiple
shooting would add ``n_state`` unknowns per node.  Measured: on the synthetic records of the
tests Gauss-Newton converges from 20-30 % off in 10-15 evaluations; on the real record the
equation-error start is already within 10 % of the final RMS, and the remaining evaluations creep
along poorly determined directions (which the report names).

One caveat of single shooting with a displacement-driven Dahl model and quasi-static mechanics:
if the mechanics settle within one integrator sub-step and the hysteretic stiffness exceeds
``K``, the plant's explicit force coupling is unstable and trial points diverge (measured on the
real record); :func:`default_substeps` keeps the sub-step at a quarter of the slower mechanical
time constant, see :func:`quasi_static_mechanics`.

Exact derivatives
-----------------
Sensitivities ``S = dz/d(p_fit, c)`` are propagated with the step, ``S+ = (dstep/dz) S +
dstep/dp``, as one augmented CasADi function accumulated over the record: the Jacobian of the
residual is exact (to rounding) and costs one pass.  If a C compiler is found the step functions
are compiled once (cached on disk by the hash of their generated C code): about 15x faster than
CasADi's virtual machine for the model and 15x for the sensitivities (measured on the thesis
plant at 5 kHz with 12 RK4 sub-steps: 4.5 ms against 85 ms, 23 ms against 340 ms, per 2500
samples).
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np
import scipy.optimize

from studio.errors import DataError
from studio.identify.parameters import default_substeps, make_plant, resolve_fit, with_params
from studio.identify.result import IdentResult
from studio.models.plant import Plant
from studio.numerics.c_loop import C_LOOP_SEGMENT_WORK, CLoop, sum_of_squares
from studio.numerics.compile import CompileError, compile_function
from studio.numerics.horizon import map_scenarios, run_segmented, segment_steps
from studio.numerics.sensitivity import sensitivity_step

__all__ = ["OutputError", "check_record", "predict", "validate", "fit_initial_state"]

def cost_window(record, skip_s: float) -> int:
    if not (isinstance(skip_s, (int, float)) and math.isfinite(skip_s) and skip_s >= 0):
        raise DataError(f"skip must be a finite number of seconds >= 0, got {skip_s!r}",
                        where="--skip")
    tol = 1e-6 * record.Ts_s
    k0 = int(np.searchsorted(record.t_s - record.t_s[0], skip_s - tol))
    if record.n - k0 < 2:
        where = str(record.path) if record.path else "record"
        raise DataError(
            f"--skip {skip_s:g} s leaves {max(record.n - k0, 0)} sample(s) of a "
            f"{record.duration_s:g} s record in the cost; skip less", where=where)
    return k0


def check_record(record, where: str | None = None) -> None:
    """Refuse records no identification can use (one-line :class:`DataError`)."""
    where = where or (str(record.path) if record.path else "record")
    if record.n < 10:
        raise DataError(f"{record.n} samples; identification needs at least 10", where=where)
    if float(np.ptp(record.x_m)) == 0.0:
        raise DataError("displacement column x_m is constant; the record shows no motion to fit",
                        where=where)


class OutputError:
    """Simulated output, residuals and exact Jacobians of one plant on one record.

    Parameters
    ----------
    plant : Plant
        The model; its parameter values are the defaults of every unfitted parameter.
    record : Record
        Input and measured displacement (uniform step ``record.Ts_s``).
    fit : list of str
        Parameter names to fit (``Plant.param_names``).
    skip_s : float
        Seconds at the start of the record left out of the cost (s).
    estimate_initial_state : bool
        Also estimate ``[offset_m, q_1..q_nq]`` (see the module notes).
    substeps : int, optional
        Integrator sub-steps per sample; by default :func:`default_substeps` at the plant's
        parameter values.
    jit : "auto" or bool
        Compile the step functions (see :func:`compile_function`).
    """

    def __init__(self, plant: Plant, record, fit, *, skip_s: float = 0.0,
                 estimate_initial_state: bool = False, substeps: int | None = None, jit="auto"):
        check_record(record)
        self.plant = plant
        self.record = record
        self.names = list(plant.param_names)
        self.fit = resolve_fit(fit, self.names) if len(fit) else []
        self.fit_idx = [self.names.index(n) for n in self.fit]
        self.p_start = plant.param_vector()
        self.Ts = record.Ts_s
        self.N = record.n - 1
        self.k0 = cost_window(record, skip_s)
        self.skip_s = skip_s
        self.y = np.asarray(record.x_m, dtype=float)
        self.y_win = self.y[self.k0:]
        self.u = np.asarray(record.u, dtype=float)
        # the input at the start and the end of every period (linear between, or held)
        self._u0 = self.u[None, :-1]
        self._u1 = self.u[None, :-1] if record.hold == "zoh" else self.u[None, 1:]
        self.nz = plant.n_state
        self.nq = plant.nq
        # the position the stage shows: x itself, or with creep and a structural mode a fixed
        # combination of states (row @ z)
        self._row = plant.position_row
        self._x_only = bool(self._row[0] == 1.0 and np.count_nonzero(self._row) == 1)
        self._im = plant._slices()[0]["m"]
        self.estimate_initial_state = bool(estimate_initial_state)
        self.ic_names = (["offset_m"] + [f"q{j + 1}" for j in range(self.nq)]
                         if self.estimate_initial_state else [])
        self.substeps = int(substeps) if substeps else default_substeps(plant, self.Ts)
        self.jit = jit
        self._step = None
        self._sim = None
        self._aug = None
        self.evaluations = 0
        # Initial velocity from a line through the first samples: a single five-point
        # derivative of a noisy record (0.05 um at 5 kHz) would be larger than the motion.
        m = min(record.n, 11)
        tt = record.t_s[:m] - record.t_s[0]
        self.v0 = float(np.polyfit(tt, self.y[:m], 1)[0]) if m >= 3 else 0.0

    # -- functions ------------------------------------------------------------------------------
    def _plain_step(self) -> ca.Function:
        fns = self.plant.functions(self.Ts, self.substeps)
        z = ca.SX.sym("z", self.nz)
        u0, u1 = ca.SX.sym("u0"), ca.SX.sym("u1")
        p = ca.SX.sym("p", len(self.names))
        return ca.Function("ident_step", [z, u0, u1, p], [fns["step"](z, u0, u1, p)])

    def _step_fn(self):
        if self._step is None:
            self._step = compile_function(self._plain_step(), self.jit)
        return self._step

    def simulator(self) -> ca.Function:
        """``sim(z0, U0, U1, p) -> Z`` (``nz x N``): the step accumulated over the record."""
        if self._sim is None:
            self._sim = self._step_fn().mapaccum("ident_sim", self.N)
        return self._sim

    def _aug_fn(self):
        """``aug(X0, U0, U1, p) -> X`` (states and sensitivities after every step): one
        compiled C loop (:class:`~studio.numerics.c_loop.CLoop`), else the step accumulated in
        CasADi (the same numbers)."""
        if self._aug is None:
            f = sensitivity_step(self._plain_step(), 3, self.fit_idx, n_free=len(self.ic_names),
                                 name="ident_sens_step")
            loop = self._loop_of(f)
            if loop is not None:
                N = self.N
                self._aug = lambda *args: run_segmented(
                    loop.make(1), N, segment_steps(N, f.n_instructions(),
                                                   work=C_LOOP_SEGMENT_WORK),
                    list(args), (1, 2), 1)[0]
            else:
                self._aug = compile_function(f, self.jit).mapaccum("ident_sens", self.N)
        return self._aug

    def _loop_of(self, step: ca.Function):
        """``step``'s compiled C loop, or None (no JIT wanted, or no compiler with "auto")."""
        if self.jit is False:
            return None
        try:
            return CLoop(step, per_step=(1, 2))
        except CompileError:
            if self.jit is True:
                raise
            return None

    def prepare(self) -> float:
        """Build (and compile) the functions now; returns the time it took (s)."""
        t0 = time.perf_counter()
        self._step_fn()
        self._aug_fn()
        return time.perf_counter() - t0

    # -- evaluation -----------------------------------------------------------------------------
    def full_params(self, p_fit) -> np.ndarray:
        """The full parameter vector with the fitted entries replaced by ``p_fit``."""
        p = self.p_start.copy()
        p[self.fit_idx] = np.asarray(p_fit, dtype=float)
        return p

    def z0(self, c=None) -> np.ndarray:
        """Initial state for initial-state unknowns ``c`` (``[offset_m, q...]``; None: at rest)."""
        z = np.zeros(self.nz)
        if self.estimate_initial_state and c is not None:
            c = np.asarray(c, dtype=float)
            z[0] = self.y[0] - c[0]
            z[1] = self.v0
            z[2:2 + self.nq] = c[1:]
            if self._im.stop > self._im.start:  # a structural mode at rest follows x
                z[self._im.start], z[self._im.start + 1] = z[0], self.v0
        # |q|^n of the voltage-driven Bouc-Wen has d/dn = |q|^n ln|q|, NaN at q = 0 in floating
        # point although its limit is 0; a state of 1e-300 gives the limit and moves nothing.
        q = z[2:2 + self.nq]
        z[2:2 + self.nq] = np.where(q == 0.0, 1e-300, q)
        return z

    def _position(self, Z):
        """The shown position from states (rows of ``Z``: the state vector)."""
        return Z[0] if self._x_only else self._row @ Z

    def offset(self, c=None) -> float:
        """The sensor offset (m) in the initial-state unknowns ``c`` (0 without them)."""
        return float(c[0]) if (self.estimate_initial_state and c is not None) else 0.0

    def simulate(self, p_fit=None, c=None) -> np.ndarray:
        """Model output ``y_k`` (m) at every sample of the record."""
        p = self.full_params(self.p_start[self.fit_idx] if p_fit is None else p_fit)
        Z = np.asarray(self.simulator()(self.z0(c), self._u0, self._u1, p))
        z0 = self.z0(c)
        x = np.concatenate([[self._position(z0[:, None])[0]], self._position(Z)])
        self.evaluations += 1
        return x + self.offset(c)

    def residual_jacobian(self, p_fit, c=None) -> tuple[np.ndarray, np.ndarray]:
        """Residual ``y - x_meas`` over the cost window and its Jacobian.

        Returns
        -------
        r : numpy.ndarray, shape (n_win,)
            Residual in m.
        J : numpy.ndarray, shape (n_win, n_fit + n_ic)
            ``dr / d(p_fit, c)`` in m per SI unit of each unknown.
        """
        nz, nf, nc = self.nz, len(self.fit), len(self.ic_names)
        ns = nf + nc
        p = self.full_params(p_fit)
        z0 = self.z0(c)
        S0 = np.zeros((nz, ns))
        if nc:
            S0[0, nf] = -1.0  # x0 = y0 - offset
            if self._im.stop > self._im.start:
                S0[self._im.start, nf] = -1.0
            for j in range(self.nq):
                S0[2 + j, nf + 1 + j] = 1.0
        X0 = np.concatenate([z0, S0.ravel(order="F")])
        out = np.asarray(self._aug_fn()(X0, self._u0, self._u1, p))
        self.evaluations += 1
        x = np.concatenate([[self._position(z0[:, None])[0]], self._position(out[:nz])])
        if self._x_only:
            # Row 0 of S (dx/d theta) sits at rows nz + j*nz of the column-major vec(S).
            Sx = np.vstack([S0[0], out[nz::nz][:ns].T]) if ns else np.zeros((self.N + 1, 0))
        else:
            cols = [self._row @ out[nz + j * nz:nz + (j + 1) * nz] for j in range(ns)]
            Sx = np.vstack([self._row @ S0, np.array(cols).T]) if ns else \
                np.zeros((self.N + 1, 0))
        J = Sx.copy()
        if nc:
            J[:, nf] += 1.0  # y = x + offset
        r = x + self.offset(c) - self.y
        return r[self.k0:], J[self.k0:]

    def rms(self, p_fit=None, c=None) -> float:
        """Fitness (eq. 25): RMS of model minus measurement over the cost window (m)."""
        y = self.simulate(p_fit, c)
        return float(np.sqrt(np.mean((y[self.k0:] - self.y_win) ** 2)))

    def batch_cost(self, n_points: int, parallel: str = "thread"):
        """``cost(P) -> rms`` for ``P`` of shape ``(n_points, n_fit)``.

        The simulation over the record runs as one compiled C loop per point on threads
        (:class:`~studio.numerics.c_loop.CLoop`), then the RMS over the cost window is one
        mapped CasADi call; without a compiler (or ``parallel="serial"``) the whole horizon
        function is mapped over the points with ``Function.map`` (the same numbers).  With ``estimate_initial_state`` the
        optimal constant offset (the mean residual) is removed inside the mapped function; the
        hysteresis memory stays at rest.
        """
        nf = len(self.fit)
        pf = ca.MX.sym("p_fit", nf)
        p = ca.MX(ca.DM(self.p_start))
        parts = [pf[self.fit_idx.index(i)] if i in self.fit_idx else p[i]
                 for i in range(len(self.names))]
        pfull = ca.vertcat(*parts)
        z0 = ca.DM(self.z0(None))
        if self.estimate_initial_state:
            # Start from the first measured sample, so the offset does not need a transient.
            z0 = ca.DM(self.z0(np.zeros(1 + self.nq)))
        def rms_of(Z):
            """RMS of the model (states ``Z`` after every step) against the record."""
            if self._x_only:
                x = ca.horzcat(z0[0], Z[0, :])[self.k0:]
            else:
                row = ca.DM(self._row).T
                x = ca.horzcat(row @ z0, row @ Z)[self.k0:]
            e = x.T - ca.DM(self.y_win)
            if self.estimate_initial_state:
                e = e - ca.sum1(e) / e.numel()
            return ca.sqrt(ca.sumsqr(e) / e.numel())

        loop = self._loop_of(self._plain_step()) if parallel == "thread" else None
        if loop is None:
            Z = self.simulator()(z0, ca.DM(self._u0), ca.DM(self._u1), pfull)
            horizon = ca.Function("ident_horizon", [pf], [rms_of(Z)])
            mapped = (map_scenarios(horizon, n_points) if parallel == "thread"
                      else horizon.map(n_points))

            def cost(P):
                P = np.atleast_2d(np.asarray(P, dtype=float))
                out = np.asarray(mapped(P.T)).ravel()
                self.evaluations += P.shape[0]
                return out

            return cost
        # the same expression in three parts (the parameters, the record simulated by the C
        # loop with the points as columns on threads, the RMS), so the same numbers
        N, work = self.N, self._plain_step().n_instructions() * n_points
        z0_cols = np.tile(np.asarray(z0, float), (1, n_points))
        fit_rows = np.asarray(self.fit_idx, int)
        # the RMS of the position itself: the same subtractions, then the squares summed in
        # order (sum_of_squares, as CasADi's sumsqr) and the same division and square root,
        # without the interpreter's per-call cost (tens of ms for a long record)
        direct = self._x_only and not self.estimate_initial_state
        to_rms = None
        if not direct:
            Zs = ca.MX.sym("Z", self.nz, self.N)
            to_rms = ca.Function("ident_rms", [Zs], [rms_of(Zs)]).map(n_points)
        x0, k0, y_win = float(np.asarray(z0)[0, 0]), self.k0, self.y_win

        def cost(P):
            P = np.atleast_2d(np.asarray(P, dtype=float))
            if P.shape[0] != n_points:
                raise ValueError(f"batch cost of {n_points} points, got {P.shape[0]}")
            full = np.tile(self.p_start[:, None], (1, n_points))
            full[fit_rows, :] = P.T
            states = run_segmented(loop.make(n_points), N,
                                   segment_steps(N, work, work=C_LOOP_SEGMENT_WORK),
                                   [z0_cols, self._u0, self._u1, full], (1, 2), n_points)[0]
            self.evaluations += P.shape[0]
            if to_rms is not None:
                return np.asarray(to_rms(states)).ravel()
            x = np.concatenate([np.full((n_points, 1), x0),
                                states[0].reshape(n_points, N)], axis=1)[:, k0:]
            e = x - y_win[None, :]
            return np.sqrt(sum_of_squares(e) / e.shape[1])

        return cost


def predict(problem_or_plant, record, result: IdentResult, *, skip_s: float = 0.0,
            initial_state: dict | None = None, jit="auto") -> np.ndarray:
    """Model output (m) at every sample of ``record`` with the parameters of ``result``.

    Parameters
    ----------
    problem_or_plant : Problem or Plant
        Gives the model structure (``result.model``) and the sign choice.
    record : Record
        The record to simulate.
    result : IdentResult
        Parameter values (every parameter of the model).
    skip_s : float
        Only used to size the cost window (s).
    initial_state : dict, optional
        ``offset_m, q1 ...`` (e.g. ``result.initial_state``); None: at rest.
    """
    plant = make_plant(problem_or_plant, result.model if result.model != "none" else None, record)
    plant = with_params(plant, {k: v for k, v in result.params.items() if k in plant.param_names})
    est = bool(initial_state)
    oe = OutputError(plant, record, [], skip_s=skip_s, estimate_initial_state=est, jit=jit,
                     substeps=result.extra.get("substeps"))
    c = None
    if est:
        c = np.array([initial_state.get(n, 0.0) for n in oe.ic_names], dtype=float)
    return oe.simulate(np.zeros(0), c)


def fit_initial_state(oe: OutputError, max_nfev: int = 50):
    """Estimate only the initial state ``[offset_m, q...]`` of ``oe`` (parameters held).

    Used on a validation record: the parameters are frozen, only where the record starts
    (sensor offset, hysteresis memory) is fitted.

    Returns
    -------
    (c, rms) : numpy.ndarray, float
    """
    p = oe.p_start[oe.fit_idx]
    nq = oe.nq
    y0 = oe.simulate(p, np.zeros(1 + nq))
    c0 = np.zeros(1 + nq)
    c0[0] = float(np.mean(oe.y_win - y0[oe.k0:]))
    qs = q_scales(oe, p, c0)
    ys = max(float(np.sqrt(np.mean(oe.y_win ** 2))), 1e-30)
    scale = np.concatenate([[ys], qs])
    nf = len(oe.fit)

    def fun(th):
        r, J = oe.residual_jacobian(p, th * scale)
        return r / ys, J[:, nf:] * scale / ys

    cache = {}

    def f(th):
        cache["rj"] = fun(th)
        cache["th"] = th.copy()
        return finite_residual(cache["rj"][0])

    def jac(th):
        if "th" not in cache or not np.array_equal(cache["th"], th):
            f(th)
        return np.nan_to_num(cache["rj"][1])

    sol = scipy.optimize.least_squares(f, c0 / scale, jac=jac, method="trf", x_scale="jac",
                                       max_nfev=max_nfev)
    c = sol.x * scale
    return c, oe.rms(p, c)


def finite_residual(r):
    # A diverging trial step (an unstable parameter set) must look bad, not crash the solver.
    return np.where(np.isfinite(r), r, 1e6)


def q_scales(oe: OutputError, p_fit, c) -> np.ndarray:
    """Typical magnitude of each hysteresis state along a simulation (for scaling q0)."""
    if oe.nq == 0:
        return np.zeros(0)
    z0 = oe.z0(c)
    Z = np.asarray(oe.simulator()(z0, oe.u[None, :-1], oe.u[None, 1:], oe.full_params(p_fit)))
    qs = np.max(np.abs(Z[2:2 + oe.nq]), axis=1)
    return np.where(np.isfinite(qs) & (qs > 0), qs, 1.0)


def validate(plant: Plant, record, *, skip_s: float = 0.0, estimate_initial_state: bool = False,
             substeps: int | None = None, jit="auto"):
    """RMS (m) of ``plant`` on ``record`` with the parameters frozen.

    With ``estimate_initial_state`` only the initial state (offset, hysteresis memory) is fitted
    on the record, the parameters stay.  Returns ``(rms_m, c)`` (``c`` None without it).
    """
    oe = OutputError(plant, record, [], skip_s=skip_s,
                     estimate_initial_state=estimate_initial_state, substeps=substeps, jit=jit)
    if estimate_initial_state:
        c, rms = fit_initial_state(oe)
        return rms, c
    return oe.rms(np.zeros(0)), None
