"""Plug-in repetitive control on top of a tracking controller (a periodic reference).

A repetitive controller (RC) learns the error of one reference period and corrects the next
one.  It is plugged into a base tracking controller (by default the inverse-model feedforward
plus the weak PI of :func:`default_base`).  The correction ``w`` (m) is

    ``w_k = sum_j q_j [w_{k-N+j} + k_rc sum_t c_t e_{k-N+j+t}]``,   ``j = -L .. L``,

i.e. ``W(z) = Q(z) z^-N (W(z) + k_rc C(z) E(z))``, where

- ``N = period / Ts`` is the period in samples (an integer),
- ``Q(z) = sum_j q_j z^j`` is a zero-phase low-pass of ``2 L + 1`` taps (``q_filter="sinc"``:
  a windowed sinc with the cutoff ``q_cutoff_Hz``, :func:`~studio.controllers.rc_filters.sinc_q_taps`;
  ``"binomial"``: ``(a z^-1 + (1 - 2a) + a z)^L`` with ``a = rc_q_a``; ``L = 0``: ``Q = 1``),
  realisable because the future samples it needs lie inside the period's memory,
- ``C(z) = sum_t c_t z^t`` is the learning filter (``learning="inverse"``: a non-causal FIR of
  taps ``t = m - n .. m + n`` fitted to ``1 / T`` of the nominal base loop in least squares
  weighted by ``|Q|^2``, :func:`~studio.controllers.rc_filters.fit_learning_filter`;
  ``"lead"``: the one tap ``z^m``, a phase lead of ``m`` samples),
- ``k_rc`` is the learning gain (dimensionless) and ``e_k = r(t_k) - y_k`` the error (m).

Where the correction enters (``inject``):

- ``"reference"`` (default): the base tracks ``r + w``, fed ``P`` samples ahead like its
  reference (the period memory holds ``w_{k+P}`` already), so the correction passes through the
  inverse-model feedforward as well as the feedback: ``T = z^P T_ry`` (``T_ry`` the base loop's
  reference-to-output response, :mod:`studio.controllers.analysis`), close to 1 up to a few kHz;
- ``"measurement"``: the base sees ``y - w`` instead of ``y``; ``T = L/(1 + L)`` (``L = C_y P``),
  the complementary sensitivity, small above the base loop's bandwidth.

Either way the error obeys ``E = E_0 (1 - Q z^-N) / (1 - Q z^-N (1 - k_rc C T))`` (``E_0`` the base
loop's own error).  With a stable base loop the RC loop is stable when (small-gain condition)

    ``|Q(e^jw) (1 - k_rc C(e^jw) T(e^jw))| < 1``  for every frequency,

and each period multiplies the error at a harmonic of the reference by that factor: the
error left is what ``Q`` cuts off (and the noise the learning repeats).  :func:`rc_stability`
checks the condition on every scenario, :func:`tune_rc` picks ``k_rc`` and the Q filter by
simulating to steady state (:func:`steady_state_run`), :func:`memory_report` compares the
memory with two targets' RAM.

State layout, with ``A`` the advance (``P`` for ``inject="reference"``, else 0) and
``t0 .. t1`` the learning filter's tap offsets: ``[base state, reference buffer (P samples),
w_{k+A-B} .. w_{k+A-1} (B = A + t1 samples), e_{k-E} .. e_{k-1} (E = t1 - t0 samples), delay
line s_{k-t1-D} .. s_{k-t1-1} (D = N + L - A - t1 samples)]`` with
``s_i = w_i + k_rc sum_t c_t e_{i+t}`` (one delay line carries both the correction and the
filtered error; ``s_i`` is formed at sample ``i + t1``, when its last error sample is known).

This module is long because the controller, its stability condition, its steady-state
measurement and its tuner share one design (the filters and their responses) and one layout.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller
from studio.controllers.discrete import polymul
from studio.controllers.domains import NONNEGATIVE, POSITIVE, Choice, Integer
from studio.controllers.rc_filters import (FIT_GRID_POINTS, fir_response, fit_learning_filter,
                                           half_power_Hz, sinc_q_taps)
from studio.errors import DesignError

#: Largest period memory accepted (samples): 64 KiB of floats, a quarter of the C6713's L2 RAM.
MAX_DELAY_SAMPLES = 16384
#: Internal L2 RAM of the TMS320C6713, bytes (256 KB).
C6713_L2_BYTES = 256 * 1024
#: SRAM of a Cortex-M4F STM32F407, bytes (192 KB: 128 KB main + 64 KB core-coupled).
STM32F407_SRAM_BYTES = 192 * 1024
#: bytes per stored sample (single precision, as the target's generated C stores it)
BYTES_PER_FLOAT = 4

#: parameter names of the repetitive part (``rc_q_a`` only with the binomial Q filter)
RC_PARAM_NAMES = ("rc_gain", "rc_q_a")
#: Default sinc Q cutoff as a fraction of the Nyquist frequency: the learning band ends where
#: the ZOH plant's response to a correction (``T``) has fallen too far to invert robustly.
DEFAULT_Q_CUTOFF_FRACTION = 0.6
#: Default half-length of the sinc Q filter, samples (33 taps: a transition band of about
#: ``3.3 / (2 L + 1)`` of the sampling rate with the Hamming window).
DEFAULT_SINC_SECTIONS = 16
#: Default half-width ``n`` of the learning FIR (``2 n + 1`` taps).
DEFAULT_LEARNING_TAPS = 8


def period_samples(period_s: float, Ts_s: float, max_samples: int = MAX_DELAY_SAMPLES) -> int:
    """The reference period as a whole number of control periods.

    Parameters
    ----------
    period_s : float
        Reference period, s.
    Ts_s : float
        Control period, s.
    max_samples : int
        Largest period memory accepted, samples.

    Returns
    -------
    int
        ``N = period_s / Ts_s``.

    Raises
    ------
    DesignError
        The period is not a positive whole number of samples (to 1e-6 of a sample), or ``N``
        exceeds ``max_samples``; the message names the fix.
    """
    if period_s is None or not math.isfinite(period_s) or period_s <= 0:
        raise DesignError("rc: a periodic reference is needed; pass period_s= (the reference "
                          "period in s) or use a periodic [reference] signal")
    n_float = period_s / Ts_s
    n = int(round(n_float))
    if n < 2 or abs(n_float - n) > 1e-6:
        lo, hi = max(math.floor(n_float), 1), math.ceil(n_float)
        raise DesignError(
            f"rc: the reference period {period_s:g} s is {n_float:.6g} control periods of "
            f"{Ts_s:g} s, not a whole number; use a reference frequency of {1 / (lo * Ts_s):.6g} "
            f"or {1 / (hi * Ts_s):.6g} Hz, or a control period that divides the period")
    if n > max_samples:
        raise DesignError(
            f"rc: the period memory would be {n} samples ({n * BYTES_PER_FLOAT / 1024:.0f} KiB "
            f"of floats), above max_delay_samples = {max_samples}; use a faster reference, a "
            f"longer control period, or raise max_delay_samples=")
    return n


def q_taps(a, sections: int) -> list:
    """Coefficients ``q_{-L} .. q_L`` of ``Q = (a z^-1 + (1 - 2a) + a z)^L`` (CasADi or float)."""
    out = [1.0]
    for _ in range(int(sections)):
        out = polymul(out, [a, 1 - 2 * a, a])
    return out


def q_response(f_Hz, a: float, sections: int, Ts_s: float) -> np.ndarray:
    """``Q(e^{j 2 pi f Ts})`` (real: the filter is zero-phase), dimensionless."""
    w = 2 * np.pi * np.asarray(f_Hz, float) * Ts_s
    return (1.0 - 2.0 * a + 2.0 * a * np.cos(w)) ** int(sections)


def q_cutoff_Hz(a: float, sections: int, Ts_s: float) -> float:
    """Frequency where ``|Q|`` falls to ``1/sqrt(2)``, Hz (inf for ``Q = 1``)."""
    if sections == 0 or a <= 0:
        return math.inf
    c = 1.0 - (1.0 - 2.0 ** (-0.5 / sections)) / (2.0 * a)
    if c < -1.0:
        return 0.5 / Ts_s
    return math.acos(c) / (2 * math.pi * Ts_s)


def default_q_cutoff_Hz(context: ControlContext,
                        fraction: float = DEFAULT_Q_CUTOFF_FRACTION) -> float:
    """The sinc Q cutoff: ``fraction`` of the Nyquist frequency, at most the nominal stage's
    resonance, Hz.

    Above the resonance the phase of ``T`` depends on exactly where the resonance lies, which
    the stage's variation and the hysteresis' stiffening move; learning there is learning on
    a model the loop cannot trust.
    """
    from studio.controllers.imc import linear_model

    f_Hz = fraction * 0.5 / context.Ts_s
    try:
        fn_Hz = linear_model(context).wn_rad_per_s / (2 * math.pi)
    except DesignError:
        return f_Hz
    return min(f_Hz, fn_Hz)


def _learning_offsets(learning: str, lead: int, half_width: int) -> tuple[int, int]:
    """Offsets ``t0, t1`` (samples) of the learning filter's first and last tap."""
    if learning == "lead":
        return lead, lead
    return lead - half_width, lead + half_width


