"""Rate-independent hysteresis models as CasADi expressions.

Every model here has the same shape: a state ``q`` driven by the rate of a driving variable ``w``
(the displacement ``x`` for Dahl and the displacement-driven Bouc-Wen, the voltage ``u`` for the
voltage-driven Bouc-Wen of the thesis' eq. 8):

    dq/dt = slope(q, s) * dw/dt,        Fh = force(q, s),        s = sgn(dw/dt).

Because ``dq/dt`` carries the factor ``dw/dt``, the right-hand side is continuous in the state even
with the exact sign (``sgn(v) v = |v|``), so simulation can use the exact sign; at ``dw/dt = 0``
the hysteresis state does not move.  Gradient-based identification and tuning may use a smoothed
sign ``tanh(w'/eps)`` instead, with ``eps`` an explicit option (see :func:`sign`).

Between reversals the state is a function of the travelled ``w`` alone, so a ``w``-domain step
(:meth:`Hysteresis.advance`) is exact up to the integrator's order in ``dw``; for the linear Dahl
models it is the 4th-order Taylor expansion of ``expm(A(s) dw)``, exact to rounding for the
sub-nanometre ``dw`` of one sampling sub-step.

Parameter names carry their SI units.  Forces are in N, displacements in m, voltages in V.
"""

from __future__ import annotations

import abc
import math

import casadi as ca
import numpy as np


def sign(v, eps: float | None = None):
    """Direction of motion: exact ``sgn(v)`` if ``eps`` is None, else ``tanh(v / eps)``.

    Parameters
    ----------
    v : casadi.SX or float
        Rate of the driving variable (m/s or V/s).
    eps : float or None
        Smoothing width in the unit of ``v``; None for the exact (discontinuous) sign.
    """
    if eps is None:
        return ca.sign(v)
    return ca.tanh(v / eps)


def _signed_pow(z, n):
    """``|z|^n sgn(z)``, defined at 0 for any ``n > 0``."""
    return ca.sign(z) * ca.fabs(z) ** n


class Hysteresis(abc.ABC):
    """A rate-independent hysteresis model (abstract).

    Attributes
    ----------
    name : str
        Key used in problem files (``[hysteresis] model = ...``).
    driver : {"x", "u"}
        The driving variable: displacement (m) or voltage (V).
    """

    name = "hysteresis"
    driver = "x"

    def __init__(self, params: dict):
        missing = [k for k in self.param_names if k not in params]
        if missing:
            raise KeyError(f"missing hysteresis parameter(s) {missing} for model '{self.name}'")
        self.params = {k: float(params[k]) for k in self.param_names}

    @property
    @abc.abstractmethod
    def param_names(self) -> list[str]:
        """Parameter names (with units), in the order of the vector ``p``."""

    @property
    @abc.abstractmethod
    def n_state(self) -> int:
        """Number of hysteresis states."""

    @abc.abstractmethod
    def slope(self, q, s, p):
        """``dq/dw`` as a column expression, given direction ``s`` and parameter vector ``p``."""

    @abc.abstractmethod
    def force(self, q, s, p, plant_p=None):
        """Hysteretic force ``Fh`` in N (``plant_p``: plant parameter vector, for models that scale
        by the stiffness)."""

    def param_vector(self) -> np.ndarray:
        return np.array([self.params[k] for k in self.param_names])

    def rate(self, q, w_dot, p, eps=None):
        """Time derivative ``dq/dt = slope(q, s) * w_dot``."""
        return self.slope(q, sign(w_dot, eps), p) * w_dot

    def advance(self, q, dw, p, eps_w=None):
        """State after the driving variable moves by ``dw`` (one RK4 step in the ``w`` domain).

        ``s`` is the direction of ``dw``; exact for the linear Dahl models to 4th order in ``dw``.
        """
        s = sign(dw, eps_w)
        k1 = self.slope(q, s, p)
        k2 = self.slope(q + 0.5 * dw * k1, s, p)
        k3 = self.slope(q + 0.5 * dw * k2, s, p)
        k4 = self.slope(q + dw * k3, s, p)
        return q + dw / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def functions(self, eps=None) -> dict:
        """Named CasADi functions ``rate(q, w_dot, p) -> q_dot`` and ``force(q, w_dot, p) -> F_N``."""
        q = ca.SX.sym("q", self.n_state)
        w_dot = ca.SX.sym("w_dot")
        p = ca.SX.sym("p", len(self.param_names))
        s = sign(w_dot, eps)
        return {
            "rate": ca.Function(f"{self.name}_rate".replace("-", "_"), [q, w_dot, p],
                                [self.rate(q, w_dot, p, eps)], ["q", "w_dot", "p"], ["q_dot"]),
            "slope": ca.Function(f"{self.name}_slope".replace("-", "_"), [q, w_dot, p],
                                 [self.slope(q, s, p)], ["q", "w_dot", "p"], ["dq_dw"]),
        }


