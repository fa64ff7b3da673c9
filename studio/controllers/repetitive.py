"""Plug-in repetitive control on top of a tracking controller (a periodic reference).

A repetitive controller (RC) learns the error of one reference period and corrects the next
one.  Here it is plugged into the *measurement* of a base tracking controller (by default the
inverse-model feedforward plus PID of :class:`~studio.controllers.pid.FeedForwardPID`): the base
receives ``y - w_k`` instead of ``y``, with the correction ``w`` (m) computed as

    ``w_k = sum_j q_j [w_{k-N+j} + k_rc e_{k-N+m+j}]``,   ``j = -L .. L``,

i.e. ``W(z) = Q(z) z^-N (W(z) + k_rc z^m E(z))``, where

- ``N = period / Ts`` is the period in samples (an integer),
- ``Q(z) = (a z^-1 + (1 - 2a) + a z)^L`` is a zero-phase low-pass (``L`` sections of the FIR
  ``[a, 1 - 2a, a]``; ``L = 0``: no filter, ``Q = 1``), realisable because the future samples it
  needs lie inside the period's memory,
- ``z^m`` is a phase lead of ``m`` samples (the loop's delay and lag),
- ``k_rc`` is the learning gain (dimensionless) and ``e_k = r(t_k) - y_k`` the error (m).

Since the base sees ``y - w``, the correction reaches the output through the base loop's
complementary sensitivity ``T = L/(1 + L)`` (``L = C_y P``, :mod:`studio.controllers.analysis`)
and the error obeys ``E = E_0 (1 - Q z^-N) / (1 - Q z^-N (1 - k_rc z^m T))``.  With a stable
base loop the RC loop is stable when (small-gain condition)

    ``|Q(e^jw) (1 - k_rc e^{jwm} T(e^jw))| < 1``  for every frequency,

and each period multiplies the error at a harmonic of the reference by that factor: the
error left is what ``Q`` cuts off.  :func:`rc_stability` checks the condition on every scenario,
:func:`tune_rc` picks ``k_rc``, ``m`` and ``L`` by simulation, :func:`memory_report` compares the
period memory with two targets' RAM.

State layout: ``[base state, reference buffer (P samples), w_{k-m} .. w_{k-1} (m samples),
delay line s_{k-N-L} .. s_{k-1} (N + L samples)]`` with ``s_i = w_{i-m} + k_rc e_i`` (one delay
line carries both the correction and the error), ``P`` the base's reference preview.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller
from studio.controllers.discrete import polymul
from studio.controllers.domains import NONNEGATIVE, POSITIVE, Integer
from studio.errors import DesignError

#: Largest period memory accepted (samples): 64 KiB of floats, a quarter of the C6713's L2 RAM.
MAX_DELAY_SAMPLES = 16384
#: Internal L2 RAM of the TMS320C6713, bytes (256 KB).
C6713_L2_BYTES = 256 * 1024
#: SRAM of a Cortex-M4F STM32F407, bytes (192 KB: 128 KB main + 64 KB core-coupled).
STM32F407_SRAM_BYTES = 192 * 1024
#: bytes per stored sample (single precision, as the target's generated C stores it)
BYTES_PER_FLOAT = 4

#: parameter names of the repetitive part
RC_PARAM_NAMES = ("rc_gain", "rc_q_a")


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


class RepetitiveController(Controller):
    """A plug-in repetitive controller on a base tracking controller.

    Parameters
    ----------
    context : ControlContext
        Loop data (``Ts_s`` in s, voltage limits in V, nominal model, delay).
    params : dict, optional
        ``rc_gain`` (learning gain ``k_rc``, dimensionless), ``rc_q_a`` (the weight ``a`` of
        the FIR ``[a, 1 - 2a, a]``, dimensionless, 0 .. 0.25) and the base controller's own
        parameters under their own names (``kp_V_per_m``, ``ti_s``, ``ff_M_kg``, ...).
    period_s : float
        The reference period, s; a whole number ``N`` of control periods.
    lead_samples : int
        Phase lead ``m`` in samples.
    q_sections : int
        Sections ``L`` of the zero-phase FIR (0: ``Q = 1``).
    base : Controller, optional
        The tracking controller the repetitive part is plugged into (default
        :func:`default_base`: inverse-model feedforward plus a PI whose integral gain is set by
        the stage's resonance).
    max_delay_samples : int
        Largest period memory accepted, samples.

    Raises
    ------
    DesignError
        Period not a whole number of samples or too long; ``m + L >= N``; parameter names of the
        base colliding with the repetitive part's.
    """

    name = "rc"
    option_domains = {"lead_samples": Integer(0, 64), "q_sections": Integer(0, 32),
                      "max_delay_samples": Integer(2, 1 << 20), "period_s": POSITIVE}

    def __init__(self, context: ControlContext, params: dict | None = None, *,
                 period_s: float | None = None, lead_samples: int = 2, q_sections: int = 1,
                 base: Controller | None = None,
                 max_delay_samples: int = MAX_DELAY_SAMPLES):
        self.period_s = period_s
        self.n_period = period_samples(period_s, context.Ts_s, max_delay_samples)
        self.lead_samples = int(lead_samples)
        self.q_sections = int(q_sections)
        if self.lead_samples < 0 or self.q_sections < 0:
            raise DesignError("rc: lead_samples and q_sections must be >= 0")
        if self.lead_samples + self.q_sections >= self.n_period:
            raise DesignError(
                f"rc: lead_samples + q_sections = {self.lead_samples + self.q_sections} must be "
                f"below the period of {self.n_period} samples")
        self.base = base if base is not None else default_base(context)
        clash = set(self.base.param_names) & set(RC_PARAM_NAMES)
        if clash:
            raise DesignError(f"rc: the base controller's parameters {sorted(clash)} collide "
                              "with the repetitive part's")
        self.preview_samples = int(self.base.preview_samples)
        super().__init__(context, params)

    # -- parameters ----------------------------------------------------------------------
    def default_params(self) -> dict:
        """``rc_gain = 0.5`` (half the error learned per period), ``rc_q_a = 0.25`` (the FIR
        ``[1, 2, 1]/4``, zero at the Nyquist frequency), then the base's parameters."""
        d = {"rc_gain": 0.5, "rc_q_a": 0.25}
        d.update(self.base.params)
        return d

    def tunable(self) -> dict:
        """``rc_gain`` in 0.05 .. 1.5 and ``rc_q_a`` in 0 .. 0.25; the base's bounds."""
        b = {"rc_gain": (0.05, 1.5), "rc_q_a": (0.0, 0.25)}
        b.update(self.base.tunable())
        return b

    def param_domains(self) -> dict:
        """``rc_gain > 0``, ``rc_q_a >= 0`` (at most 0.25 in :meth:`param_rules`), the base's."""
        d = {"rc_gain": POSITIVE, "rc_q_a": NONNEGATIVE}
        d.update(self.base.param_domains())
        return d

    def param_rules(self, values: dict) -> list[tuple[str, str]]:
        """``rc_q_a <= 0.25`` (beyond it ``|Q|`` exceeds 1 near the Nyquist frequency), and the
        base's own rules."""
        out = []
        if values["rc_q_a"] > 0.25:
            out.append(("rc_q_a", "must be <= 0.25 (else |Q| > 1 near the Nyquist frequency)"))
        own = {k: values[k] for k in self.base.param_names}
        return out + list(self.base.param_problems(own))

    # -- state ---------------------------------------------------------------------------
    @property
    def delay_length(self) -> int:
        """Samples in the delay line, ``N + L``."""
        return self.n_period + self.q_sections

    @property
    def n_state(self) -> int:
        return self.base.n_state + self.preview_samples + self.lead_samples + self.delay_length

    def slices(self) -> dict:
        """Where each part lives in the state: ``base``, ``reference``, ``lead``, ``delay``."""
        b = self.base.n_state
        r = b + self.preview_samples
        m = r + self.lead_samples
        return {"base": slice(0, b), "reference": slice(b, r), "lead": slice(r, m),
                "delay": slice(m, m + self.delay_length)}

    def init(self) -> np.ndarray:
        """The base at rest, the reference buffer at ``r(t_0) = 0``, no correction learned."""
        x = np.zeros(self.n_state)
        x[self.slices()["base"]] = np.asarray(self.base.init(), float).ravel()
        return x

    # -- the step --------------------------------------------------------------------------
    def _build(self, state, r, y, p):
        sl = self.slices()
        P, m, L = self.preview_samples, self.lead_samples, self.q_sections
        rbuf = state[sl["reference"]]
        lead = state[sl["lead"]]
        line = state[sl["delay"]]
        r_now = rbuf[0] if P else r
        g, a = self.p(p, "rc_gain"), self.p(p, "rc_q_a")
        q = q_taps(a, L)
        # line[i] = s_{k-N-L+i}: s_{k-N+m+j} is line[L + m + j]
        w = 0
        for j in range(-L, L + 1):
            w = w + q[j + L] * line[L + m + j]
        e = r_now - y
        s_k = (lead[0] if m else w) + g * e
        p_base = ca.vertcat(*[self.p(p, k) for k in self.base.param_names])
        u, base_next = self.base.function()(state[sl["base"]], r, y - w, p_base)
        parts = [base_next]
        if P:
            parts += [rbuf[1:], r]
        if m:
            parts += [lead[1:], w]
        parts += [line[1:], s_k]
        return u, ca.vertcat(*parts)

    def correction(self, state) -> float:
        """The correction ``w_k`` (m) the step with state ``state`` subtracts from ``y``."""
        line = np.asarray(state, float)[self.slices()["delay"]]
        q = q_taps(float(self.params["rc_q_a"]), self.q_sections)
        L, m = self.q_sections, self.lead_samples
        return float(sum(q[j + L] * line[L + m + j] for j in range(-L, L + 1)))


def resonance_pi_gains(linear, gain_margin: float = 3.0, kp_fraction: float = 0.02) -> dict:
    """A PI for a lightly damped stage: integral gain set by the resonance peak.

    An integral controller ``ki/s`` on ``G = g0 wn^2 / (s^2 + 2 zeta wn s + wn^2)`` crosses
    -180 deg at ``wn`` with ``|L| = ki g0 / (2 zeta wn)``; ``ki = 2 zeta wn / (g0 gm)`` gives the
    gain margin ``gm`` there.  The proportional gain is kept at ``kp_fraction / g0`` (a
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
    ki = 2.0 * linear.damping_ratio * linear.wn_rad_per_s / (g0 * gain_margin)
    kp = kp_fraction / g0
    return {"kp_V_per_m": kp, "ti_s": kp / ki, "td_s": 0.0}


def default_base(context: ControlContext) -> Controller:
    """Inverse-model feedforward plus the PI of :func:`resonance_pi_gains` (a
    :class:`~studio.controllers.pid.FeedForwardPID`)."""
    from studio.controllers.imc import linear_model
    from studio.controllers.pid import FeedForwardPID

    return FeedForwardPID(context, resonance_pi_gains(linear_model(context)))


def _base_T(base: Controller, scenario, f_Hz):
    from studio.controllers.analysis import loop_analysis

    la = loop_analysis(base, scenario, f_Hz=f_Hz)
    return la.T, la.stable


def rc_stability(controller: RepetitiveController, scenarios=None, *, f_Hz=None,
                 n_freq: int = 800, params: dict | None = None) -> dict:
    """The repetitive loop's small-gain condition on every scenario.

    Evaluates ``|Q(e^jw) (1 - k_rc e^{jwm} T_s(e^jw))|`` on a grid up to the Nyquist frequency,
    with ``T_s`` the base loop's complementary sensitivity on scenario ``s`` (its linear model
    from the scenario's overrides, linearised at rest by :func:`loop_analysis`).

    Parameters
    ----------
    controller : RepetitiveController
    scenarios : list of dict, optional
        Plant-parameter overrides (default: nominal only); hysteresis keys are ignored.
    f_Hz : array, optional
        Frequency grid, Hz (default: log grid of ``n_freq`` points).
    params : dict, optional
        Overrides of ``rc_gain`` and ``rc_q_a``.

    Returns
    -------
    dict
        ``stable`` (bool: every base loop stable and every maximum below 1), ``max_factor``
        (the worst maximum), ``per_scenario`` (list of maxima), ``f_worst_Hz``,
        ``base_stable`` (list of bool).
    """
    from studio.controllers.analysis import frequency_grid

    ctx = controller.context
    f = frequency_grid(ctx.Ts_s, n_freq, f_min_Hz=1.0) if f_Hz is None else np.asarray(f_Hz)
    vals = dict(controller.params, **(params or {}))
    k, a = float(vals["rc_gain"]), float(vals["rc_q_a"])
    m, L = controller.lead_samples, controller.q_sections
    Q = q_response(f, a, L, ctx.Ts_s)
    lead = np.exp(2j * np.pi * f * ctx.Ts_s * m)
    per, worst_f, base_ok = [], [], []
    cache = getattr(controller, "_T_cache", {})
    for s in scenarios or [{}]:
        key = tuple(sorted((s or {}).items())) + (len(f), float(f[0]), float(f[-1]))
        if key not in cache:
            cache[key] = _base_T(controller.base, s or None, f)
        T, ok = cache[key]
        mag = np.abs(Q * (1.0 - k * lead * T))
        i = int(np.argmax(mag))
        per.append(float(mag[i]))
        worst_f.append(float(f[i]))
        base_ok.append(bool(ok))
    controller._T_cache = cache
    j = int(np.argmax(per))
    return {"stable": bool(all(base_ok) and max(per) < 1.0), "max_factor": max(per),
            "per_scenario": per, "f_worst_Hz": worst_f[j], "base_stable": base_ok}


def memory_report(controller: RepetitiveController) -> dict:
    """The period memory against two targets' RAM, stored as 4-byte floats.

    Returns
    -------
    dict
        ``period_samples`` (N), ``delay_line_floats`` (N + L), ``state_floats`` (the whole
        controller state), ``delay_line_bytes``, ``state_bytes``, ``c6713_l2_bytes``,
        ``c6713_l2_fraction`` (state bytes over the TMS320C6713's 256 KB internal L2),
        ``stm32f407_sram_bytes``, ``stm32f407_sram_fraction`` (over the 192 KB of a Cortex-M4F
        STM32F407), ``fits_c6713_l2``, ``fits_stm32f407``.
    """
    n_line = controller.delay_length
    n_state = controller.n_state
    st = n_state * BYTES_PER_FLOAT
    return {
        "period_samples": controller.n_period,
        "delay_line_floats": n_line,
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


def steady_state_rms(result, n_period: int) -> np.ndarray:
    """RMS of the tracking error over the last ``n_period`` samples, per scenario, m."""
    e = np.atleast_2d(result.e_m)[:, -n_period:]
    return np.sqrt(np.mean(e ** 2, axis=1))


def tune_rc(problem, base: Controller | None = None, *, gains=(0.3, 0.6, 0.9, 1.2),
            leads=(0, 1, 2, 3, 4, 5, 6), sections=(1, 2, 4, 8), q_a: float = 0.25,
            scenarios=None, n_simulate: int = 6, harmonics: int = 15) -> dict:
    """Choose ``k_rc``, the lead ``m`` and the Q filter for the worst scenario of ``problem``.

    Every combination is checked with :func:`rc_stability` on every scenario; the admissible
    ones are ranked by the worst per-period factor ``|Q (1 - k e^{jwm} T)|`` over the reference's
    first ``harmonics`` harmonics (how fast they are learned, and how much of them ``Q`` lets
    through), and the ``n_simulate`` best are simulated with :func:`studio.simulate.simulate`.

    Parameters
    ----------
    problem : studio.problem.Problem
        A problem with a periodic reference.
    base : Controller, optional
        The base tracking controller (default :func:`default_base`).
    gains, leads, sections : sequences
        Candidates for ``rc_gain``, ``lead_samples`` and ``q_sections``.
    q_a : float
        The FIR weight ``rc_q_a`` (the number of sections sets the cutoff).
    scenarios : list of dict, optional
        Default ``problem.scenarios()``.
    n_simulate : int
        Candidates simulated.
    harmonics : int
        Harmonics of the reference in the ranking.

    Returns
    -------
    dict
        ``controller`` (the best RepetitiveController), ``params``, ``lead_samples``,
        ``q_sections``, ``q_cutoff_Hz``, ``worst_last_period_rms_m``,
        ``nominal_last_period_rms_m``, ``worst_rms_m`` and ``nominal_rms_m`` (whole horizon),
        ``stability`` (the :func:`rc_stability` dict), ``candidates`` (the simulated ones).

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
    f0 = 1.0 / period
    f_h = f0 * np.arange(1, harmonics + 1)
    f_h = f_h[f_h < 0.5 / ctx.Ts_s]
    ranked = []
    T_cache = {}
    for L in sections:
        for m in leads:
            rc = RepetitiveController(ctx, {"rc_q_a": q_a}, period_s=period, lead_samples=m,
                                      q_sections=L, base=base)
            rc._T_cache = T_cache
            for k in gains:
                st = rc_stability(rc, scen, params={"rc_gain": k})
                if not st["stable"]:
                    continue
                hv = rc_stability(rc, scen, f_Hz=f_h, params={"rc_gain": k})["max_factor"]
                ranked.append((hv, st["max_factor"], k, m, L))
    if not ranked:
        raise DesignError("rc: no gain, lead and Q filter among the candidates satisfies the "
                          "stability condition; stabilise the base loop or add Q sections")
    ranked.sort()
    sims = []
    for hv, mf, k, m, L in ranked[:n_simulate]:
        rc = RepetitiveController(ctx, {"rc_q_a": q_a, "rc_gain": k}, period_s=period,
                                  lead_samples=m, q_sections=L, base=base)
        res = simulate(problem, rc, scenarios=scen)
        last = steady_state_rms(res, rc.n_period)
        whole = np.sqrt(np.mean(res.e_m ** 2, axis=1))
        sims.append({"rc_gain": k, "lead_samples": m, "q_sections": L,
                     "harmonic_factor": hv, "max_factor": mf,
                     "worst_last_period_rms_m": float(np.max(last)),
                     "nominal_last_period_rms_m": float(last[0]),
                     "worst_rms_m": float(np.max(whole)), "nominal_rms_m": float(whole[0]),
                     "_rc": rc})
    best = min(sims, key=lambda c: c["worst_last_period_rms_m"])
    rc = best.pop("_rc")
    for c in sims:
        c.pop("_rc", None)
    return {"controller": rc, "params": dict(rc.params), "lead_samples": rc.lead_samples,
            "q_sections": rc.q_sections,
            "q_cutoff_Hz": q_cutoff_Hz(q_a, rc.q_sections, ctx.Ts_s),
            "worst_last_period_rms_m": best["worst_last_period_rms_m"],
            "nominal_last_period_rms_m": best["nominal_last_period_rms_m"],
            "worst_rms_m": best["worst_rms_m"], "nominal_rms_m": best["nominal_rms_m"],
            "stability": rc_stability(rc, scen), "candidates": sims}
