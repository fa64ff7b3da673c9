"""Inverse-model feedforward (thesis eq. 26) with a previewed reference.

The voltage that makes the nominal stage follow the desired trajectory ``xd`` is

    ``u_ff = (M xd'' + D xd' + K xd + Fh(xd)) / T``,

with ``Fh`` the hysteresis model driven by ``xd`` itself and the derivatives taken by the thesis'
five-point formulas (eq. 47-48) on previewed reference samples.

Timing
------
The step at sample ``k`` receives ``r(t_{k+P})`` (``P`` = :attr:`FeedForward.preview_samples`).
Its voltage is applied over ``[t_{k+d}, t_{k+d+1})`` (``d`` = the loop's computation delay), held
constant by the DAC.  Two corrections follow:

- **delay**: the inverse is evaluated around ``t_m``, ``m = k + d``, not ``t_k``;
- **zero-order hold**: a held voltage acts on average half a sample late, so the value held over
  ``[t_m, t_{m+1})`` should represent the inverse at ``t_m + Ts/2``.  The default
  (``hold="average"``) holds the mean of the inverse at the two ends, ``(u(t_m) + u(t_{m+1}))/2``.

``hold="average"`` is the default because it uses the thesis' central five-point formulas as they
are and evaluates the Dahl force where its state naturally lives (at the sample instants, advanced
sample to sample along ``xd``); it is second-order accurate, differing from the interval mean of
the inverse by ``Ts^2 u''/12`` (about 5e-7 V for the 1 Hz benchmark at 10 kHz, far below one DAC
step of 3 mV at the actuator).  ``hold="midpoint"`` evaluates the inverse at ``t_m + Ts/2`` with
six-point half-sample stencils (O(Ts^4)) and the Dahl state advanced half a step; it is there for
comparison: on the 10 s benchmark it leaves 1.75 nm RMS against 1.90 nm, on 2 s 0.77 nm against
0.73 nm, a difference below the sensor noise (1 nm RMS).
``hold="none"`` holds ``u(t_m)``, the uncompensated scheme.

The central stencils at ``t_{m+1}`` reach ``t_{m+3}``, so ``P = d + 3`` (``P = 3`` with
``compensate_delay=False``).  The state keeps the last ``L = max(5, P)`` reference samples
(``r(t_{k+P-L}) ... r(t_{k+P-1})``, so that ``r(t_k)``, aligned with the measurement, is available
to a feedback part) followed by the hysteresis state ``q(t_m)`` of the model driven by ``xd``.
"""

from __future__ import annotations

import copy

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.domains import FINITE, POSITIVE, Choice, Flag
from studio.errors import DesignError
from studio.models.plant import PLANT_PARAM_NAMES, required_force, voltage_for

#: Held-voltage schemes of :class:`FeedForward` (see the module docstring).
HOLD_SCHEMES = ("average", "midpoint", "none")


# The stencils are written on differences to the centre sample (their coefficients sum to zero,
# so this is the same formula): neighbouring reference samples differ by ~1e-8 m on a 1e-4 m
# signal, and in single precision (the DSP build) forming 16 x[3] - 30 x[2] + ... directly loses
# most of those digits, while x[i] - x[2] of close numbers is exact (Sterbenz).
def _d1(x, h):
    """Central five-point first derivative at ``x[2]`` (eq. 47), ``x`` five samples, ``h`` in s."""
    c = x[2]
    return ((x[0] - c) - 8 * (x[1] - c) + 8 * (x[3] - c) - (x[4] - c)) / (12 * h)


def _d2(x, h):
    """Central five-point second derivative at ``x[2]`` (eq. 48)."""
    c = x[2]
    return (-(x[4] - c) + 16 * (x[3] - c) + 16 * (x[1] - c) - (x[0] - c)) / (12 * h * h)


# Six-point half-sample stencils at the midpoint between x[2] and x[3] (exact for polynomials of
# degree <= 5, like the central five-point second derivative).
def _mid0(x):
    return (3 * x[0] - 25 * x[1] + 150 * x[2] + 150 * x[3] - 25 * x[4] + 3 * x[5]) / 256


def _mid1(x, h):
    return (-9 * x[0] + 125 * x[1] - 2250 * x[2] + 2250 * x[3] - 125 * x[4] + 9 * x[5]) / (1920 * h)


def _mid2(x, h):
    return (-5 * x[0] + 39 * x[1] - 34 * x[2] - 34 * x[3] + 39 * x[4] - 5 * x[5]) / (48 * h * h)


def _displacement_driven() -> list[str]:
    """The hysteresis models whose force is a function of the trajectory (invertible here)."""
    from studio.models.hysteresis import MODELS, hysteresis_class

    return [n for n in MODELS if hysteresis_class(n).driver == "x"]