class DahlFirstOrder(Hysteresis):
    """Classical Dahl model (eq. 9-12) with general exponent ``i``.

    ``dF/dx = sigma * |1 - F s / Fc|^i * sgn(1 - F s / Fc)``; steady state ``F -> Fc s``.

    Parameters (in ``params``)
    --------------------------
    sigma_N_per_m : initial stiffness of the hysteretic force, N/m.
    fc_N : saturation force, N.
    exponent : shape exponent ``i`` (1 in the thesis), dimensionless.
    """

    name = "dahl1"
    driver = "x"

    @property
    def param_names(self):
        return ["sigma_N_per_m", "fc_N", "exponent"]

    @property
    def n_state(self):
        return 1

    def slope(self, q, s, p):
        sigma, fc, i = p[0], p[1], p[2]
        psi = 1 - q[0] * s / fc
        return ca.vertcat(sigma * _signed_pow(psi, i))

    def force(self, q, s, p, plant_p=None):
        return q[0]


class DahlNthOrder(Hysteresis):
    """n-th order Dahl model (eq. 13-18, after Helmick and Messner), displacement domain.

    ``dq/dx = A(s) q + B s``, ``Fh = C(s) q`` with the controllable companion form: the last row of
    ``A`` is ``[-s^n a_n, ..., -s a_1]``, ``B = [0 ... 0 1]^T`` (unit: 1/m) and
    ``C = [b_{n-1}, s b_{n-2}, ..., s^{n-1} b_0]``.  The driving input is the direction itself,
    ``u_h = s`` (SPEC section 3): with a constant input there would be no hysteresis at all.
    After long travel the force settles at ``+-Gdc = +-b_{n-1}/a_n`` (times 1 m).

    Parameter names: ``a1_per_m`` ... ``an_per_m^n`` are written ``a{k}`` with unit suffix
    ``_per_m``, ``_per_m2``, ...; ``b{k}`` with ``_N`` (for k = n-1... see :func:`dahl_param_names`).
    """

    name = "dahln"
    driver = "x"

    def __init__(self, params: dict, order: int | None = None):
        if order is None:
            order = sum(1 for k in params if k.startswith("a") and k[1:2].isdigit())
        self.order = int(order)
        if self.order < 1:
            raise ValueError("Dahl model order must be at least 1")
        super().__init__(params)

    @property
    def param_names(self):
        return dahl_param_names(self.order)

    @property
    def n_state(self):
        return self.order

    def _ab(self, p):
        n = self.order
        return p[:n], p[n:2 * n]  # a_1..a_n, b_{n-1}..b_0  (C's columns in order)

    def slope(self, q, s, p):
        n = self.order
        a, _ = self._ab(p)
        rows = [q[j + 1] for j in range(n - 1)]
        last = s  # B s
        for j in range(n):
            # column j carries a_{n-j} with the direction to the power n-j
            last = last - (s ** (n - j)) * a[n - j - 1] * q[j]
        rows.append(last)
        return ca.vertcat(*rows)

    def force(self, q, s, p, plant_p=None):
        _, b = self._ab(p)
        f = 0
        for j in range(self.order):
            f = f + (s ** j) * b[j] * q[j]
        return f

    def gdc_N(self) -> float:
        """DC gain: the force after long travel, ``b_{n-1}/a_n`` (N)."""
        names = self.param_names
        return self.params[names[self.order]] / self.params[names[self.order - 1]]