class RepetitiveController(Controller):
    """A plug-in repetitive controller on a base tracking controller.

    Parameters
    ----------
    context : ControlContext
        Loop data (``Ts_s`` in s, voltage limits in V, nominal model, delay).
    params : dict, optional
        ``rc_gain`` (learning gain ``k_rc``, dimensionless), with ``q_filter="binomial"``
        ``rc_q_a`` (the weight ``a`` of the FIR ``[a, 1 - 2a, a]``, dimensionless, 0 .. 0.25),
        and the base controller's own parameters under their own names (``kp_V_per_m``,
        ``ti_s``, ``ff_M_kg``, ...).
    period_s : float
        The reference period, s; a whole number ``N`` of control periods.
    lead_samples : int, optional
        Centre ``m`` of the learning filter, samples (``learning="lead"``: its one tap, the
        phase lead; default 2 there, 0 for ``"inverse"``).
    q_sections : int, optional
        ``L``: the Q filter has ``2 L + 1`` taps (0: ``Q = 1``; default 1 for ``"binomial"``,
        :data:`DEFAULT_SINC_SECTIONS` for ``"sinc"``).
    q_filter : {"sinc", "binomial"}
        The Q filter's family (see the module docstring).
    q_cutoff_Hz : float, optional
        The sinc Q filter's cutoff, Hz (default :data:`DEFAULT_Q_CUTOFF_FRACTION` of the
        Nyquist frequency); ignored by ``"binomial"``.
    learning : {"inverse", "lead"}
        The learning filter: an FIR fitted to ``1 / T`` of the nominal base loop, or ``z^m``.
    learning_taps : int
        Half-width ``n`` of the inverse learning FIR (``2 n + 1`` taps around ``m``).
    inject : {"reference", "measurement"}
        Where the correction enters the base: added to its reference, or subtracted from ``y``.
    base : Controller, optional
        The tracking controller the repetitive part is plugged into (default
        :func:`default_base`).
    max_delay_samples : int
        Largest period memory accepted, samples.

    Raises
    ------
    DesignError
        Period not a whole number of samples or too long; the filters reaching beyond one
        period (``A + L + t1 >= N``) or a learning filter needing a correction not yet computed
        (``A + t1 < 0``); a Q cutoff at or above the Nyquist frequency; parameter names of the
        base colliding with the repetitive part's.

    Notes
    -----
    The inverse learning filter is fitted once, here, on the nominal linear model and the base
    parameters given now (:attr:`learning_filter` records it); a controller with other base
    parameters is a new controller.
    """

    name = "rc"
    option_domains = {"lead_samples": Integer(-64, 64, allow_none=True),
                      "q_sections": Integer(0, 64, allow_none=True),
                      "q_filter": Choice(("sinc", "binomial")), "q_cutoff_Hz": POSITIVE,
                      "learning": Choice(("inverse", "lead")), "learning_taps": Integer(0, 64),
                      "inject": Choice(("reference", "measurement")),
                      "max_delay_samples": Integer(2, 1 << 20), "period_s": POSITIVE}

    def __init__(self, context: ControlContext, params: dict | None = None, *,
                 period_s: float | None = None, lead_samples: int | None = None,
                 q_sections: int | None = None, q_filter: str = "sinc",
                 q_cutoff_Hz: float | None = None, learning: str = "inverse",
                 learning_taps: int = DEFAULT_LEARNING_TAPS, inject: str = "reference",
                 base: Controller | None = None, max_delay_samples: int = MAX_DELAY_SAMPLES):
        for opt, val in (("q_filter", q_filter), ("learning", learning), ("inject", inject)):
            bad = self.option_domains[opt].problem(val)
            if bad:
                raise DesignError(f"rc: {opt}: {bad}")
        self.period_s = period_s
        self.n_period = period_samples(period_s, context.Ts_s, max_delay_samples)
        self.q_filter, self.learning, self.inject = q_filter, learning, inject
        self.lead_samples = int((2 if learning == "lead" else 0) if lead_samples is None
                                else lead_samples)
        self.q_sections = int((1 if q_filter == "binomial" else DEFAULT_SINC_SECTIONS)
                              if q_sections is None else q_sections)
        self.learning_half_width = self.learning_taps = int(learning_taps)
        self.max_delay_samples = int(max_delay_samples)
        if self.q_sections < 0 or self.learning_half_width < 0:
            raise DesignError("rc: q_sections and learning_taps must be >= 0")
        if learning == "lead" and self.lead_samples < 0:
            raise DesignError("rc: lead_samples must be >= 0 with learning='lead'")
        self.base = base if base is not None else default_base(context)
        self.preview_samples = int(self.base.preview_samples)
        self.advance_samples = self.preview_samples if inject == "reference" else 0
        self.tap_offsets = _learning_offsets(learning, self.lead_samples,
                                             self.learning_half_width)
        self._check_span()
        clash = set(self.base.param_names) & set(RC_PARAM_NAMES)
        if clash:
            raise DesignError(f"rc: the base controller's parameters {sorted(clash)} collide "
                              "with the repetitive part's")
        nyquist_Hz = 0.5 / context.Ts_s
        self.q_cutoff_Hz = (default_q_cutoff_Hz(context) if q_cutoff_Hz is None
                            else float(q_cutoff_Hz))
        if q_filter == "sinc" and not 0 < self.q_cutoff_Hz < nyquist_Hz:
            raise DesignError(f"rc: q_cutoff_Hz = {self.q_cutoff_Hz:g} must lie between 0 and "
                              f"the Nyquist frequency {nyquist_Hz:g} Hz")
        super().__init__(context, params)
        self.learning_filter = self._design_learning_filter()

    def _check_span(self) -> None:
        """The filters must use stored samples of the previous period only."""
        A, L, (t0, t1) = self.advance_samples, self.q_sections, self.tap_offsets
        if A + t1 < 0:
            raise DesignError(f"rc: the learning filter's last tap ({t1} samples) must not lie "
                              f"before -{A} samples (the correction it needs is not computed "
                              "yet); raise lead_samples")
        if A + L + t1 >= self.n_period:
            raise DesignError(
                f"rc: advance + q_sections + last learning tap = {A + L + t1} must be below the "
                f"period of {self.n_period} samples; use fewer Q sections or learning taps")

    # -- parameters ----------------------------------------------------------------------
    def default_params(self) -> dict:
        """``rc_gain = 0.5`` (half the error learned per period), with the binomial Q
        ``rc_q_a = 0.25`` (the FIR ``[1, 2, 1]/4``, zero at the Nyquist frequency), then the
        base's parameters."""
        d = {"rc_gain": 0.5}
        if self.q_filter == "binomial":
            d["rc_q_a"] = 0.25
        d.update(self.base.params)
        return d

    def tunable(self) -> dict:
        """``rc_gain`` in 0.05 .. 1.5 (``rc_q_a`` in 0 .. 0.25); the base's bounds."""
        b = {"rc_gain": (0.05, 1.5)}
        if self.q_filter == "binomial":
            b["rc_q_a"] = (0.0, 0.25)
        b.update(self.base.tunable())
        return b

    def param_domains(self) -> dict:
        """``rc_gain > 0``, ``rc_q_a >= 0`` (at most 0.25 in :meth:`param_rules`), the base's."""
        d = {"rc_gain": POSITIVE}
        if self.q_filter == "binomial":
            d["rc_q_a"] = NONNEGATIVE
        d.update(self.base.param_domains())
        return d

    def param_rules(self, values: dict) -> list[tuple[str, str]]:
        """``rc_q_a <= 0.25`` (beyond it ``|Q|`` exceeds 1 near the Nyquist frequency), and the
        base's own rules."""
        out = []
        if self.q_filter == "binomial" and values["rc_q_a"] > 0.25:
            out.append(("rc_q_a", "must be <= 0.25 (else |Q| > 1 near the Nyquist frequency)"))
        own = {k: values[k] for k in self.base.param_names}
        return out + list(self.base.param_problems(own))

    def base_param_vector(self, params: dict | None = None) -> np.ndarray:
        """The base's parameter vector from this controller's parameters."""
        vals = dict(self.params, **(params or {}))
        return np.array([float(vals[k]) for k in self.base.param_names])

    # -- the filters ---------------------------------------------------------------------
    def q_taps(self, params: dict | None = None) -> np.ndarray:
        """``q_{-L} .. q_L`` (numbers), dimensionless."""
        if self.q_filter == "sinc":
            return sinc_q_taps(self.q_cutoff_Hz, self.q_sections, self.context.Ts_s)
        a = float(dict(self.params, **(params or {}))["rc_q_a"])
        return np.asarray(q_taps(a, self.q_sections), float)

    def q_response(self, f_Hz, params: dict | None = None) -> np.ndarray:
        """``Q(e^{j 2 pi f Ts})`` (real: zero phase), dimensionless."""
        L = self.q_sections
        return fir_response(self.q_taps(params), -L, f_Hz, self.context.Ts_s).real

    def learning_response(self, f_Hz) -> np.ndarray:
        """``C(e^{j 2 pi f Ts})`` of the learning filter (complex, dimensionless)."""
        return fir_response(self.learning_filter["taps"], self.tap_offsets[0], f_Hz,
                            self.context.Ts_s)

    def q_half_power_Hz(self, params: dict | None = None) -> float:
        """Where ``|Q|`` falls to ``1/sqrt(2)``, Hz (inf for ``Q = 1``)."""
        if self.q_sections == 0:
            return math.inf
        if self.q_filter == "binomial":
            a = float(dict(self.params, **(params or {}))["rc_q_a"])
            return q_cutoff_Hz(a, self.q_sections, self.context.Ts_s)
        return half_power_Hz(lambda f: self.q_response(f, params), self.context.Ts_s)

    def injection_T(self, scenario, f_Hz, params: dict | None = None) -> tuple:
        """``(T, base_stable)``: the path from the correction to the measured output on the
        linear model of ``scenario`` (None or {}: nominal), complex on ``f_Hz``."""
        return _injection_T(self.base, scenario or None, np.asarray(f_Hz, float), self.inject,
                            self.preview_samples, self.base_param_vector(params))

    def _design_learning_filter(self) -> dict:
        t0, t1 = self.tap_offsets
        if self.learning == "lead":
            return {"taps": np.ones(1), "offsets": (t0, t1), "fit": None}
        f = np.linspace(0.0, 0.5 / self.context.Ts_s, FIT_GRID_POINTS + 2)[1:-1]
        T, _ = self.injection_T(None, f)
        W = self.q_response(f) ** 2
        c = fit_learning_filter(T, f, self.context.Ts_s, t0, t1, weight=W)
        resid = np.abs(np.sqrt(W) * (1.0 - fir_response(c, t0, f, self.context.Ts_s) * T))
        return {"taps": c, "offsets": (t0, t1),
                "fit": {"max_weighted_residual": float(resid.max()),
                        "rms_weighted_residual": float(np.sqrt(np.mean(resid ** 2)))}}

    # -- state ---------------------------------------------------------------------------
    @property
    def correction_buffer_length(self) -> int:
        """Samples of past corrections kept, ``B = A + t1``."""
        return self.advance_samples + self.tap_offsets[1]

    @property
    def error_buffer_length(self) -> int:
        """Samples of past errors kept, ``E = t1 - t0``."""
        return self.tap_offsets[1] - self.tap_offsets[0]

    @property
    def delay_length(self) -> int:
        """Samples in the delay line, ``D = N + L - A - t1``."""
        return (self.n_period + self.q_sections - self.advance_samples - self.tap_offsets[1])

    @property
    def n_state(self) -> int:
        return (self.base.n_state + self.preview_samples + self.correction_buffer_length
                + self.error_buffer_length + self.delay_length)

    def slices(self) -> dict:
        """Where each part lives in the state: ``base``, ``reference``, ``correction``,
        ``error``, ``delay``."""
        edges = np.cumsum([0, self.base.n_state, self.preview_samples,
                           self.correction_buffer_length, self.error_buffer_length,
                           self.delay_length])
        names = ("base", "reference", "correction", "error", "delay")
        return {n: slice(int(edges[i]), int(edges[i + 1])) for i, n in enumerate(names)}

    def init(self) -> np.ndarray:
        """The base at rest, the reference buffer at ``r(t_0) = 0``, no correction learned."""
        x = np.zeros(self.n_state)
        x[self.slices()["base"]] = np.asarray(self.base.init(), float).ravel()
        return x

    # -- the step --------------------------------------------------------------------------
    def _q_expr(self, p) -> list:
        if self.q_filter == "sinc":
            return [float(v) for v in self.q_taps()]
        return q_taps(self.p(p, "rc_q_a"), self.q_sections)

    def _build(self, state, r, y, p):
        sl = self.slices()
        P, L = self.preview_samples, self.q_sections
        B, E = self.correction_buffer_length, self.error_buffer_length
        rbuf, wbuf = state[sl["reference"]], state[sl["correction"]]
        ebuf, line = state[sl["error"]], state[sl["delay"]]
        r_now = rbuf[0] if P else r
        g = self.p(p, "rc_gain")
        q = self._q_expr(p)
        # line[i] = s_{k-t1-D+i}: s_{k+A-N+j} is line[L + j]; w is w_{k+A}
        w = 0
        for j in range(-L, L + 1):
            w = w + q[j + L] * line[L + j]
        e = r_now - y
        # e_{k-E} .. e_k: the tap at offset t reads e_{k-t1+t}, entry t - t0
        errors = [ebuf[i] for i in range(E)] + [e]
        filtered = 0
        for i, c in enumerate(self.learning_filter["taps"]):
            filtered = filtered + float(c) * errors[i]
        s_k = (wbuf[0] if B else w) + g * filtered  # s_{k-t1} = w_{k-t1} + k (c * e)_{k-t1}
        p_base = ca.vertcat(*[self.p(p, k) for k in self.base.param_names])
        if self.inject == "reference":
            u, base_next = self.base.function()(state[sl["base"]], r + w, y, p_base)
        else:
            u, base_next = self.base.function()(state[sl["base"]], r, y - w, p_base)
        parts = [base_next]
        if P:
            parts += [rbuf[1:], r]
        if B:
            parts += [wbuf[1:], w]
        if E:
            parts += [ebuf[1:], e]
        parts += [line[1:], s_k]
        return u, ca.vertcat(*parts)

    def correction(self, state) -> float:
        """The correction (m) the step with state ``state`` applies: ``w_{k+A}``, added to the
        base's (previewed) reference or subtracted from ``y``."""
        line = np.asarray(state, float)[self.slices()["delay"]]
        q = self.q_taps()
        L = self.q_sections
        return float(sum(q[j + L] * line[L + j] for j in range(-L, L + 1)))


