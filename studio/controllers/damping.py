"""Damping control for lightly damped stages: a resonant (PPF-type) damping filter inside a
PI + inverse-model feedforward tracking loop, one controller.

The step computes

    ``u = sat(u_ff + kp e + I + u_d)``,   ``e = r(t_k) - y_k``,
    ``u_d = k_d F(z) e``,   ``F(s) = wf^2 / (s^2 + 2 zeta_f wf s + wf^2)``,

with ``F`` discretised by Tustin prewarped at ``wf`` (so the discrete filter peaks exactly at
``wf``), the integral ``I_k = I_{k-1} + kp Ts/ti e_k + (Ts/tt)(u_{k-1} - v_{k-1})``
(backward difference, back-calculation anti-windup) and ``u_ff`` the inverse-model
feedforward (:class:`~studio.controllers.feedforward.FeedForward`).  The damping filter acts on
the error, not on ``y`` alone: on the reference the feedforward already moves the stage, and a
filter on ``y`` would fight it; for the loop (``C_y``) the two are the same.

Positive position feedback and the sampled loop
-----------------------------------------------
Classical positive position feedback (PPF: ``u = +k F(s) y``, ``wf = wn``, ``zeta_f ~ 0.5``) adds
damping because ``F`` lags 90 deg at ``wn``.  In a sampled loop the hold and the computation
delay lag a further ``wn (d + 1/2) Ts``: 166 deg for a 7.68 kHz resonance at 25 kHz with one
sample of delay, which turns PPF around (it removes damping) and makes the same filter in
*negative* feedback the damping one.  :func:`design_damping` therefore starts from the
classical closed form (``wf = wn``, ``zeta_f = 0.5``) and chooses the sign, the gain and ``wf``
on the exact sampled model (ZOH plant and delay, :func:`studio.controllers.analysis.plant_ss`):
it maximises the smallest damping ratio among the closed-loop modes at the resonance.
``k_d > 0`` (V/m) is negative feedback on ``y``; ``k_d < 0`` the classical PPF sign.

State layout: ``[feedforward state, filter state (2), I (V)]``.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.discrete import df2t_step, tustin
from studio.controllers.domains import FINITE, POSITIVE, Domain, Flag
from studio.controllers.feedforward import FeedForward, set_point
from studio.errors import DesignError

#: Parameter names of the feedback part, in the order of the parameter vector.
DAMPING_PARAM_NAMES = ("damp_gain_V_per_m", "damp_f_Hz", "damp_zeta", "kp_V_per_m", "ti_s",
                       "tt_s")
#: Closed-loop modes counted as the resonance's: above this fraction of ``wn``.
RESONANT_BAND = 0.3


def filter_coefficients(f_Hz, zeta, Ts_s: float):
    """Tustin coefficients of ``F(s) = wf^2/(s^2 + 2 zeta wf s + wf^2)`` prewarped at ``wf``.

    Parameters
    ----------
    f_Hz : float or casadi.SX
        Filter frequency ``wf / 2 pi``, Hz (below the Nyquist frequency).
    zeta : float or casadi.SX
        Filter damping ratio, dimensionless.
    Ts_s : float
        Sampling period, s.

    Returns
    -------
    b, a : list
        ``b(z)/a(z)`` coefficients, highest power first, ``a[0] = 1``.
    """
    tan = ca.tan if isinstance(f_Hz, (ca.SX, ca.MX)) else math.tan
    w = 2.0 / Ts_s * tan(math.pi * f_Hz * Ts_s)  # prewarped: F(e^{j wf Ts}) = F(j wf)
    return tustin([w * w], [1.0, 2.0 * zeta * w, w * w], Ts_s)


def feedback_tf(values: dict, Ts_s: float):
    """The controller's feedback part ``C(z) = u / e`` as a python-control TransferFunction.

    Written from the parameters, independently of the CasADi step: ``C = kp (1 + Ts/ti
    z/(z - 1)) + k_d F(z)``.

    Parameters
    ----------
    values : dict
        The parameters of :data:`DAMPING_PARAM_NAMES` (units in the names).
    Ts_s : float
        Sampling period, s.
    """
    import control

    b, a = filter_coefficients(float(values["damp_f_Hz"]), float(values["damp_zeta"]), Ts_s)
    kp, ti = float(values["kp_V_per_m"]), float(values["ti_s"])
    pi = control.tf([kp * (1 + Ts_s / ti), -kp], [1.0, -1.0], Ts_s)
    return pi + float(values["damp_gain_V_per_m"]) * control.tf(b, a, Ts_s)


def resonant_damping(P, C, wn_rad_per_s: float) -> float:
    """Smallest damping ratio among the closed-loop oscillatory modes above
    ``RESONANT_BAND wn`` (negative feedback ``u = -C y``); -1 if the loop is unstable.

    Parameters
    ----------
    P : control.StateSpace
        Discrete plant (voltage to measured position).
    C : control LTI
        Discrete controller, same ``dt``.
    wn_rad_per_s : float
        The stage's resonance, rad/s.
    """
    import control

    poles = control.poles(control.feedback(P, C))
    if poles.size and np.max(np.abs(poles)) >= 1.0 - 1e-9:
        return -1.0
    z = poles[np.abs(poles) > 1e-12].astype(complex)
    s = np.log(z) / P.dt
    osc = (np.abs(s.imag) > 1e-6 * np.abs(s)) & (np.abs(s) > RESONANT_BAND * wn_rad_per_s)
    if not osc.any():
        return 1.0
    return float(np.min(-s[osc].real / np.abs(s[osc])))


def design_damping(linear, Ts_s: float, delay_samples: int, zeta_f: float = 0.5) -> dict:
    """The damping filter for the resonance of ``linear`` on the sampled loop.

    Starts from the PPF closed form (``wf = wn``) and searches, with ``zeta_f`` fixed, the
    signed gain ``k_d`` (both signs, loop gains ``|k_d| g0`` of 0.005 .. 1) and ``wf``
    (0.5 .. 1.5 ``wn``, below Nyquist) for the largest :func:`resonant_damping` of the inner
    loop alone, then refines it with Nelder-Mead.

    Parameters
    ----------
    linear : studio.models.plant.LinearParams
        The design model.
    Ts_s : float
        Sampling period, s.
    delay_samples : int
        Computation delay, samples.
    zeta_f : float
        Filter damping ratio.

    Returns
    -------
    dict
        ``damp_gain_V_per_m``, ``damp_f_Hz``, ``damp_zeta``, ``zeta_open`` (the stage's own
        damping ratio) and ``zeta_design`` (the resonant damping achieved with the filter alone).
    """
    from scipy.optimize import minimize

    from studio.controllers.analysis import plant_ss

    P = plant_ss(linear, Ts_s, delay_samples)
    wn, g0 = linear.wn_rad_per_s, linear.static_gain_m_per_V
    f_nyq = 0.5 / Ts_s
    fn = wn / (2 * math.pi)

    def value(k_loop, f_Hz):
        if not 0.05 * fn < f_Hz < 0.98 * f_nyq:
            return -1.0
        v = {"damp_gain_V_per_m": k_loop / g0, "damp_f_Hz": f_Hz, "damp_zeta": zeta_f,
             "kp_V_per_m": 0.0, "ti_s": 1.0}
        b, a = filter_coefficients(f_Hz, zeta_f, Ts_s)
        import control

        return resonant_damping(P, v["damp_gain_V_per_m"] * control.tf(b, a, Ts_s), wn)

    best = (linear.damping_ratio, 0.0, fn)
    for sign in (1.0, -1.0):
        for k in np.geomspace(0.005, 1.0, 12):
            for r in np.linspace(0.5, 1.5, 11):
                val = value(sign * k, r * fn)
                if val > best[0]:
                    best = (val, sign * k, r * fn)
    if best[1] == 0.0:
        raise DesignError("damping: no damping filter gain adds damping to the resonance on "
                          "this sampled loop")
    res = minimize(lambda x: -value(x[0], x[1]), [best[1], best[2]], method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 200})
    if -res.fun > best[0]:
        best = (-res.fun, float(res.x[0]), float(res.x[1]))
    return {"damp_gain_V_per_m": best[1] / g0, "damp_f_Hz": best[2], "damp_zeta": zeta_f,
            "zeta_open": linear.damping_ratio, "zeta_design": best[0]}


def design_outer_pi(linear, Ts_s: float, delay_samples: int, damping: dict,
                    peak_S_max: float = 2.0, kp_fraction: float = 0.02) -> dict:
    """The largest integral gain of the outer PI with the damping filter in place.

    ``kp = kp_fraction / g0``; ``ki = kp / ti`` is found by bisection (in log) as the largest
    value whose loop is stable with ``max |S| <= peak_S_max`` on the sampled model.

    Returns
    -------
    dict
        ``kp_V_per_m`` (V/m), ``ti_s`` (s).
    """
    import control

    from studio.controllers.analysis import _freqresp, frequency_grid, plant_ss

    P = plant_ss(linear, Ts_s, delay_samples)
    g0 = linear.static_gain_m_per_V
    kp = kp_fraction / g0
    f = frequency_grid(Ts_s, 400, f_min_Hz=1.0)

    def ok(ki):
        v = dict(damping, kp_V_per_m=kp, ti_s=kp / ki)
        C = feedback_tf(v, Ts_s)
        poles = control.poles(control.feedback(P, C))
        if np.max(np.abs(poles)) >= 1.0 - 1e-9:
            return False
        L = _freqresp(control.series(control.ss(C), P), f)
        return float(np.max(1.0 / np.abs(1.0 + L))) <= peak_S_max

    lo, hi = 1e6, 1e13
    if not ok(lo):
        raise DesignError("damping: no stable outer PI found with the damping filter")
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return {"kp_V_per_m": kp, "ti_s": kp / lo}


class DampedTracking(Controller):
    """Inverse-model feedforward, a PI and a resonant damping filter, saturated.

    Parameters
    ----------
    context : ControlContext
        Loop data: ``Ts_s`` (s), voltage limits (V), nominal model and delay.
    params : dict, optional
        ``damp_gain_V_per_m`` (damping filter gain, V/m; > 0: negative feedback on ``y``),
        ``damp_f_Hz`` (filter frequency, Hz), ``damp_zeta`` (filter damping ratio),
        ``kp_V_per_m`` (V/m), ``ti_s`` (s), ``tt_s`` (anti-windup tracking time, s) and the
        feedforward's parameters prefixed ``ff_``.  Defaults: :func:`design_damping` and
        :func:`design_outer_pi` on the nominal model.
    with_feedforward : bool
        Add the inverse-model feedforward.
    feedforward : FeedForward, optional
        The feedforward to use (default ``FeedForward(context)``).
    zeta_f : float
        Filter damping ratio the default design uses.
    """

    name = "damped-pi"
    option_domains = {"with_feedforward": Flag(), "zeta_f": POSITIVE}

    def __init__(self, context: ControlContext, params: dict | None = None,
                 with_feedforward: bool = True, feedforward: FeedForward | None = None,
                 zeta_f: float = 0.5):
        self.with_feedforward = bool(with_feedforward)
        self.feedforward = None
        if self.with_feedforward:
            self.feedforward = feedforward if feedforward is not None else FeedForward(context)
        self.preview_samples = self.feedforward.preview_samples if self.feedforward else 0
        self.zeta_f = float(zeta_f)
        self.design = {}
        super().__init__(context, params)

    # -- parameters ----------------------------------------------------------------------
    def default_params(self) -> dict:
        """The damping filter of :func:`design_damping` and the PI of :func:`design_outer_pi`
        on the nominal linear model (kept in :attr:`design`), ``tt_s = 10 Ts``."""
        from studio.controllers.imc import linear_model

        ctx = self.context
        lin = linear_model(ctx)
        if not self.design:
            dmp = design_damping(lin, ctx.Ts_s, ctx.delay_samples, self.zeta_f)
            keys = ("damp_gain_V_per_m", "damp_f_Hz", "damp_zeta")
            pi = design_outer_pi(lin, ctx.Ts_s, ctx.delay_samples, {k: dmp[k] for k in keys})
            self.design = dict(dmp, **pi)
        d = {k: float(self.design[k]) for k in DAMPING_PARAM_NAMES[:5]}
        d["tt_s"] = 10.0 * ctx.Ts_s
        if self.feedforward is not None:
            d.update({f"ff_{k}": v for k, v in self.feedforward.params.items()})
        return d

    def tunable(self) -> dict:
        """Bounds around the design: the damping gain's sign kept, its size 0.1 .. 10 times,
        the filter from 0.5 to 1.5 times the designed frequency, the PI in decades."""
        Ts = float(self.context.Ts_s)
        d = self.design
        kd, fd = float(d["damp_gain_V_per_m"]), float(d["damp_f_Hz"])
        lo, hi = sorted((0.1 * kd, 10.0 * kd))
        b = {"damp_gain_V_per_m": (lo, hi),
             "damp_f_Hz": (0.5 * fd, min(1.5 * fd, 0.49 / Ts)),
             "damp_zeta": (0.05, 2.0),
             "kp_V_per_m": (1e3, 1e8), "ti_s": (1e-7, 1.0), "tt_s": (Ts, 1.0)}
        if self.feedforward is not None:
            b.update({f"ff_{k}": v for k, v in self.feedforward.tunable().items()})
        return b

    def param_domains(self) -> dict:
        """``damp_gain_V_per_m`` any finite number (its sign chooses the feedback sign),
        ``damp_f_Hz``, ``damp_zeta``, ``kp_V_per_m``, ``ti_s`` positive, ``tt_s > Ts/2``."""
        d = super().param_domains()
        d["damp_gain_V_per_m"] = FINITE
        for k in ("damp_f_Hz", "damp_zeta", "kp_V_per_m", "ti_s"):
            d[k] = POSITIVE
        d["tt_s"] = Domain(0.5 * float(self.context.Ts_s),
                           reason="Ts/tt_s >= 2 makes the back-calculation unstable")
        return d

    def param_rules(self, values: dict) -> list[tuple[str, str]]:
        """``damp_f_Hz`` below the Nyquist frequency (the prewarping needs it)."""
        f_nyq = 0.5 / float(self.context.Ts_s)
        if values["damp_f_Hz"] >= f_nyq:
            return [("damp_f_Hz", f"must be below the Nyquist frequency {f_nyq:g} Hz")]
        return []

    # -- state ---------------------------------------------------------------------------
    @property
    def n_ff_state(self) -> int:
        return self.feedforward.n_state if self.feedforward is not None else 0

    @property
    def n_state(self) -> int:
        return self.n_ff_state + 3

    def init(self) -> np.ndarray:
        """Feedforward at rest, filter and integral at zero."""
        ff = self.feedforward.init() if self.feedforward is not None else np.zeros(0)
        return np.concatenate([np.asarray(ff, float).ravel(), np.zeros(3)])

    def feedback_tf(self, params: dict | None = None):
        """:func:`feedback_tf` of this controller's parameters (``u/e``, python-control)."""
        return feedback_tf(dict(self.params, **(params or {})), self.context.Ts_s)

    # -- the step --------------------------------------------------------------------------
    def _build(self, state, r, y, p):
        ctx = self.context
        h = ctx.Ts_s
        nf = self.n_ff_state
        u_ff, ff_next, r_now = set_point(self, state, r, p)
        kd, fd, zd, kp, ti, tt = (self.p(p, k) for k in DAMPING_PARAM_NAMES)
        e = r_now - y
        b, a = filter_coefficients(fd, zd, h)
        f_out, f_next = df2t_step(b, a, e, [state[nf], state[nf + 1]])
        integ = state[nf + 2] + kp * h / ti * e
        v = u_ff + kp * e + integ + kd * f_out
        u = saturate(v, ctx.u_min_V, ctx.u_max_V)
        return u, ca.vertcat(ff_next, *f_next, integ + (h / tt) * (u - v))