def dahl_param_names(order: int) -> list[str]:
    """Parameter names of the n-th order Dahl model: ``a1_per_m, a2_per_m2, ..., b{n-1}_N_per_m..``.

    ``a_k`` has unit m^-k.  ``b_{n-1-j}`` multiplies state ``q_j`` (unit m^(j+1-n)... with B in
    1/m, ``q_j`` has unit m^(n-1-j)... ); for n = 2 this gives ``b1_N_per_m`` and ``b0_N``.
    """
    a = [f"a{k}_per_m" + (str(k) if k > 1 else "") for k in range(1, order + 1)]
    b = []
    for j in range(order):
        k = order - 1 - j  # b index
        power = order - 1 - j  # q_j has unit m^(power) * (1/m)^... -> b_k unit N / m^(power)
        unit = "N" if power == 0 else ("N_per_m" + (str(power) if power > 1 else ""))
        b.append(f"b{k}_{unit}")
    return a + b


class DahlSecondOrder(DahlNthOrder):
    """Second-order Dahl model (eq. 19-22): ``A(s) = [[0, 1], [-a2, -s a1]]``, ``C = [b1, s b0]``.

    Parameters: ``a1_per_m`` (1/m), ``a2_per_m2`` (1/m^2), ``b1_N_per_m`` (N/m), ``b0_N`` (N).
    """

    name = "dahl2"

    def __init__(self, params: dict):
        super().__init__(params, order=2)


class BoucWenVoltage(Hysteresis):
    """Voltage-driven Bouc-Wen model of the thesis (eq. 8), n = ``n_exp``.

    ``m x'' + b x' + k x = k (d u - h)``, ``h' = alpha d u' - beta |u'| |h|^(n-1) h - gamma u' |h|^n``.
    In the studio's plant form ``T = k d`` and ``Fh = k h``; ``h`` is in m.

    Parameters: ``alpha_d_m_per_V`` (alpha*d, m/V), ``beta_per_V``, ``gamma_per_V`` (1/V for
    n = 1; in general V^-1 m^(1-n)), ``n_exp`` (dimensionless).
    """

    name = "bouc-wen"
    driver = "u"

    @property
    def param_names(self):
        return ["alpha_d_m_per_V", "beta_per_V", "gamma_per_V", "n_exp"]

    @property
    def n_state(self):
        return 1

    def slope(self, q, s, p):
        ad, beta, gamma, n = p[0], p[1], p[2], p[3]
        h = q[0]
        habs_n = ca.fabs(h) ** n
        return ca.vertcat(ad - beta * s * _signed_pow(h, n) - gamma * habs_n)

    def force(self, q, s, p, plant_p=None):
        if plant_p is None:
            raise ValueError("voltage-driven Bouc-Wen needs the plant stiffness")
        return plant_p[2] * q[0]


class BoucWenDisplacement(Hysteresis):
    """Displacement-driven Bouc-Wen force (nonlinear benchmark of Noel and Schoukens 2016).

    ``m y'' + c y' + k y + z = u``, ``z' = alpha y' - beta (gamma |y'| |z|^(nu-1) z + delta y' |z|^nu)``.

    Parameters: ``alpha_N_per_m`` (N/m), ``beta`` (N^(1-nu)/m together with gamma, delta; only the
    products beta*gamma and beta*delta are identifiable), ``gamma``, ``delta``, ``nu``.
    """

    name = "bouc-wen-x"
    driver = "x"

    @property
    def param_names(self):
        return ["alpha_N_per_m", "beta", "gamma", "delta", "nu"]

    @property
    def n_state(self):
        return 1

    def slope(self, q, s, p):
        alpha, beta, gamma, delta, nu = p[0], p[1], p[2], p[3], p[4]
        z = q[0]
        return ca.vertcat(alpha - beta * (gamma * s * _signed_pow(z, nu) + delta * ca.fabs(z) ** nu))

    def force(self, q, s, p, plant_p=None):
        return q[0]