def resonance_pi_gains(linear, gain_margin: float = 3.0, kp_fraction: float = 0.02) -> dict:
    """A PI for a lightly damped stage: integral gain set by the resonance peak.

    An integral controller ``ki/s`` on ``G = g0 wn^2 / (s^2 + 2 zeta wn s + wn^2)`` crosses
    -180 deg at ``wn`` with ``|L| = ki g0 / (2 zeta wn)``; ``ki = 2 zeta wn / (g0 gm)`` gives the
    gain margin ``gm`` there (``zeta`` at most ``1/sqrt(2)``: a stage without a resonance peak
    is given the gains of one that just has none).  The proportional gain is kept at ``kp_fraction / g0`` (a
    proportional loop gain of ``kp_fraction``, ``kp_fraction / (2 zeta)`` at the peak).

    Parameters
    ----------
    linear : studio.models.plant.LinearParams
    gain_margin : float
        Target gain margin at the resonance (factor).
    kp_fraction : float
        Proportional loop gain at DC, dimensionless.

    Returns
    -------
    dict
        ``kp_V_per_m`` (V/m), ``ti_s`` (s), ``td_s = 0`` (s) for :class:`FeedForwardPID`.
    """
    g0 = linear.static_gain_m_per_V
    # the rule is the resonance's: on a stage without a resonance peak (damping ratio above
    # 1/sqrt(2)) the peak it budgets for is absent and 2 zeta wn would overstate the room
    zeta = min(linear.damping_ratio, 2 ** -0.5)
    ki = 2.0 * zeta * linear.wn_rad_per_s / (g0 * gain_margin)
    kp = kp_fraction / g0
    return {"kp_V_per_m": kp, "ti_s": kp / ki, "td_s": 0.0}


