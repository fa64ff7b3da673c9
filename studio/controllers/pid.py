"""Feedforward plus PID feedback (thesis eq. 27) in discrete incremental form.

    ``u = sat(u_ff + v_fb)``,  ``v_fb = Kp (e + (1/Ti) int e dt + Td e')``,  ``e = r - y``,

with the derivative filtered by a first-order lag ``Td/N`` and back-calculation anti-windup
(Astrom and Hagglund): the integral is corrected by ``(u - v)/Tt`` whenever the output saturates.

Discretisation
--------------
Backward differences throughout (``s -> (1 - z^-1)/Ts``), the method python-control calls
``"backward_diff"``: the integral includes the current error (no extra sample of lag in the loop)
and the filtered derivative,

    ``D_k = Td/(Td + N Ts) D_{k-1} - Kp Td N/(Td + N Ts) (y_k - y_{k-1})``,

is stable and non-oscillating for every ``Td/N`` (Tustin rings when ``Td/N < Ts/2``).

Incremental (velocity) form
---------------------------
The feedback voltage is accumulated from increments,

    ``v_fb,k = a_{k-1} + Kp (e_k - e_{k-1}) + Kp Ts/Ti e_k + (D_k - D_{k-1})``,
    ``a_k = v_fb,k + (Ts/Tt) (u_k - v_k)``,

so a change of parameters between samples does not bump the output.  In position form
``a_k = P_k + I_k + D_k + (Ts/Tt)(u_k - v_k)``: the back-calculation term enters the integral
only, as in Astrom and Hagglund.  With ``Tt = Ts`` it becomes ``a_k = u_k - u_ff,k``: the classical
velocity algorithm that accumulates the *applied* voltage and cannot wind up.
``anti_windup=False`` accumulates the unsaturated ``v_fb``, which winds up (for comparison).

State layout: ``[feedforward state, e_{k-1} (m), y_{k-1} (m), D_{k-1} (V), a_{k-1} (V)]``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.domains import NONNEGATIVE, Choice, Domain, Flag
from studio.controllers.feedforward import FeedForward, set_point
from studio.errors import DesignError

#: PID parameter names (SI units in the names) in the order of the parameter vector.
PID_PARAM_NAMES = ("kp_V_per_m", "ti_s", "td_s", "tt_s", "n_filter")
#: where the derivative acts (``derivative_on=``)
DERIVATIVE_ON = ("measurement", "error")


class FeedForwardPID(Controller):
    """Inverse-model feedforward plus a discrete PID on the position error, saturated.

    Parameters
    ----------
    context : ControlContext
        Loop data: ``Ts_s`` (s), voltage limits (V), nominal model and delay (for the
        feedforward).
    params : dict, optional
        ``kp_V_per_m`` (proportional gain, V/m), ``ti_s`` (integral time, s), ``td_s``
        (derivative time, s), ``tt_s`` (anti-windup tracking time, s), ``n_filter`` (derivative
        filter ratio: the filter time constant is ``td_s / n_filter``, dimensionless), and the
        feedforward's parameters prefixed ``ff_`` (``ff_M_kg``, ...).
    with_feedforward : bool
        Add the inverse-model feedforward (False: a plain PID, ``u = sat(v_fb)``).
    anti_windup : bool
        Back-calculation with ``tt_s`` (False: the integral winds up while saturated).
    derivative_on : {"measurement", "error"}
        Differentiate ``-y`` (no derivative kick at the cusps of the reference) or ``e``.
    feedforward : FeedForward, optional
        The feedforward to use (default: ``FeedForward(context)``; ignored without feedforward).

    Notes
    -----
    The feedforward enters unsaturated and the sum is saturated once, so the back-calculation
    sees the whole excess over the limits (eq. 27 adds the two before the amplifier).
    The error uses ``r(t_k)``, the reference sample aligned with the measurement ``y_k``; with a
    feedforward the step receives the previewed ``r(t_{k+P})`` and takes ``r(t_k)`` from the
    feedforward's buffer.
    """

    name = "ff-pid"
    option_domains = {"with_feedforward": Flag(), "anti_windup": Flag(),
                      "derivative_on": Choice(DERIVATIVE_ON)}

    def __init__(self, context: ControlContext, params: dict | None = None,
                 with_feedforward: bool = True, anti_windup: bool = True,
                 derivative_on: str = "measurement", feedforward: FeedForward | None = None):
        if derivative_on not in DERIVATIVE_ON:
            raise DesignError(f"{self.name}: derivative_on must be 'measurement' or 'error', "
                              f"got '{derivative_on}'")
        self.with_feedforward = bool(with_feedforward)
        self.anti_windup = bool(anti_windup)
        self.derivative_on = derivative_on
        self.feedforward = None
        if self.with_feedforward:
            self.feedforward = feedforward if feedforward is not None else FeedForward(context)
        self.preview_samples = self.feedforward.preview_samples if self.feedforward else 0
        if not self.with_feedforward:
            self.name = "pid"
        super().__init__(context, params)

    # -- parameters ----------------------------------------------------------------------
    def default_params(self) -> dict:
        """Starting values for the thesis stage (Table 1) at 10 kHz with one sample of delay.

        ``kp_V_per_m = 1e8`` puts the crossover near 1.9e3 rad/s, below the fast pole
        (1.4e4 rad/s) and the phase lost to the delay and the hold; ``ti_s = 2e-3`` s places the
        PI zero at 500 rad/s, a decade below.  Loop margins (ZOH plant, one sample of delay):
        13 dB and 53 deg.  An integral time at the slow pole (``Ti = D/K = 0.1`` s, the textbook
        cancellation) gives more phase but leaves load disturbances and saturation to decay with
        that pole's 0.1 s.  ``td_s = 1e-5`` s is a small derivative, ``n_filter = 10``;
        ``tt_s = 1e-3`` s (ten samples) lies between Td and Ti as Astrom and Hagglund suggest.
        """
        d = {"kp_V_per_m": 1e8, "ti_s": 2e-3, "td_s": 1e-5, "tt_s": 1e-3, "n_filter": 10.0}
        if self.feedforward is not None:
            d.update({f"ff_{k}": v for k, v in self.feedforward.params.items()})
        return d

    def tunable(self) -> dict:
        """Positive bounds spanning decades (optimise log10 of them).

        ``tt_s >= Ts`` keeps the back-calculation gain ``Ts/Tt <= 1`` (above 1 it over-corrects,
        above 2 it is unstable).
        """
        Ts = float(self.context.Ts_s)
        b = {
            "kp_V_per_m": (1e4, 1e9),
            "ti_s": (max(Ts, 1e-4), 10.0),
            "td_s": (1e-7, 1e-2),
            "tt_s": (Ts, 10.0),
            "n_filter": (2.0, 100.0),
        }
        if self.feedforward is not None:
            b.update({f"ff_{k}": v for k, v in self.feedforward.tunable().items()})
        return b

    def param_domains(self) -> dict:
        """The tuner's signs (:meth:`Controller.param_domains`: ``kp_V_per_m``, ``ti_s``,
        ``n_filter`` > 0), except ``td_s >= 0`` (0 is a PI: the filtered derivative is then
        exactly 0) and ``tt_s > Ts/2`` with anti-windup (the back-calculation gain ``Ts/Tt``
        reaches 2, unstable, at ``Ts/2``; without anti-windup ``tt_s`` is unused but > 0)."""
        d = super().param_domains()
        d["td_s"] = NONNEGATIVE
        if self.anti_windup:
            d["tt_s"] = Domain(0.5 * float(self.context.Ts_s),
                               reason="Ts/tt_s >= 2 makes the back-calculation unstable")
        return d

    # -- state ---------------------------------------------------------------------------
    @property
    def n_ff_state(self) -> int:
        return self.feedforward.n_state if self.feedforward is not None else 0

    @property
    def n_state(self) -> int:
        return self.n_ff_state + 4

    def init(self):
        """At rest: feedforward initial state, then zero error, measurement, derivative, output."""
        ff = self.feedforward.init() if self.feedforward is not None else np.zeros(0)
        return np.concatenate([np.asarray(ff, float).ravel(), np.zeros(4)])

    # -- the step --------------------------------------------------------------------------
    def _build(self, state, r, y, p):
        ctx = self.context
        h = ctx.Ts_s
        nf = self.n_ff_state
        u_ff, ff_next, r_now = set_point(self, state, r, p)
        e_prev, y_prev, d_prev, acc = state[nf], state[nf + 1], state[nf + 2], state[nf + 3]
        kp, ti, td, tt, n = (self.p(p, k) for k in PID_PARAM_NAMES)

        e = r_now - y
        # Backward-difference filtered derivative (see the module docstring).
        ad = td / (td + n * h)
        bd = kp * td * n / (td + n * h)
        if self.derivative_on == "measurement":
            d = ad * d_prev - bd * (y - y_prev)
        else:
            d = ad * d_prev + bd * (e - e_prev)
        v_fb = acc + kp * (e - e_prev) + kp * h / ti * e + (d - d_prev)
        v = u_ff + v_fb
        u = saturate(v, ctx.u_min_V, ctx.u_max_V)
        acc_next = v_fb + (h / tt) * (u - v) if self.anti_windup else v_fb
        return u, ca.vertcat(ff_next, e, y, d, acc_next)


class PID(FeedForwardPID):
    """Plain discrete PID (:class:`FeedForwardPID` without feedforward).

    Parameters
    ----------
    context : ControlContext
        Loop data (``Ts_s`` in s, voltage limits in V).
    params : dict, optional
        ``kp_V_per_m`` (V/m), ``ti_s`` (s), ``td_s`` (s), ``tt_s`` (s), ``n_filter`` (-).
    anti_windup : bool
        Back-calculation anti-windup (see :class:`FeedForwardPID`).
    derivative_on : {"measurement", "error"}
        What the derivative acts on.
    """

    name = "pid"
    option_domains = {"anti_windup": Flag(), "derivative_on": Choice(DERIVATIVE_ON)}

    def __init__(self, context: ControlContext, params: dict | None = None,
                 anti_windup: bool = True, derivative_on: str = "measurement"):
        super().__init__(context, params, with_feedforward=False, anti_windup=anti_windup,
                         derivative_on=derivative_on)
