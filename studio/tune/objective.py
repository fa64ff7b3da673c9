"""Tuning objectives: closed-loop RMS tracking error over a scenario set, as CasADi functions.

The objective of a controller parameter vector is the RMS of ``r - x`` (reference against the
*true* position) of the sampled-data closed loop with the problem's full I/O chain, for every
scenario of the parameter-variation set.  It is built once as a CasADi function of the tuned
parameters (in the optimiser's scale), so gradient-based tuning gets exact derivatives through the
whole simulation and PSO evaluates all its particles in one mapped call.

The quantisers are replaced by their additive-noise model while optimising (``quantize="dither"``,
see :mod:`studio.simulate`), because rounding has zero derivative; every reported number comes
from :func:`evaluate`, which uses the exact quantisers.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from studio.errors import DesignError
from studio.numerics.c_loop import C_LOOP_SEGMENT_WORK, CLoop
from studio.numerics.compile import CompileError, compile_function
from studio.numerics.horizon import horizon as loop_horizon
from studio.numerics.horizon import map_scenarios, run_segmented, segment_steps
from studio.numerics.sensitivity import sensitivity_step
from studio.simulate import (ClosedLoop, IOChain, noise_sequences, reference_for_controller,
                             with_table)


def _c_loop(step: ca.Function, jit) -> CLoop | None:
    """``step``'s compiled C loop, or None (``jit`` False, or no compiler / it failed with
    ``jit="auto"``: the interpreter then gives the same numbers)."""
    if jit is False:
        return None
    try:
        return CLoop(step)
    except CompileError:
        if jit is True:
            raise
        return None


ZERO_FLOOR = 1e-9
#: band above the floor (in log10 units) that still means zero: a gradient step that nudges an
#: integral gain a hair off the floor (a gain of 1e-9 of its range) would leave a closed-loop
#: pole within 1e-12 of z = 1, an integrator that does nothing yet fails every stability test
FLOOR_BAND = 0.01


@dataclass(frozen=True)
class Scaling:
    """Map between the optimiser's variables and controller parameters.

    A parameter with a positive lower bound is optimised as ``log10`` of its value (gains and time
    constants span decades); one whose range lies below zero (a gain whose sign the design
    chose, such as a damping filter's in positive feedback) as ``log10`` of its magnitude; one
    whose range includes 0 and negatives, linearly.
    """

    names: tuple
    lower: np.ndarray
    upper: np.ndarray
    log: np.ndarray
    #: parameters whose true lower bound is 0: at the floor of their log range they are exactly 0
    #: (an integral gain at the floor is switched off, not left as a pole a hair inside z = 1)
    zero_at_floor: np.ndarray | None = None
    #: parameters optimised as ``log10(-value)`` (their whole range is negative)
    negative: np.ndarray | None = None

    @classmethod
    def from_bounds(cls, bounds: dict) -> "Scaling":
        names = tuple(bounds)
        lo = np.array([bounds[n][0] for n in names], float)
        hi = np.array([bounds[n][1] for n in names], float)
        if np.any(lo >= hi):
            bad = [n for n, a, b in zip(names, lo, hi) if a >= b]
            raise DesignError(f"tunable bounds reversed for {bad}")
        # a gain bounded below by 0 with a range over decades (an integral gain in [0, 1e10])
        # is still optimised in log10: a linear step over such a range jumps to the top at once.
        # Its lower bound becomes ZERO_FLOOR of the upper one (an integral gain of 1e-9 of the
        # largest allowed acts like none over any realistic horizon).
        zero_low = (lo == 0) & (hi > 0)
        lo = np.where(zero_low, hi * ZERO_FLOOR, lo)
        log = lo > 0
        return cls(names, lo, hi, log, zero_low, hi < 0)

    def negative_mask(self) -> np.ndarray:
        """Which parameters are optimised as ``log10(-value)`` (bool per name)."""
        return np.zeros(len(self.names), bool) if self.negative is None else self.negative

    def _magnitude_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``log10`` bounds of the magnitude of every log-scaled parameter (1 elsewhere)."""
        neg = self.negative_mask()
        a = np.where(neg, -self.upper, np.where(self.log, self.lower, 1.0))
        b = np.where(neg, -self.lower, np.where(self.log, self.upper, 1.0))
        return np.log10(a), np.log10(b)

    @property
    def z_lower(self) -> np.ndarray:
        lg = self.log | self.negative_mask()
        return np.where(lg, self._magnitude_bounds()[0], self.lower)

    @property
    def z_upper(self) -> np.ndarray:
        lg = self.log | self.negative_mask()
        return np.where(lg, self._magnitude_bounds()[1], self.upper)

    def _floor(self):
        return np.zeros(len(self.names), bool) if self.zero_at_floor is None else self.zero_at_floor

    def to_params(self, z) -> dict:
        z = np.asarray(z, float)
        v = np.where(self.log, 10.0 ** z, np.where(self.negative_mask(), -(10.0 ** z), z))
        v = np.where(self._floor() & (z <= self.z_lower + FLOOR_BAND), 0.0, v)
        return {n: float(x) for n, x in zip(self.names, v)}

    def to_z(self, params: dict) -> np.ndarray:
        v = np.array([params[n] for n in self.names], float)
        v = np.clip(v, self.lower, self.upper)
        neg = self.negative_mask()
        return np.where(self.log, np.log10(np.where(self.log, v, 1.0)),
                        np.where(neg, np.log10(np.where(neg, -v, 1.0)), v))

    def symbolic(self, z: ca.MX):
        """Parameter values as CasADi expressions of ``z``."""
        floor, neg = self._floor(), self.negative_mask()
        zl = self.z_lower

        def one(i):
            if floor[i]:
                return ca.if_else(z[i] <= zl[i] + FLOOR_BAND, 0.0, 10 ** z[i])
            if self.log[i]:
                return 10 ** z[i]
            return -(10 ** z[i]) if neg[i] else z[i]

        return [one(i) for i in range(len(self.names))]


class TuningObjective:
    """RMS tracking error per scenario as a function of the tuned parameters.

    Parameters
    ----------
    problem : studio.problem.Problem
    controller : studio.controllers.base.Controller
        The controller (its current parameters are the values of untuned entries).
    scaling : Scaling
        Which parameters are tuned, their bounds and scale.
    scenarios : list of dict
        Plant-parameter overrides (scenario 0 nominal).
    horizon_s : float
        Simulated time for the objective, s (a periodic reference needs only a few periods).
    quantize : {"dither", "exact"}
    jit : bool
        Compile the objective to machine code.
    seed : int, optional
        Sensor-noise seed (default: the problem's).
    table_V : numpy.ndarray, optional
        For a controller with a voltage table as its set-point path (``n_reference = 2``,
        :func:`studio.controllers.registry.with_table_feedforward`): the table over the
        problem's whole horizon, ``(N,)`` in V, played by every scenario; the objective's
        (shorter) horizon plays its first samples.
    """

    def __init__(self, problem, controller, scaling: Scaling, scenarios: list[dict],
                 horizon_s: float | None = None, quantize: str = "dither", jit: bool = True,
                 seed: int | None = None, table_V: np.ndarray | None = None):
        self.problem = problem
        self.controller = controller
        self.scaling = scaling
        self.scenarios = scenarios
        self.horizon_s = min(problem.reference.duration_s, horizon_s or problem.reference.duration_s)
        self.quantize = quantize
        self.jit = jit
        self.seed = problem.seed if seed is None else seed
        self.table_V = None if table_V is None else np.asarray(table_V, float)
        self.evaluations = 0
        self._data = None  # built on first use (compiling takes seconds)

    def _setup(self):
        p = self.problem
        io = IOChain.from_problem(p)
        # a design objective: the loop runs on the design model (the scenarios are the design
        # view's, Problem.design_view), never on [truth]
        plant = p.plant()
        self.loop = ClosedLoop(plant, self.controller, io, p.Ts_s,
                               substeps=p.simulation.substeps or None, quantize=self.quantize,
                               integrator=p.simulation.integrator)
        n = int(round(self.horizon_s / p.Ts_s)) + 1
        t = np.arange(n) * p.Ts_s
        r = p.reference_m(t)
        rc = reference_for_controller(p, self.controller, t)
        if self.table_V is not None or self.controller.n_reference != 1:
            if self.table_V is None or self.table_V.ndim != 1 or self.table_V.size < n:
                raise DesignError(f"tuning {self.controller.name}: its voltage table must be "
                                  f"one row of at least {n} samples (the objective's horizon)")
            rc = with_table(self.controller, rc, self.table_V[:n], 1)  # (2, n)
        noise, dither = noise_sequences(n, io, self.seed)
        S = len(self.scenarios)
        pp = np.stack([plant.param_vector(s) for s in self.scenarios], axis=1)
        step = self.loop.step_function()
        jit = "auto" if self.jit else False
        # compiled: each horizon one C loop (studio.numerics.c_loop), else the interpreter
        self._c_loops = {"plain": _c_loop(step, jit)}
        self._step_c = step if self._c_loops["plain"] else compile_function(step, jit)
        self._step_work = step.n_instructions()
        z = ca.MX.sym("z", len(self.scaling.names))
        pvec = self.controller.param_vector()
        entries = [ca.MX(float(v)) for v in pvec]
        for name, expr in zip(self.scaling.names, self.scaling.symbolic(z)):
            entries[self.controller.param_names.index(name)] = expr
        # the cost is evaluated in three parts (parameters, the segmented horizon, the RMS), so
        # that Ctrl-C is seen between segments; each part is the expression one function of z
        # had, so the numbers are those of that function
        self._pc = ca.Function("tuning_pc", [z], [ca.vertcat(*entries)], ["z"], ["p_ctrl"])
        X = ca.MX.sym("x", 1, S * n)
        E = ca.reshape(ca.repmat(ca.DM(r[None, :]), 1, S) - X, n, S)
        self._rms = ca.Function("tuning_rms", [X], [ca.sqrt(ca.sum1(E ** 2) / n).T], ["x_m"],
                                ["rms_m"])
        w0 = self.loop.initial_state()
        self._horizons = {}
        # forward sensitivities of the loop w.r.t. the tuned controller parameters, propagated
        # step by step in one compiled function: exact derivatives at (1 + n_params) times the
        # cost of a simulation, instead of CasADi's generic derivative of the mapped horizon,
        # which falls back to its virtual machine for the compiled step
        idx = [self.controller.param_names.index(nm) for nm in self.scaling.names]
        npc = len(idx)
        nw = self.loop.n_state
        sens = sensitivity_step(step, step.index_in("p_ctrl"), idx, mode="forward",
                                output=(1, 0), name="loop_sens_c")
        self._c_loops["sens"] = _c_loop(sens, jit)
        self._sens_c = sens if self._c_loops["sens"] else compile_function(sens, jit)
        self._sens_work = sens.n_instructions()
        self._n, self._S, self._npc, self._nw = n, S, npc, nw
        self._data = (w0, rc, noise, dither, pp, r)

    def _horizon(self, kind: str, steps: int, cols: int) -> ca.Function:
        """The loop (``kind="plain"``) or its sensitivities (``"sens"``) over ``steps`` steps,
        mapped over ``cols`` scenario columns (built once)."""
        key = (kind, steps, cols)
        if key not in self._horizons:
            step, name = (self._step_c, "loop") if kind == "plain" else (self._sens_c, "loop_sens")
            self._horizons[key] = map_scenarios(loop_horizon(step, steps, name=name), cols)
        return self._horizons[key]

    def _simulate(self, kind: str, a0: np.ndarray, pcs: np.ndarray) -> np.ndarray:
        """The loop's outputs for ``C`` columns: ``a0`` the initial state and ``pcs`` the
        controller parameters per column (``(nw, C)``, ``(npc, C)``); columns ``j S`` to
        ``j S + S - 1`` run the scenarios.  Evaluated in segments (a stop is seen within about
        a second); returns the ``(rows, C n)`` outputs."""
        w0, rc, noise, dither, pp, r = self._data
        n, S = self._n, self._S
        C = pcs.shape[1]
        reps = C // S
        rcs = np.tile(rc[None, :], (1, C)) if rc.ndim == 1 else np.tile(rc, (1, C))
        args = [a0, rcs, np.tile(noise[None, :], (1, C)),
                np.tile(dither, (1, C)), np.tile(pp, (1, reps)), pcs]
        work = (self._step_work if kind == "plain" else self._sens_work) * C
        c_loop = self._c_loops[kind]
        if c_loop is not None:  # the loop states in between are never needed here
            _, out = run_segmented(c_loop.make(C, states="last"), n,
                                   segment_steps(n, work, work=C_LOOP_SEGMENT_WORK),
                                   args, (1, 2, 3), C, last_state=True)
        else:
            _, out = run_segmented(lambda L: self._horizon(kind, L, C), n,
                                   segment_steps(n, work), args, (1, 2, 3), C)
        return out

    def _costs(self, Z: np.ndarray) -> np.ndarray:
        """RMS per (scenario, point) for the points ``Z`` (``(n_z, P)``): ``(S, P)``."""
        P, S = Z.shape[1], self._S
        pcs = np.asarray(self._pc.map(P)(Z) if P > 1 else self._pc(Z[:, 0]))
        w0 = self._data[0]
        out = self._simulate("plain", np.tile(w0[:, None], (1, P * S)), np.repeat(pcs, S, axis=1))
        rms = self._rms if P == 1 else self._rms.map(P)
        return np.asarray(rms(out[0:1, :]))

    def _pc_and_dpc(self, z):
        """Controller parameter vector at ``z`` and d(tuned parameters)/dz (a diagonal)."""
        pvec = self.controller.param_vector().astype(float)
        vals = self.scaling.to_params(z)
        scale = np.empty(len(z))
        for i, name in enumerate(self.scaling.names):
            pvec[self.controller.param_names.index(name)] = vals[name]
            # at a zero floor the value is 0 but the derivative is the one just above it, so a
            # gradient step can leave the floor
            scale[i] = 10.0 ** z[i] * np.log(10.0) if self.scaling.log[i] else 1.0
        # a negative range: value = -10**z
        neg = self.scaling.negative_mask()
        scale = np.where(neg, -(10.0 ** np.asarray(z, float)) * np.log(10.0), scale)
        return pvec, np.diag(scale)

    def value_and_jacobian(self, z):
        """RMS error per scenario (m) and its Jacobian w.r.t. the optimiser variables."""
        if self._data is None:
            self._setup()
        self.evaluations += 1
        z = np.asarray(z, float)
        w0, rc, noise, dither, pp, r = self._data
        n, S, npc, nw = self._n, self._S, self._npc, self._nw
        pc, dpc = self._pc_and_dpc(z)
        a0 = np.concatenate([w0, np.zeros(nw * npc)])
        out = self._simulate("sens", np.tile(a0[:, None], (1, S)), np.tile(pc[:, None], (1, S)))
        out = np.array(out).reshape(1 + npc, S, n)
        x = out[0]
        Sx = out[1:].transpose(1, 2, 0)  # (S, n, npc)
        e = r[None, :] - x
        # a diverging trial design overflows here; the tuner turns non-finite costs into a penalty
        with np.errstate(over="ignore", invalid="ignore"):
            J = np.sqrt(np.mean(e ** 2, axis=1))
            dJ_dp = -np.einsum("sn,snp->sp", e, Sx) / n / np.maximum(J[:, None], 1e-300)
        return J, dJ_dp @ dpc

    def value(self, z) -> np.ndarray:
        """RMS error per scenario, m."""
        if self._data is None:
            self._setup()
        self.evaluations += 1
        return self._costs(np.asarray(z, float)[:, None]).ravel()

    def batch(self, Z: np.ndarray) -> np.ndarray:
        """RMS per (particle, scenario) for a batch ``Z`` of shape (n_points, n_z), one mapped call."""
        if self._data is None:
            self._setup()
        n = Z.shape[0]
        self.evaluations += n
        out = self._costs(np.asarray(Z, float).T)
        return out.T.reshape(n, -1)


def aggregate(J: np.ndarray, objective: str) -> float:
    """Worst-case (max) or mean over scenarios."""
    return float(np.max(J) if objective == "worst" else np.mean(J))


def is_finite(x) -> bool:
    return bool(np.all(np.isfinite(x)))


__all__ = ["Scaling", "TuningObjective", "aggregate", "is_finite"]