class FeedForward(Controller):
    """Inverse plant driven by the previewed reference (thesis eq. 26), output saturated.

    Parameters
    ----------
    context : ControlContext
        Loop data: ``Ts_s`` (s), voltage limits (V), the nominal ``plant_params`` and
        ``hysteresis`` model to invert, and ``delay_samples``.
    params : dict, optional
        Overrides of the inverted model's parameters: ``M_kg`` (kg), ``D_Ns_per_m`` (N s/m),
        ``K_N_per_m`` (N/m), ``T_N_per_V`` (N/V) and the hysteresis model's own parameters (names
        with units, e.g. ``a1_per_m``, ``a2_per_m2``, ``b1_N_per_m``, ``b0_N`` for Dahl 2).
        Defaults: the nominal values of the context.  None is tunable by default.
    hold : {"average", "midpoint", "none"}
        Zero-order-hold compensation (see the module docstring).
    compensate_delay : bool
        Evaluate the inverse ``delay_samples`` ahead, where the voltage will actually act.

    Notes
    -----
    Only displacement-driven hysteresis models can be inverted this way (their force is a function
    of the trajectory); a voltage-driven model raises :class:`~studio.errors.DesignError`.
    """

    name = "ff"
    option_domains = {"hold": Choice(HOLD_SCHEMES), "compensate_delay": Flag()}

    def __init__(self, context: ControlContext, params: dict | None = None, hold: str = "average",
                 compensate_delay: bool = True):
        if hold not in HOLD_SCHEMES:
            raise DesignError(
                f"feedforward: unknown hold '{hold}'; use one of {list(HOLD_SCHEMES)}")
        h = context.hysteresis
        if h is not None and getattr(h, "driver", "x") != "x":
            raise DesignError(
                f"feedforward: hysteresis model '{h.name}' is voltage-driven; the inverse needs a "
                f"displacement-driven model ({', '.join(_displacement_driven())})")
        self.hold = hold
        self.compensate_delay = bool(compensate_delay)
        self.lead_samples = int(context.delay_samples) if self.compensate_delay else 0
        if self.lead_samples < 0:
            raise DesignError("feedforward: context.delay_samples must be >= 0")
        self.preview_samples = self.lead_samples + 3
        super().__init__(context, params)

    # -- parameters and state ------------------------------------------------------------
    @property
    def hysteresis(self):
        """The inverted hysteresis model (or None)."""
        return self.context.hysteresis

    @property
    def hysteresis_param_names(self) -> list[str]:
        return list(self.hysteresis.param_names) if self.hysteresis is not None else []

    @property
    def creep(self):
        """The creep of the inverted model (or None)."""
        return getattr(self.context, "creep", None)

    def default_params(self) -> dict:
        lp = dict(self.context.plant_params)
        if self.hysteresis is not None:
            for k, v in self.hysteresis.params.items():
                lp.setdefault(k, v)
        if self.creep is not None:
            for k, v in self.creep.params.items():
                lp.setdefault(k, v)
        names = (PLANT_PARAM_NAMES + self.hysteresis_param_names
                 + (self.creep.param_names if self.creep is not None else []))
        missing = [k for k in names if k not in lp]
        if missing:
            raise DesignError(f"feedforward: context.plant_params lacks {missing}; "
                              "build the context with studio.simulate.control_context(problem)")
        return {k: float(lp[k]) for k in names}

    def param_domains(self) -> dict:
        """``M, D, K, T`` positive (as a problem file's plant requires); the hysteresis and
        creep parameters finite, their own validity rules in :meth:`param_rules`."""
        return {k: POSITIVE if k in PLANT_PARAM_NAMES else FINITE for k in self.param_names}

    def param_rules(self, values: dict) -> list[tuple[str, str]]:
        """The inverted hysteresis and creep models' validity rules (``problems()``, the ones a
        problem file's ``[hysteresis]`` and ``[creep]`` obey) on the values ``values``."""
        out = []
        if self.hysteresis is not None:
            model = copy.copy(self.hysteresis)
            model.params = {k: float(values[k]) for k in self.hysteresis_param_names}
            out += model.problems()
        if self.creep is not None:
            out += type(self.creep).from_params({k: values[k] for k in self.creep.param_names}) \
                .problems()
        return out

    @property
    def buffer_length(self) -> int:
        """Reference samples kept in the state, ``max(5, P)``."""
        return max(5, self.preview_samples)

    @property
    def n_hysteresis_state(self) -> int:
        return self.hysteresis.n_state if self.hysteresis is not None else 0

    @property
    def n_state(self) -> int:
        nc = self.creep.n_state if self.creep is not None else 0
        return self.buffer_length + self.n_hysteresis_state + nc

    def init(self) -> np.ndarray:
        """At rest at ``r(t_0) = 0``: the reference buffer and the hysteresis state are zero.

        The step at ``k = 0`` receives ``r(t_P)`` only, so the samples ``t_1 .. t_{P-1}`` are taken
        as ``r(t_0)`` too.  On the benchmark (a ramp from 0 at t = 0) the feedforward then sees the
        trajectory start at ``t_P`` and catches up with one short kick: a start-up error of at most
        about 70 nm lasting ``P`` samples.  Filling in the true samples is worse, not better: the
        loop's delay line holds 0 V over the first ``d`` periods whatever the controller does, and a
        feedforward that assumes the stage already moving leaves that lost motion to decay with
        the slow pole (about 50 nm for 0.1 s on the benchmark).
        """
        return np.zeros(self.n_state)

    # -- the inverse -----------------------------------------------------------------------
    def inverse(self, state, r, p):
        """Unsaturated inverse for the held interval and the next state (symbolic).

        Parameters
        ----------
        state : casadi.SX
            Controller state (see the module docstring).
        r : casadi.SX
            ``r(t_{k+P})``, m.
        p : casadi.SX
            The full parameter vector of this controller.

        Returns
        -------
        u_ff : casadi.SX
            Unsaturated feedforward voltage for ``[t_{k+d}, t_{k+d+1})``, V.
        state_next : casadi.SX
        r_now : casadi.SX
            ``r(t_k)``, the reference aligned with the measurement at sample k, m.
        """
        P, L, d = self.preview_samples, self.buffer_length, self.lead_samples
        h = self.context.Ts_s
        buf = state[:L]
        win = [buf[i] for i in range(L)] + [r]  # times t_{k+P-L} .. t_{k+P}
        base = L - P  # window index of t_k
        m = base + d  # window index of t_m (the start of the held interval)
        M, D, K, T = (self.p(p, k) for k in PLANT_PARAM_NAMES)
        plant_p = ca.vertcat(M, D, K, T)
        hq = self.hysteresis
        nq = self.n_hysteresis_state
        q_m = state[L:L + nq]
        if hq is not None:
            ph = ca.vertcat(*[self.p(p, k) for k in self.hysteresis_param_names])

        # with creep the actuator itself has to be at r - sum(c): the creep modes drift slowly,
        # so their state at t_m is taken as constant over the stencil and advanced with the
        # voltage computed here (the feedforward's own, without what a feedback part adds)
        cr = self.creep
        nc = cr.n_state if cr is not None else 0
        c_m = state[L + nq:L + nq + nc]
        shift = 0
        for i in range(nc):
            shift = shift + c_m[i]

        def at_sample(j, q):
            x5 = win[j - 2:j + 3]
            v, a = _d1(x5, h), _d2(x5, h)
            force = hq.force(q, ca.sign(v), ph, plant_p) if hq is not None else 0
            return required_force(win[j] - shift if nc else win[j], v, a, force, plant_p)

        q_next = q_m
        if hq is not None:
            q_next = hq.advance(q_m, win[m + 1] - win[m], ph)
        if self.hold == "average":
            f = 0.5 * (at_sample(m, q_m) + at_sample(m + 1, q_next))
        elif self.hold == "none":
            f = at_sample(m, q_m)
        else:
            x6 = win[m - 2:m + 4]
            xm, v, a = _mid0(x6), _mid1(x6, h), _mid2(x6, h)
            force = 0
            if hq is not None:
                q_mid = hq.advance(q_m, xm - win[m], ph)
                force = hq.force(q_mid, ca.sign(v), ph, plant_p)
            f = required_force(xm - shift if nc else xm, v, a, force, plant_p)
        if nc:
            # the actuator's velocity is the reference's minus the creep's, and the creep's
            # rate depends on the voltage being solved for: c_i' = (g_i T u / K - c_i) / tau_i.
            # The damping term D c' is linear in u, so the inverse stays explicit (the inertia
            # of the creep, M c'', is four orders smaller on the thesis stage and left out)
            pc = ca.vertcat(*[self.p(p, k) for k in cr.param_names])
            g, tau = cr._split(pc)
            rate0, gain_rate = 0, 0
            for i in range(nc):
                rate0 = rate0 + c_m[i] / tau[i]
                gain_rate = gain_rate + g[i] * T / (K * tau[i])
            u = (f + D * rate0) / (T + D * gain_rate)
        else:
            u = voltage_for(f, plant_p)
        parts = [*win[1:], q_next]
        if nc:
            parts.append(cr.advance(c_m, u, u, pc, plant_p, h))
        state_next = ca.vertcat(*parts)
        return u, state_next, win[base]

    def _build(self, state, r, y, p):
        u, state_next, _ = self.inverse(state, r, p)
        return saturate(u, self.context.u_min_V, self.context.u_max_V), state_next


def set_point(host: Controller, state, r, p):
    """The set-point path of a feedback controller ``host`` inside its ``_build``.

    ``host.feedforward`` (an object with ``inverse``, or None) takes the first
    ``host.feedforward.n_state`` entries of ``state`` and its parameters as the host's ``ff_*``.

    Returns
    -------
    u_ff : casadi.SX or 0
        The unsaturated feedforward voltage, V (0 without a feedforward).
    ff_next : casadi.SX
        The feedforward's next state (empty without one).
    r_now : casadi.SX
        ``r(t_k)``, the reference aligned with the measurement, m (``r`` without a feedforward).
    """
    ff = host.feedforward
    if ff is None:
        return 0, ca.SX(0, 1), r
    p_ff = ca.vertcat(*[host.p(p, f"ff_{k}") for k in ff.param_names])
    return ff.inverse(state[:ff.n_state], r, p_ff)