def default_base(context: ControlContext) -> Controller:
    """Inverse-model feedforward plus the PI of :func:`resonance_pi_gains` (a
    :class:`~studio.controllers.pid.FeedForwardPID`)."""
    from studio.controllers.imc import linear_model
    from studio.controllers.pid import FeedForwardPID

    return FeedForwardPID(context, resonance_pi_gains(linear_model(context)))


def _injection_T(base: Controller, scenario, f_Hz, inject: str, preview: int, p_base):
    """``(T, stable)`` of the base loop on ``scenario``: ``z^P T_ry`` or ``T`` (see the module
    docstring), complex on ``f_Hz``."""
    from studio.controllers.analysis import loop_analysis

    la = loop_analysis(base, scenario, f_Hz=f_Hz, p=p_base)
    if inject == "reference":
        # the base's reference input at sample k is r(t_{k+P}): z^P brings it to real time
        return la.T_ry * np.exp(2j * np.pi * f_Hz * base.context.Ts_s * preview), la.stable
    return la.T, la.stable


def stability_grid(Ts_s: float, n_freq: int = 800) -> np.ndarray:
    """A log grid from 1 Hz and a linear grid up to the Nyquist frequency, merged, Hz (the
    linear part resolves the ripple of a long Q filter near the Nyquist frequency)."""
    from studio.controllers.analysis import frequency_grid

    lin = np.linspace(0.0, 0.5 / Ts_s, n_freq + 1)[1:]
    return np.unique(np.concatenate([frequency_grid(Ts_s, n_freq, f_min_Hz=1.0), lin]))


