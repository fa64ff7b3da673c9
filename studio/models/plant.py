"""The stage: ``M x'' + D x' + K x = T u - Fh`` (thesis eq. 4-5) with a hysteresis model.

State ``z = [x_m, v_m_per_s, q...]`` (position, velocity, hysteresis states).  The plant parameter
vector is ``[M_kg, D_Ns_per_m, K_N_per_m, T_N_per_V]``, followed by the hysteresis model's own
parameters; :class:`Plant` builds every named CasADi function that simulation, identification,
tuning and code generation use, so no other module re-derives these equations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from studio.models.hysteresis import Hysteresis

PLANT_PARAM_NAMES = ["M_kg", "D_Ns_per_m", "K_N_per_m", "T_N_per_V"]


@dataclass(frozen=True)
class LinearParams:
    """The linear part of the stage, SI units."""

    M_kg: float
    D_Ns_per_m: float
    K_N_per_m: float
    T_N_per_V: float

    @property
    def wn_rad_per_s(self) -> float:
        """Undamped natural frequency sqrt(K/M), rad/s."""
        return math.sqrt(self.K_N_per_m / self.M_kg)

    @property
    def damping_ratio(self) -> float:
        """D / (2 sqrt(K M)), dimensionless."""
        return self.D_Ns_per_m / (2.0 * math.sqrt(self.K_N_per_m * self.M_kg))

    @property
    def static_gain_m_per_V(self) -> float:
        """T / K, m/V."""
        return self.T_N_per_V / self.K_N_per_m

    @property
    def poles_rad_per_s(self) -> np.ndarray:
        """Roots of M s^2 + D s + K, rad/s (sorted, slow first)."""
        r = np.roots([self.M_kg, self.D_Ns_per_m, self.K_N_per_m])
        return r[np.argsort(-r.real)]

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in PLANT_PARAM_NAMES}

    def transfer_function(self):
        """``T / (M s^2 + D s + K)`` as a python-control TransferFunction (u in V -> x in m)."""
        import control

        return control.tf([self.T_N_per_V], [self.M_kg, self.D_Ns_per_m, self.K_N_per_m])

    def state_space(self):
        """State-space form with state ``[x, v]`` (python-control StateSpace)."""
        import control

        M, D, K, T = self.M_kg, self.D_Ns_per_m, self.K_N_per_m, self.T_N_per_V
        return control.ss([[0, 1], [-K / M, -D / M]], [[0], [T / M]], [[1, 0]], [[0]])


class Plant:
    """Stage dynamics with an optional hysteresis model.

    Parameters
    ----------
    linear : LinearParams
        Mass, damping, stiffness and voltage-to-force gain.
    hysteresis : Hysteresis or None
        Hysteretic force model (None: linear stage).
    sign_eps : float or None
        None for the exact sign in the hysteresis model; else the width (m/s, or V/s for a
        voltage-driven model) of the ``tanh`` smoothing used by gradient-based methods.
    """

    def __init__(self, linear: LinearParams, hysteresis: Hysteresis | None = None,
                 sign_eps: float | None = None):
        self.linear = linear
        self.hysteresis = hysteresis
        self.sign_eps = sign_eps
        self._cache = {}

    # -- parameters -----------------------------------------------------------------------
    @property
    def param_names(self) -> list[str]:
        h = self.hysteresis.param_names if self.hysteresis is not None else []
        return PLANT_PARAM_NAMES + list(h)

    def param_vector(self, overrides: dict | None = None) -> np.ndarray:
        values = dict(self.linear.as_dict())
        if self.hysteresis is not None:
            values.update(self.hysteresis.params)
        if overrides:
            unknown = set(overrides) - set(values)
            if unknown:
                raise KeyError(f"unknown plant parameter(s) {sorted(unknown)}; known: {list(values)}")
            values.update(overrides)
        return np.array([float(values[k]) for k in self.param_names])

    @property
    def n_state(self) -> int:
        return 2 + (self.hysteresis.n_state if self.hysteresis is not None else 0)

    @property
    def state_names(self) -> list[str]:
        nq = self.n_state - 2
        return ["x_m", "v_m_per_s"] + [f"q{j + 1}" for j in range(nq)]

    @property
    def voltage_driven(self) -> bool:
        return self.hysteresis is not None and self.hysteresis.driver == "u"

    # -- symbolic right-hand side -----------------------------------------------------------
    def _rhs(self, z, u, du, p, eps=None):
        M, D, K, T = p[0], p[1], p[2], p[3]
        x, v = z[0], z[1]
        fh = 0
        dq = []
        if self.hysteresis is not None:
            h = self.hysteresis
            ph = p[4:]
            q = z[2:]
            w_dot = du if h.driver == "u" else v
            from studio.models.hysteresis import sign

            s = sign(w_dot, eps)
            fh = h.force(q, s, ph, p[:4])
            dq = [h.slope(q, s, ph) * w_dot]
        a = (T * u - fh - D * v - K * x) / M
        return ca.vertcat(v, a, *dq), fh

    def fast_pole_rad_per_s(self) -> float:
        """Magnitude of the fastest linear pole, rad/s (what an explicit integrator must respect)."""
        return float(np.max(np.abs(self.linear.poles_rad_per_s)))

    def substeps_for(self, Ts_s: float, h_lambda_max: float = 0.25) -> int:
        """Number of RK4 sub-steps per control period so that ``h |lambda_fast| <= h_lambda_max``.

        RK4's stability limit on the negative real axis is ``h |lambda| ~ 2.78``; 0.25 keeps the
        fast mode's local error around (0.25)^5/120 ~ 1e-5 relative, far below a nanometre over
        the thesis benchmark (checked against Radau in the tests).
        """
        return max(1, int(math.ceil(Ts_s * self.fast_pole_rad_per_s() / h_lambda_max)))

    def functions(self, Ts_s: float, substeps: int | None = None) -> dict:
        """Named CasADi functions of the plant.

        Returns
        -------
        dict with
            ``rhs(z, u, du, p) -> (z_dot, fh_N)``: continuous dynamics; ``u`` in V, ``du`` its
            rate in V/s (used by voltage-driven hysteresis only);
            ``step(z, u0, u1, p) -> z_next``: one period ``Ts_s`` with the voltage going linearly
            from ``u0`` to ``u1`` (``u0 = u1`` is a zero-order hold), RK4 with ``substeps``;
            ``jump(z, du, p) -> z_next``: the effect of an instantaneous voltage jump ``du``
            (identity unless the hysteresis is voltage-driven: then exact in the voltage domain);
            ``force(z, p) -> fh_N``.
        """
        n_sub = substeps or self.substeps_for(Ts_s)
        key = (Ts_s, n_sub)
        if key in self._cache:
            return self._cache[key]
        nz, npar = self.n_state, len(self.param_names)
        z = ca.SX.sym("z", nz)
        u = ca.SX.sym("u")
        du = ca.SX.sym("du")
        u0 = ca.SX.sym("u0")
        u1 = ca.SX.sym("u1")
        p = ca.SX.sym("p", npar)
        eps = self.sign_eps
        zdot, fh = self._rhs(z, u, du, p, eps)
        rhs = ca.Function("plant_rhs", [z, u, du, p], [zdot, fh], ["z", "u", "du", "p"],
                          ["z_dot", "fh_N"])
        h = Ts_s / n_sub
        slope_u = (u1 - u0) / Ts_s
        zk = z
        for j in range(n_sub):
            t0 = j * h
            ua = u0 + slope_u * t0
            um = u0 + slope_u * (t0 + h / 2)
            ub = u0 + slope_u * (t0 + h)
            k1 = rhs(zk, ua, slope_u, p)[0]
            k2 = rhs(zk + h / 2 * k1, um, slope_u, p)[0]
            k3 = rhs(zk + h / 2 * k2, um, slope_u, p)[0]
            k4 = rhs(zk + h * k3, ub, slope_u, p)[0]
            zk = zk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        step = ca.Function("plant_step", [z, u0, u1, p], [zk], ["z", "u0", "u1", "p"], ["z_next"])
        if self.voltage_driven:
            hq = self.hysteresis
            qn = hq.advance(z[2:], du, p[4:], eps)
            zj = ca.vertcat(z[0], z[1], qn)
        else:
            zj = z
        jump = ca.Function("plant_jump", [z, du, p], [zj], ["z", "du", "p"], ["z_next"])
        force = ca.Function("plant_force", [z, p], [self._rhs(z, 0, 0, p, eps)[1] if self.hysteresis
                                                   is not None and not self.voltage_driven
                                                   else self._force_expr(z, p)],
                            ["z", "p"], ["fh_N"])
        out = {"rhs": rhs, "step": step, "jump": jump, "force": force, "substeps": n_sub}
        self._cache[key] = out
        return out

    def _force_expr(self, z, p):
        if self.hysteresis is None:
            return ca.SX(0)
        # The direction at rest is undefined; report the force with s = +1 for the output map.
        return self.hysteresis.force(z[2:], 1.0, p[4:], p[:4])
