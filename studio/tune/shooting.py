"""Single shooting of a held voltage sequence through the stage, with exact derivatives.

The stage is driven open loop by a voltage held over each period (zero-order hold), applied
``d`` periods after it is commanded (the loop delay) and zero before; it starts at rest.  One
period is the plant's own pair of steps, as in a closed loop (:mod:`studio.simulate`): the
``jump`` of the voltage change, then the ``step`` with the voltage held.  The state of a period
is ``w = [z, u_last]`` (the plant state and the voltage applied over the previous period, which
the jump of a voltage-driven hysteresis needs).

:class:`Shooting` evaluates, for a sequence of commanded voltages ``v`` (V) and every scenario:

- the position at the sample instants ``x(t_k)``, ``k = 0 .. N-1`` (``x(t_0)`` at rest), and
  the mean squared tracking error ``ms_s = mean_k (x_k - r_k)^2`` (m^2);
- its exact gradient with respect to ``v`` (an adjoint sweep backwards over the linearised
  periods, ``N`` small matrix products);
- the exact Jacobian ``dx_k / dv_j`` (forward sensitivities of all ``v`` at once, ``N^2``
  memory: for a Gauss-Newton Hessian on horizons of a few thousand samples).

The period and its linearisation ``(df/dw, df/du, dx/dw)`` are CasADi functions compiled by
:func:`studio.numerics.compile.compile_function` and accumulated over the horizon by
:mod:`studio.numerics.horizon`; the derivatives are those of the same expression graph.

Only the commands ``v_0 .. v_{N-d-2}`` reach a sample of the horizon (a command applied at
``t_{N-1}`` acts after the last sample), so they are the free variables; the commands after them
are held at the last free one.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.numerics.compile import compile_function
from studio.numerics.horizon import horizon, map_scenarios, run_segmented, segment_steps

__all__ = ["Shooting", "period_function"]


def period_function(plant, Ts_s: float, substeps: int | None = None,
                    integrator: str = "exp") -> ca.Function:
    """``ff_period(w, u_V, p) -> (w_next, x_m)``: one held period of the stage.

    Parameters
    ----------
    plant : studio.models.plant.Plant
    Ts_s : float
        Period, s.
    substeps : int, optional
        Integrator sub-steps per period (default :meth:`Plant.substeps_for`).
    integrator : {"exp", "rk4"}

    Returns
    -------
    casadi.Function
        ``w = [z, u_last_V]``; ``x_m`` is the position the stage shows at the start of the
        period (:meth:`Plant.position` of ``z``).
    """
    f = plant.functions(Ts_s, substeps, integrator)
    nz = plant.n_state
    w = ca.SX.sym("w", nz + 1)
    u = ca.SX.sym("u_V")
    p = ca.SX.sym("p", len(plant.param_names))
    z, u_last = w[:nz], w[nz]
    zj = f["jump"](z, u - u_last, p)
    z_next = f["step"](zj, u, u, p)
    return ca.Function("ff_period", [w, u, p], [ca.vertcat(z_next, u), plant.position(z)],
                       ["w", "u_V", "p"], ["w_next", "x_m"])


def _linearisation(period: ca.Function) -> ca.Function:
    """``ff_period_lin(w, u_V, p) -> (A, B, C)``: ``df/dw``, ``df/du`` and ``dx/dw``."""
    w, u, p = period.sx_in()
    wn, x = period.call([w, u, p])
    return ca.Function("ff_period_lin", [w, u, p],
                       [ca.jacobian(wn, w), ca.jacobian(wn, u), ca.jacobian(x, w)],
                       ["w", "u_V", "p"], ["A", "B", "C"])


class Shooting:
    """The held-voltage response of the stage over a horizon, for several scenarios.

    Parameters
    ----------
    plant : studio.models.plant.Plant
        The model (its hysteresis and creep included).
    Ts_s : float
        Period, s.
    r_m : array_like, shape (N,)
        The reference at the sample instants, m.
    p_plant : numpy.ndarray, shape (n_par, S)
        Plant parameters per scenario (:meth:`Plant.param_vector`).
    delay_samples : int
        Periods between a command and its application.
    substeps : int, optional
        Integrator sub-steps per period (default :meth:`Plant.substeps_for`).
    integrator : {"exp", "rk4"}
    jit : {"auto", True, False}
        Compile the period and its linearisation (see
        :func:`studio.numerics.compile.compile_function`).
    """

    def __init__(self, plant, Ts_s: float, r_m, p_plant: np.ndarray, delay_samples: int,
                 substeps: int | None = None, integrator: str = "exp", jit="auto"):
        self.plant = plant
        self.Ts_s = float(Ts_s)
        self.r_m = np.asarray(r_m, float).ravel()
        pp = np.asarray(p_plant, float)
        self.p_plant = pp[:, None] if pp.ndim == 1 else pp
        self.delay_samples = int(delay_samples)
        if self.delay_samples < 0:
            raise ValueError("delay_samples must be >= 0")
        self.N = len(self.r_m)
        if self.N < self.delay_samples + 2:
            raise ValueError(f"a horizon of {self.N} samples is too short for a delay of "
                             f"{self.delay_samples}")
        self.S = self.p_plant.shape[1]
        self.substeps = substeps or plant.substeps_for(Ts_s, integrator)
        raw = period_function(plant, Ts_s, self.substeps, integrator)
        self.nw = raw.size1_in(0)
        self._work = raw.n_instructions()
        self._period = compile_function(raw, jit)
        self._lin = compile_function(_linearisation(raw), jit)
        self._fwd = {}
        self._cache_key = None
        self._cache = None

    @property
    def n_free(self) -> int:
        """Commands that reach a sample of the horizon: ``N - d - 1``."""
        return self.N - self.delay_samples - 1

    def commanded(self, v_V) -> np.ndarray:
        """The whole command sequence (N,) of the free commands ``v_V`` (the rest held)."""
        v = np.asarray(v_V, float).ravel()
        return np.concatenate([v, np.full(self.N - len(v), v[-1])])

    def applied(self, v_V) -> np.ndarray:
        """The voltage applied over each period (N,): 0 for the first ``d``, then the commands."""
        v = np.asarray(v_V, float).ravel()
        d = self.delay_samples
        return np.concatenate([np.zeros(d), v, np.full(self.N - d - len(v), v[-1])])

    # -- the forward pass ------------------------------------------------------------------
    def _make(self, L):
        if L not in self._fwd:
            self._fwd[L] = map_scenarios(horizon(self._period, L, per_step=(1,), name="ff_hor"),
                                         self.S)
        return self._fwd[L]

    def _forward(self, v_V):
        """``(u (N,), W (S, N, nw) the state at t_k, x (S, N))``, cached for the last ``v``."""
        v = np.ascontiguousarray(np.asarray(v_V, float).ravel())
        key = v.tobytes()
        if key == self._cache_key:
            return self._cache
        u = self.applied(v)
        S, N, nw = self.S, self.N, self.nw
        seg = segment_steps(N, self._work * S)
        w_next, x = run_segmented(self._make, N, seg,
                                  [np.zeros((nw, S)), np.tile(u, S)[None, :], self.p_plant],
                                  per_step=(1,), n_cols=S)
        w_next = np.asarray(w_next).reshape(nw, S, N).transpose(1, 2, 0)
        W = np.concatenate([np.zeros((S, 1, nw)), w_next[:, :-1]], axis=1)
        x = np.asarray(x).reshape(S, N)
        self._cache_key, self._cache = key, (u, W, x)
        return self._cache

    def positions(self, v_V) -> np.ndarray:
        """``x(t_k)`` (m), shape (S, N)."""
        return self._forward(v_V)[2].copy()

    def errors(self, v_V) -> np.ndarray:
        """``x(t_k) - r(t_k)`` (m), shape (S, N)."""
        return self._forward(v_V)[2] - self.r_m[None, :]

    def mean_squares(self, v_V) -> np.ndarray:
        """Mean squared tracking error per scenario (m^2), shape (S,)."""
        e = self.errors(v_V)
        return np.mean(e * e, axis=1)

    def rms_m(self, v_V) -> np.ndarray:
        """RMS tracking error per scenario (m), shape (S,)."""
        return np.sqrt(self.mean_squares(v_V))

    # -- derivatives -----------------------------------------------------------------------
    def _linearised(self, v_V):
        """``A (S, N, nw, nw)``, ``B (S, N, nw)``, ``C (S, N, nw)`` along the trajectory."""
        u, W, _ = self._forward(v_V)
        S, N, nw = self.S, self.N, self.nw
        M = S * N
        if (M, "lin") not in self._fwd:
            self._fwd[M, "lin"] = map_scenarios(self._lin, M)
        fn = self._fwd[M, "lin"]
        A, B, C = fn(W.reshape(M, nw).T, np.tile(u, S)[None, :],
                     np.repeat(self.p_plant, N, axis=1))
        A = np.asarray(A).reshape(nw, M, nw).transpose(1, 0, 2).reshape(S, N, nw, nw)
        B = np.asarray(B).reshape(nw, M).T.reshape(S, N, nw)
        C = np.asarray(C).reshape(M, nw).reshape(S, N, nw)
        return A, B, C

    def gradients(self, v_V) -> tuple[np.ndarray, np.ndarray]:
        """Mean squares (m^2, shape (S,)) and their gradients with respect to the free commands
        (m^2/V, shape (S, n_free)), by an adjoint sweep."""
        e = self.errors(v_V)
        A, B, C = self._linearised(v_V)
        S, N, nw, d = self.S, self.N, self.nw, self.delay_samples
        lam = np.zeros((S, nw))  # d(sum_j>k e_j^2) / d w_{k+1}
        g_u = np.zeros((S, N))
        for k in range(N - 1, -1, -1):
            g_u[:, k] = np.einsum("si,si->s", B[:, k], lam)
            lam = np.einsum("sji,sj->si", A[:, k], lam) + 2.0 * e[:, k, None] * C[:, k]
        grad = g_u[:, d:d + self.n_free].copy()
        grad[:, -1] += g_u[:, d + self.n_free:].sum(axis=1)  # the held tail follows the last
        return np.mean(e * e, axis=1), grad / N

    def jacobians(self, v_V) -> tuple[np.ndarray, np.ndarray]:
        """Errors ``x_k - r_k`` (m, shape (S, N)) and ``dx_k / dv_j`` (m/V, shape
        (S, N, n_free)), by forward sensitivities of every free command at once."""
        e = self.errors(v_V)
        A, B, C = self._linearised(v_V)
        S, N, nw, d, n = self.S, self.N, self.nw, self.delay_samples, self.n_free
        J = np.zeros((S, N, n))
        sens = np.zeros((S, nw, n))  # dw_k / dv
        for k in range(N):
            m = min(max(k - d, 0), n)  # only the commands applied before t_k have acted
            if m:
                J[:, k, :m] = np.matmul(C[:, k, None, :], sens[:, :, :m])[:, 0]
                sens[:, :, :m] = np.matmul(A[:, k], sens[:, :, :m])
            if k - d >= 0 and k - d < n:
                sens[:, :, k - d] = B[:, k]
        return e, J