def rc_factor(controller: RepetitiveController, scenario, f_Hz, params: dict | None = None):
    """``(Q (1 - k_rc C T_s), base_stable)`` on ``f_Hz``: the complex factor each period
    multiplies the error at ``f`` by, on the linear model of ``scenario``."""
    vals = dict(controller.params, **(params or {}))
    f = np.asarray(f_Hz, float)
    cache = getattr(controller, "_T_cache", None)
    if cache is None:
        cache = controller._T_cache = {}
    key = (tuple(sorted((scenario or {}).items())), controller.inject, len(f), float(f[0]),
           float(f[-1]), tuple(controller.base_param_vector(vals)))
    if key not in cache:
        cache[key] = controller.injection_T(scenario, f, vals)
    T, ok = cache[key]
    Q = controller.q_response(f, vals)
    C = controller.learning_response(f)
    return Q * (1.0 - float(vals["rc_gain"]) * C * T), ok


def rc_stability(controller: RepetitiveController, scenarios=None, *, f_Hz=None,
                 n_freq: int = 800, params: dict | None = None) -> dict:
    """The repetitive loop's small-gain condition on every scenario.

    Evaluates ``|Q(e^jw) (1 - k_rc C(e^jw) T_s(e^jw))|`` (:func:`rc_factor`) on a grid up to the
    Nyquist frequency, with ``T_s`` the path from the correction to the output on scenario
    ``s`` (its linear model from the scenario's overrides, linearised at rest by
    :func:`~studio.controllers.analysis.loop_analysis`).

    Parameters
    ----------
    controller : RepetitiveController
    scenarios : list of dict, optional
        Plant-parameter overrides (default: nominal only); hysteresis keys are ignored.
    f_Hz : array, optional
        Frequency grid, Hz (default :func:`stability_grid` with ``n_freq`` points each).
    params : dict, optional
        Overrides of ``rc_gain`` (and ``rc_q_a``).

    Returns
    -------
    dict
        ``stable`` (bool: every base loop stable and every maximum below 1), ``max_factor``
        (the worst maximum), ``per_scenario`` (list of maxima), ``f_worst_Hz``,
        ``base_stable`` (list of bool).
    """
    f = stability_grid(controller.context.Ts_s, n_freq) if f_Hz is None else np.asarray(f_Hz)
    per, worst_f, base_ok = [], [], []
    for s in scenarios or [{}]:
        fac, ok = rc_factor(controller, s, f, params)
        mag = np.abs(fac)
        i = int(np.argmax(mag))
        per.append(float(mag[i]))
        worst_f.append(float(f[i]))
        base_ok.append(bool(ok))
    j = int(np.argmax(per))
    return {"stable": bool(all(base_ok) and max(per) < 1.0), "max_factor": max(per),
            "per_scenario": per, "f_worst_Hz": worst_f[j], "base_stable": base_ok}