MODELS = {
    "dahl1": DahlFirstOrder,
    "dahl2": DahlSecondOrder,
    "dahln": DahlNthOrder,
    "bouc-wen": BoucWenVoltage,
    "bouc-wen-x": BoucWenDisplacement,
}


def make_hysteresis(model: str, params: dict) -> Hysteresis | None:
    """Build a hysteresis model by its problem-file name (``"none"`` gives None)."""
    if model == "none":
        return None
    if model not in MODELS:
        raise KeyError(f"unknown hysteresis model '{model}'; choose one of {['none', *MODELS]}")
    return MODELS[model](params)


# -- Dahl parameter formulas from a reversal response (SPEC section 3) -------------------------

def dahl2_from_reversal(period_m: float, peak_prev: float, peak_next: float, gdc_N: float,
                        initial_slope_N_per_m: float) -> dict:
    """Second-order Dahl parameters from the damped response after a reversal.

    Parameters
    ----------
    period_m : float
        Period ``T_x`` of the damped oscillation of Fh against travelled distance, m.
    peak_prev, peak_next : float
        Two successive overshoot peaks of ``Fh - Gdc`` (same sign; only their ratio counts).
    gdc_N : float
        DC gain: the force after long travel, N.
    initial_slope_N_per_m : float
        The initial slope ``s0`` of Fh after the reversal, N/m (= b0).

    Returns
    -------
    dict
        ``a1_per_m = 2 ln(peak_prev/peak_next)/T_x``, ``a2_per_m2 = (2 pi/T_x)^2 + a1^2/4``,
        ``b1_N_per_m = Gdc a2``, ``b0_N = s0``.

    Notes
    -----
    The envelope of the oscillation decays as ``exp(-a1 xi / 2)`` in travelled distance ``xi``;
    "successive peaks" are one full period apart.  (The thesis' formula uses half the log
    decrement per period with the factor 2; with peaks a full period apart that is
    ``a1 = 2 ln(p_{n-1}/p_n)/T_x``.)
    """
    if period_m <= 0 or peak_prev <= 0 or peak_next <= 0 or peak_next >= peak_prev:
        raise ValueError("need period > 0 and decaying positive peaks (peak_prev > peak_next > 0)")
    a1 = 2.0 * math.log(peak_prev / peak_next) / period_m
    a2 = (2.0 * math.pi / period_m) ** 2 + a1 ** 2 / 4.0
    return {"a1_per_m": a1, "a2_per_m2": a2, "b1_N_per_m": gdc_N * a2, "b0_N": initial_slope_N_per_m}


def dahl2_reversal_quantities(params: dict) -> dict:
    """Inverse of :func:`dahl2_from_reversal`: period (m), peak ratio, Gdc (N), initial slope (N/m).

    Raises ValueError for an over-damped model (``a2 <= a1^2/4``: no oscillation, no period).
    """
    a1, a2 = params["a1_per_m"], params["a2_per_m2"]
    wd2 = a2 - a1 ** 2 / 4.0
    if wd2 <= 0:
        raise ValueError("over-damped Dahl model: no oscillation after a reversal")
    period = 2.0 * math.pi / math.sqrt(wd2)
    return {
        "period_m": period,
        "peak_ratio": math.exp(a1 * period / 2.0),
        "gdc_N": params["b1_N_per_m"] / a2,
        "initial_slope_N_per_m": params["b0_N"],
    }