def memory_report(controller: RepetitiveController) -> dict:
    """The period memory against two targets' RAM, stored as 4-byte floats.

    Returns
    -------
    dict
        ``period_samples`` (N), ``delay_line_floats`` (D), ``correction_buffer_floats`` (B),
        ``error_buffer_floats`` (E), ``learning_taps`` and ``q_taps`` (constants of the
        filters, counted in ``constant_floats`` when they are not parameters),
        ``state_floats`` (the whole controller state), ``delay_line_bytes``, ``state_bytes``,
        ``c6713_l2_bytes``, ``c6713_l2_fraction`` (state bytes over the TMS320C6713's 256 KB
        internal L2), ``stm32f407_sram_bytes``, ``stm32f407_sram_fraction`` (over the 192 KB of
        a Cortex-M4F STM32F407), ``fits_c6713_l2``, ``fits_stm32f407``.
    """
    n_line = controller.delay_length
    n_state = controller.n_state
    st = n_state * BYTES_PER_FLOAT
    n_c = len(controller.learning_filter["taps"])
    n_q = 2 * controller.q_sections + 1
    return {
        "period_samples": controller.n_period,
        "delay_line_floats": n_line,
        "correction_buffer_floats": controller.correction_buffer_length,
        "error_buffer_floats": controller.error_buffer_length,
        "learning_taps": n_c,
        "q_taps": n_q,
        "constant_floats": n_c + (n_q if controller.q_filter == "sinc" else 0),
        "state_floats": n_state,
        "delay_line_bytes": n_line * BYTES_PER_FLOAT,
        "state_bytes": st,
        "c6713_l2_bytes": C6713_L2_BYTES,
        "c6713_l2_fraction": st / C6713_L2_BYTES,
        "stm32f407_sram_bytes": STM32F407_SRAM_BYTES,
        "stm32f407_sram_fraction": st / STM32F407_SRAM_BYTES,
        "fits_c6713_l2": st <= C6713_L2_BYTES,
        "fits_stm32f407": st <= STM32F407_SRAM_BYTES,
    }


# -- steady state ------------------------------------------------------------------------------
#: Settled: the worst per-period RMS of the last SETTLE_PERIODS periods within SETTLE_REL.
SETTLE_REL = 0.02
SETTLE_PERIODS = 3
#: Most periods simulated for a steady state, and most samples per scenario (memory: states
#: of every sample are kept).
MAX_STEADY_PERIODS = 160
MAX_STEADY_SAMPLES = 400_000
#: Residual of the initial error the first horizon is chosen to learn down to (factor).
LEARNED_FRACTION = 1e-3


def steady_state_rms(result, n_period: int) -> np.ndarray:
    """RMS of the tracking error over the last ``n_period`` samples, per scenario, m."""
    e = np.atleast_2d(result.e_m)[:, -n_period:]
    return np.sqrt(np.mean(e ** 2, axis=1))


def per_period_rms(result, n_period: int) -> np.ndarray:
    """RMS of ``x - r`` over each whole period ending at the last sample, m, ``(S, periods)``
    (the last column is :func:`steady_state_rms`)."""
    e = np.atleast_2d(result.x_m - result.r_m[None, :])
    n = e.shape[1] // n_period
    e = e[:, e.shape[1] - n * n_period:]
    return np.sqrt(np.mean(e.reshape(e.shape[0], n, n_period) ** 2, axis=2))


def extended_problem(problem, periods: int):
    """``problem`` with its reference running ``periods`` whole periods (same signal)."""
    period = problem.reference_period_s()
    ref = dataclasses.replace(problem.reference, duration_s=periods * period)
    return dataclasses.replace(problem, reference=ref)


def periods_to_learn(contraction: float, fraction: float = LEARNED_FRACTION) -> int:
    """Periods for the slowest learned harmonic (per-period factor ``contraction`` < 1) to fall
    to ``fraction`` of its initial size."""
    if not 0.0 < contraction < 1.0:
        return MAX_STEADY_PERIODS
    return int(math.ceil(math.log(fraction) / math.log(contraction)))


def settled_change(worst_per_period) -> float:
    """How far the curve is from settled, relative to its last value: the spread (max - min)
    over the last :data:`SETTLE_PERIODS` periods, or the rise of the last period above the best
    one after the first, whichever is larger (a loop that learned and then drifts away, a slow
    instability the linear condition missed, is not settled however flat its tail)."""
    c = np.asarray(worst_per_period, float)
    tail = c[-SETTLE_PERIODS:]
    if tail[-1] <= 0:
        return 0.0
    rise = (c[-1] - c[1:].min()) / c[-1] if len(c) > 1 else 0.0
    return float(max((tail.max() - tail.min()) / tail[-1], rise))


def harmonic_contraction(controller: RepetitiveController, scenarios, harmonics: int = 15,
                         params: dict | None = None) -> float:
    """Worst ``|Q (1 - k C T)|`` over the reference's first ``harmonics`` harmonics and the
    scenarios: how much of the error at those harmonics is left after each period."""
    f0 = 1.0 / controller.period_s
    f = f0 * np.arange(1, harmonics + 1)
    f = f[f < 0.5 / controller.context.Ts_s]
    return rc_stability(controller, scenarios, f_Hz=f, params=params)["max_factor"]


def steady_state_run(problem, controller: RepetitiveController, scenarios=None, *,
                     min_periods: int | None = None, max_periods: int = MAX_STEADY_PERIODS,
                     settle_rel: float = SETTLE_REL) -> dict:
    """Simulate ``controller`` on ``problem``'s reference extended until it has settled.

    The first horizon is the periods the slowest of the first 15 harmonics needs to be learned
    to :data:`LEARNED_FRACTION` (:func:`harmonic_contraction`, :func:`periods_to_learn`), plus
    :data:`SETTLE_PERIODS`, at least the problem's own horizon and 4 :data:`SETTLE_PERIODS`;
    it is doubled until the worst
    per-period RMS of the last :data:`SETTLE_PERIODS` periods spreads by less than
    ``settle_rel`` (:func:`settled_change`), up to ``max_periods`` (and
    :data:`MAX_STEADY_SAMPLES` samples).

    Parameters
    ----------
    problem : studio.problem.Problem
    controller : RepetitiveController
    scenarios : list of dict, optional
        Default ``problem.scenarios()``.
    min_periods : int, optional
        The first horizon, periods (default from the learning rate, above).
    max_periods : int
        Cap, periods.
    settle_rel : float
        Relative spread accepted as settled.

    Returns
    -------
    dict
        ``result`` (the SimResult of the last horizon), ``problem`` (its extended problem),
        ``periods``, ``settled`` (bool), ``settle_change``, ``per_period_worst_rms_m`` and
        ``per_period_nominal_rms_m`` (lists, m), ``steady_rms_m`` (last period, per scenario),
        ``steady_worst_rms_m``, ``steady_nominal_rms_m``, ``contraction``.
    """
    from studio.simulate import simulate

    scen = problem.scenarios() if scenarios is None else scenarios
    period = problem.reference_period_s()
    N = controller.n_period
    cap = max(2, min(int(max_periods), MAX_STEADY_SAMPLES // N))
    rho = harmonic_contraction(controller, scen)
    own = int(math.ceil(problem.reference.duration_s / period - 1e-9))
    n = min_periods or max(own, periods_to_learn(rho) + SETTLE_PERIODS, 4 * SETTLE_PERIODS)
    n = min(int(n), cap)
    while True:
        ext = extended_problem(problem, n)
        res = simulate(ext, controller, scenarios=scen)
        pp = per_period_rms(res, N)
        worst = pp.max(axis=0)
        change = settled_change(worst)
        if change < settle_rel or n >= cap:
            break
        n = min(2 * n, cap)
    return {"result": res, "problem": ext, "periods": int(pp.shape[1]),
            "settled": bool(change < settle_rel), "settle_change": change,
            "per_period_worst_rms_m": worst.tolist(), "per_period_nominal_rms_m": pp[0].tolist(),
            "steady_rms_m": pp[:, -1].tolist(), "steady_worst_rms_m": float(worst[-1]),
            "steady_nominal_rms_m": float(pp[0, -1]), "contraction": float(rho)}


def predicted_steady_rms(controller: RepetitiveController, scenarios, e0_m,
                         params: dict | None = None) -> np.ndarray:
    """The linear prediction of the steady-state RMS per scenario, m.

    ``e0_m`` (``(S, N)``) is one period of the base loop's own error per scenario; at every
    harmonic of the period the repetitive loop leaves ``E_0 (1 - Q) / (1 - Q (1 - k C T_s))``
    (the module docstring's equation at ``z^N = 1``), summed back by Parseval.
    """
    N = controller.n_period
    Ts = controller.context.Ts_s
    f = np.arange(N // 2 + 1) / (N * Ts)
    f[0] = 1e-3 / (N * Ts)  # the base's integrator makes T singular at exactly 0 Hz
    E0 = np.fft.rfft(np.atleast_2d(e0_m), axis=1)
    Q = controller.q_response(f, params)
    out = []
    for i, s in enumerate(scenarios):
        fac, _ = rc_factor(controller, s, f, params)
        E = E0[i] * (1.0 - Q) / (1.0 - fac)
        out.append(float(np.sqrt(np.mean(np.fft.irfft(E, n=N) ** 2))))
    return np.array(out)


def _candidate_grid(q_filter, learning, gains, leads, sections, cutoffs, q_a, ctx):
    """``(rc options, rc params)`` of every combination tune_rc looks at."""
    if leads is None:
        leads = (0, 1, 2, 3, 4, 5, 6) if learning == "lead" else (0,)
    if sections is None:
        sections = (1, 2, 4, 8) if q_filter == "binomial" else (DEFAULT_SINC_SECTIONS,)
    if q_filter == "binomial":
        cut_Hz = (None,)
    else:
        cut_Hz = tuple(sorted({default_q_cutoff_Hz(ctx, c)
                               for c in (cutoffs or (0.4, 0.5, 0.6, 0.7))}))
    out = []
    for L in sections:
        for fc in cut_Hz:
            for m in leads:
                opts = {"lead_samples": m, "q_sections": L, "q_filter": q_filter,
                        "learning": learning}
                if fc is not None:
                    opts["q_cutoff_Hz"] = fc
                out.append((opts, [dict({"rc_gain": k}, **({"rc_q_a": q_a} if fc is None
                                                             else {})) for k in gains]))
    return out


def tune_rc(problem, base: Controller | None = None, *, gains=(0.5, 0.75, 1.0), leads=None,
            sections=None, cutoffs=None, q_a: float = 0.25, q_filter: str = "sinc",
            learning: str = "inverse", inject: str = "reference", scenarios=None,
            n_simulate: int = 3, harmonics: int = 15) -> dict:
    """Choose ``k_rc`` and the Q filter for the worst scenario of ``problem``, in steady state.

    Every combination is checked with :func:`rc_stability` on every scenario; the admissible
    ones are ranked by their predicted worst steady-state RMS (:func:`predicted_steady_rms`
    from the base loop's own error over the problem's last period), and the ``n_simulate``
    best are simulated to steady state (:func:`steady_state_run`); the best measured worst
    steady state wins.

    Parameters
    ----------
    problem : studio.problem.Problem
        A problem with a periodic reference.
    base : Controller, optional
        The base tracking controller (default :func:`default_base`).
    gains : sequence of float
        Candidates for ``rc_gain``.
    leads, sections : sequences of int, optional
        Candidates for ``lead_samples`` and ``q_sections`` (defaults: ``(0,)`` and
        ``(DEFAULT_SINC_SECTIONS,)``; with ``learning="lead"`` 0 .. 6, with the binomial Q
        1, 2, 4, 8).
    cutoffs : sequence of float, optional
        Sinc Q cutoffs as fractions of the Nyquist frequency (default 0.4, 0.5, 0.6, 0.7), each
        at most the stage's resonance (:func:`default_q_cutoff_Hz`).
    q_a : float
        The binomial FIR weight ``rc_q_a``.
    q_filter, learning, inject : str
        The structure (see :class:`RepetitiveController`).
    scenarios : list of dict, optional
        Default ``problem.scenarios()``.
    n_simulate : int
        Candidates simulated to steady state.
    harmonics : int
        Harmonics of the reference in the reported learning rate.

    Returns
    -------
    dict
        ``controller`` (the best RepetitiveController), ``params``, ``lead_samples``,
        ``q_sections``, ``q_cutoff_Hz`` (where ``|Q|`` falls to ``1/sqrt(2)``),
        ``worst_last_period_rms_m`` and ``nominal_last_period_rms_m`` (the last period of the
        steady-state run, m), ``steady_periods``, ``steady_settled``,
        ``per_period_worst_rms_m``, ``predicted_steady_worst_rms_m``, ``worst_rms_m`` and
        ``nominal_rms_m`` (whole horizon of the problem itself), ``contraction`` (worst
        per-period factor over the first ``harmonics`` harmonics), ``stability`` (the
        :func:`rc_stability` dict), ``learning_filter``, ``candidates`` (the simulated ones)
        and ``steady_run`` (the :func:`steady_state_run` dict of the best: a SimResult and its
        extended problem, not JSON).

    Raises
    ------
    DesignError
        No combination satisfies the stability condition.
    """
    from studio.simulate import control_context, simulate

    ctx = control_context(problem)
    period = problem.reference_period_s()
    scen = problem.scenarios() if scenarios is None else scenarios
    base = base if base is not None else default_base(ctx)
    N = period_samples(period, ctx.Ts_s)
    base_run = simulate(problem, base, scenarios=scen)
    e0 = (base_run.r_m[None, :] - base_run.x_m)[:, -N:]
    ranked, T_cache = [], {}
    for opts, param_sets in _candidate_grid(q_filter, learning, gains, leads, sections,
                                            cutoffs, q_a, ctx):
        try:
            rc = RepetitiveController(ctx, param_sets[0], period_s=period, inject=inject,
                                      base=base, **opts)
        except DesignError:
            continue  # a filter longer than the period: not a candidate here
        rc._T_cache = T_cache
        for ps in param_sets:
            st = rc_stability(rc, scen, params=ps)
            if st["stable"]:
                pred = predicted_steady_rms(rc, scen, e0, ps)
                ranked.append((float(pred.max()), st["max_factor"], opts, ps))
    if not ranked:
        raise DesignError("rc: no gain and Q filter among the candidates satisfies the "
                          "stability condition on every scenario; stabilise the base loop, "
                          "lower the gains or the Q cutoff")
    ranked.sort(key=lambda c: (c[0], c[1]))
    sims = []
    for pred, mf, opts, ps in ranked[:n_simulate]:
        rc = RepetitiveController(ctx, ps, period_s=period, inject=inject, base=base, **opts)
        run = steady_state_run(problem, rc, scen)
        sims.append({**{k: v for k, v in opts.items()}, **ps,
                     "q_cutoff_Hz": rc.q_half_power_Hz(),
                     "q_design_cutoff_Hz": rc.q_cutoff_Hz if rc.q_filter == "sinc" else None,
                     "max_factor": mf,
                     "predicted_steady_worst_rms_m": pred,
                     "worst_last_period_rms_m": run["steady_worst_rms_m"],
                     "nominal_last_period_rms_m": run["steady_nominal_rms_m"],
                     "steady_periods": run["periods"], "steady_settled": run["settled"],
                     "_rc": rc, "_run": run})
    # an unsettled run (still learning at the cap, or drifting away) is never preferred
    best = min(sims, key=lambda c: (not c["steady_settled"], c["worst_last_period_rms_m"]))
    rc, run = best.pop("_rc"), best.pop("_run")
    for c in sims:
        c.pop("_rc", None)
        c.pop("_run", None)
    own = simulate(problem, rc, scenarios=scen)
    whole = np.sqrt(np.mean((own.x_m - own.r_m[None, :]) ** 2, axis=1))
    lf = rc.learning_filter
    return {"controller": rc, "params": dict(rc.params), "lead_samples": rc.lead_samples,
            "q_sections": rc.q_sections, "q_filter": rc.q_filter,
            "q_cutoff_Hz": rc.q_half_power_Hz(),
            "q_design_cutoff_Hz": rc.q_cutoff_Hz if rc.q_filter == "sinc" else None,
            "learning": rc.learning, "inject": rc.inject,
            "worst_last_period_rms_m": run["steady_worst_rms_m"],
            "nominal_last_period_rms_m": run["steady_nominal_rms_m"],
            "steady_periods": run["periods"], "steady_settled": run["settled"],
            "per_period_worst_rms_m": run["per_period_worst_rms_m"],
            "predicted_steady_worst_rms_m": best["predicted_steady_worst_rms_m"],
            "worst_rms_m": float(whole.max()), "nominal_rms_m": float(whole[0]),
            "contraction": harmonic_contraction(rc, scen, harmonics),
            "stability": rc_stability(rc, scen),
            "learning_filter": {"offsets": list(lf["offsets"]),
                                "taps": [float(c) for c in lf["taps"]], "fit": lf["fit"]},
            "candidates": sims, "steady_run": run}
