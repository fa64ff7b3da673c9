"""Internal model control (thesis eq. 28-38): classical, two-degree-of-freedom and modified IMC.

The nominal model is the linear stage ``Gm(s) = T / (M s^2 + D s + K)`` (u in V -> x in m).  It
has no right-half-plane zero and no dead time in continuous time, so all of it is invertible
(eq. 34: ``Gm+ = Gm``, ``Gm- = 1``) and the IMC controller is

    ``Q(s) = f(s) / Gm(s) = (M s^2 + D s + K) / (T (lambda s + 1)^n)``            (eq. 28-34)

with the low-pass filter ``f(s) = 1 / (lambda s + 1)^n``.  ``Q`` is proper only for ``n >= 2``
(the relative degree of ``Gm``): with ``n = 1`` its gain grows without bound with frequency (in
discrete time, through the bilinear map, it gets a pole at ``z = -1``: a control voltage that
alternates sign every sample), so ``n < 2`` is refused.

Discretisation
    The loop is sampled with a zero-order hold and ``delay_samples`` of computation delay.  The
    *internal model* is what the controller predicts the measurement to be, so it is the exact ZOH
    discretisation of ``Gm`` followed by the delay, ``Gm_d(z) = ZOH{Gm}(z) z^-d``
    (:meth:`studio.models.plant.LinearParams.zoh`).  The non-
    invertible part of the sampled loop (the delay, the ZOH's sampling zero) is not inverted.
    ``Q`` depends on the tuning parameter ``lambda_s``, which gradient-based tuning
    differentiates, so it is discretised *symbolically* with the bilinear (Tustin) map
    ``s = (2 / Ts) (z - 1) / (z + 1)``.  The map is applied to first-order sections
    ``(1 - s / p_i) / (lambda s + 1)`` (``p_i`` the plant poles; one second-order section if
    they are complex) and ``1 / (lambda s + 1)``, each realised in transposed direct form II: exactly ``c2d(Q, Ts, 'tustin')``, but with the
    n-fold filter pole split into well-conditioned one-pole sections (a single order-n
    polynomial would move a repeated pole by ``eps^(1/n)``, too much for single-precision C).

    ``Q(1) Gm_d(1) = (K / T) (T / K) = 1`` holds to rounding (Tustin and ZOH both keep the DC gain),
    so the equivalent feedback controller ``C = Q / (1 - Q Gm_d)`` has an exact integrator: no
    steady-state error for a constant reference or input disturbance with a perfect model.

Saturation
    The total voltage is clipped to ``[u_min_V, u_max_V]`` and the internal model is driven by
    the *applied* (clipped) voltage: the standard IMC anti-windup.  ``Q`` itself is stable and
    has no integrator, so nothing else can wind up.

Disturbance filter
    The hysteretic force acts at the plant input.  With the plain low-pass filter the response to
    an input disturbance is ``(1 - f) Gm``, which keeps the stage's slow pole ``p_slow``
    (-10 rad/s for the thesis stage: a 0.1 s tail, whatever lambda).  ``filter="slow-pole"``
    uses ``f(s) = (beta s + 1) / (lambda s + 1)^n`` with ``beta`` chosen so that ``1 - Q Gm``
    vanishes at that pole, which removes it from the disturbance response (it needs ``n >= 3`` to
    stay proper).  The continuous condition ``f(p_slow) = 1`` is not enough in the sampled loop:
    hold and delay shift the loop gain by ~``exp(-p_slow (d + 1/2) Ts)``, so ``beta`` (a symbolic
    function of lambda) is matched to the discrete loop (:func:`slow_pole_match`).  It costs some
    overshoot in the reference response, which is why :class:`IMC2DOF` applies it to the
    disturbance channel only.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.discrete import df2t_step, polymul, tustin
from studio.controllers.domains import Choice, Flag, Integer
from studio.errors import DesignError
from studio.models.plant import LinearParams

#: Filter shapes (see the module docstring).
FILTERS = ("lowpass", "slow-pole")
#: The largest filter order a parameters file may record: the tuner enumerates 2 to 4, and each
#: order adds a state and a filter section (a file asking for thousands would hang the build).
MAX_FILTER_ORDER = 8
#: a filter order in a parameters file (the minimum per shape is checked by the constructor)
ORDER = Integer(2, MAX_FILTER_ORDER)


def linear_model(context: ControlContext) -> LinearParams:
    """The nominal linear stage of ``context.plant_params``."""
    pp = context.plant_params
    try:
        return LinearParams(float(pp["M_kg"]), float(pp["D_Ns_per_m"]), float(pp["K_N_per_m"]),
                            float(pp["T_N_per_V"]))
    except KeyError as exc:
        raise DesignError(f"IMC needs the nominal model: plant_params lacks {exc.args[0]!r}") from None


def slow_pole_rad_per_s(lin: LinearParams) -> float:
    """The stage's slowest pole (real, negative) in rad/s, or NaN if the poles are complex."""
    p = lin.poles_rad_per_s
    return float(p[0].real) if abs(p[0].imag) < 1e-12 * abs(p[0]) else math.nan


def slow_pole_match(lin: LinearParams, Ts_s: float, delay_samples: int) -> tuple[float, float]:
    """What the sampled loop needs for the slow-pole filter to cancel the slow pole exactly.

    In continuous time ``f(p_slow) = 1`` makes ``1 - Q Gm`` vanish at the slow pole.  In the
    sampled loop ``Q_d Gm_d`` is not ``f``: the ZOH and the delay add about
    ``exp(-s (d + 1/2) Ts)`` (1.0015 at ``p_slow`` for the thesis stage at 10 kHz with one sample
    of delay, which leaves a fifth of the tail).  Writing ``Q_d Gm_d z^-d = f_d(z) g(z)`` with the
    Tustin filter ``f_d`` and ``g`` the rest, the slow-mode residue of the input-disturbance
    response vanishes when ``f_d(z_p) g(z_p) = 1`` at the ZOH pole ``z_p = exp(p_slow Ts)``.
    ``g`` has a removable near-cancellation there (the Tustin zero of ``Q`` against the ZOH pole,
    1e-10 apart at 10 kHz), evaluated here in factored form.

    Returns
    -------
    s_p : float
        ``z_p`` mapped back through the bilinear transform, rad/s (``f_d(z_p) = f(s_p)``).
    g_p : float
        ``g(z_p)`` (dimensionless, ~1).
    """
    M, D, K, T = lin.M_kg, lin.D_Ns_per_m, lin.K_N_per_m, lin.T_N_per_V
    c = 2.0 / Ts_s
    Ad, Bd, _ = lin.zoh(Ts_s)
    ev = np.linalg.eigvals(Ad).real
    zp, zf = float(np.max(ev)), float(np.min(ev))
    # Tustin image of M s^2 + D s + K, times (z + 1)^2: a (z - zq_slow)(z - zq_fast)
    nq = [M * c * c + D * c + K, 2.0 * K - 2.0 * M * c * c, M * c * c - D * c + K]
    zq = np.roots(nq).real
    zq_fast = float(zq[np.argmax(np.abs(zq - zp))])
    # ZOH numerator C adj(zI - Ad) B for C = [1, 0]
    nd = (zp - Ad[1, 1]) * Bd[0] + Ad[0, 1] * Bd[1]
    g = nq[0] * (zp - zq_fast) * nd * zp ** (-int(delay_samples)) / (T * (zp + 1.0) ** 2 * (zp - zf))
    return c * (zp - 1.0) / (zp + 1.0), float(g)


def slow_pole_beta(lam, n: int, s_p: float, g_p: float = 1.0):
    """Lead time constant ``beta`` (s) of ``f = (beta s + 1) / (lambda s + 1)^n`` such that
    ``f(s_p) g_p = 1`` (``g_p = 1``, ``s_p = p_slow``: the continuous-time condition)."""
    pw = 1.0
    for _ in range(n):  # repeated products, not pow(): exact and cheap in generated C
        pw = pw * (lam * s_p + 1.0)
    return (pw / g_p - 1.0) / s_p


def q_sections(lin: LinearParams, lam, n: int, beta=None):
    """``Q(s) = f(s) / Gm(s)`` as a cascade of continuous first- or second-order sections.

    Parameters
    ----------
    lin : LinearParams
        Nominal stage.
    lam : float or casadi.SX
        Filter time constant lambda, s.
    n : int
        Filter order.
    beta : float or casadi.SX, optional
        Lead time constant of the slow-pole filter ``(beta s + 1) / (lambda s + 1)^n``, s
        (None: the low-pass ``1 / (lambda s + 1)^n``).

    Returns
    -------
    list of (num, den)
        Polynomial coefficients in ``s`` (highest power first); their product is ``Q(s)`` in V/m.
    """
    M, D, K, T = lin.M_kg, lin.D_Ns_per_m, lin.K_N_per_m, lin.T_N_per_V
    pole = [lam, 1.0]
    p = lin.poles_rad_per_s
    real = bool(np.all(np.abs(p.imag) <= 1e-12 * np.abs(p)))
    if real:
        # M s^2 + D s + K = K (1 - s/p1)(1 - s/p2); the DC gain K/T goes in the first section so
        # every section state is in volts.
        secs = [([-K / T / p[0].real, K / T], pole), ([-1.0 / p[1].real, 1.0], pole)]
    else:
        secs = [([M / T, D / T, K / T], polymul(pole, pole))]
    used = 2
    if beta is not None:
        secs.append(([beta, 1.0], pole))
        used = 3
    secs += [([1.0], pole)] * (n - used)
    return secs


def _min_order(filter: str) -> int:
    return 3 if filter == "slow-pole" else 2


def _check_design(who: str, n, filter: str, lin: LinearParams, opt: str = "filter_order"):
    if filter not in FILTERS:
        raise DesignError(f"{who}: unknown filter '{filter}'; use one of {list(FILTERS)}")
    if int(n) != n:
        raise DesignError(f"{who}: {opt} must be an integer, got {n!r}")
    need = _min_order(filter)
    if n < need:
        why = ("the model has relative degree 2" if filter == "lowpass"
               else "the slow-pole filter adds a zero to a model of relative degree 2")
        raise DesignError(
            f"{who}: {opt}={n} makes Q = f/Gm improper ({why}: its gain grows without bound with "
            f"frequency); use {opt} >= {need}"
        )
    if filter == "slow-pole" and not math.isfinite(slow_pole_rad_per_s(lin)):
        raise DesignError(f"{who}: filter='slow-pole' needs real plant poles; use filter='lowpass'")


class _ModelBased(Controller):
    """Shared machinery: the nominal model, its ZOH internal model and the symbolic Q chain."""

    def _setup_model(self):
        self.linear = linear_model(self.context)
        self.delay_samples = int(self.context.delay_samples)
        self._Ad, self._Bd, self._Cd = self.linear.zoh(self.context.Ts_s)

    def default_lambda_s(self) -> float:
        """Default filter time constant: 10 control periods (s), i.e. a closed-loop bandwidth
        about fs / 60, far enough below Nyquist that the bilinear map barely warps the filter."""
        return 10.0 * self.context.Ts_s

    def lambda_bounds(self) -> tuple[float, float]:
        """``lambda`` from half a period (below it the bilinear filter pole turns negative: a
        sign-alternating mode) to 1 s (ten times slower than the stage's own slow pole)."""
        return 0.5 * self.context.Ts_s, 1.0

    # internal model: ym_k = Cd xm_k; xm_{k+1} = Ad xm_k + Bd u_{k-d}; buffer of d inputs
    def _model_step(self, xm, buf, u_in):
        d = self.delay_samples
        u_del = buf[0] if d else u_in
        Ad, Bd = self._Ad, self._Bd
        xm_next = ca.vertcat(Ad[0, 0] * xm[0] + Ad[0, 1] * xm[1] + Bd[0] * u_del,
                             Ad[1, 0] * xm[0] + Ad[1, 1] * xm[1] + Bd[1] * u_del)
        # element list, not buf[1:]: a one-element SX slices to 1x0, which vertcat miscounts
        buf_next = ca.vertcat(*[buf[j] for j in range(1, d)], u_in) if d else ca.SX(0, 1)
        return xm_next, buf_next

    def _model_output(self, xm):
        return float(self._Cd[0]) * xm[0] + float(self._Cd[1]) * xm[1]

    def beta_s(self, lam, n: int):
        """Lead time constant of the slow-pole filter for ``lambda = lam`` (s; symbolic or float),
        matched to the sampled loop (:func:`slow_pole_match`)."""
        s_p, g_p = slow_pole_match(self.linear, self.context.Ts_s, self.delay_samples)
        return slow_pole_beta(lam, n, s_p, g_p)

    def _q_step(self, e, s, lam, n, filter):
        """One step of the discretised ``Q`` on the input ``e`` (m); returns ``(v_V, s_next)``."""
        out, k, nxt = e, 0, []
        beta = self.beta_s(lam, n) if filter == "slow-pole" else None
        for num, den in q_sections(self.linear, lam, n, beta):
            b, a = tustin(num, den, self.context.Ts_s)
            m = len(a) - 1
            out, sn = df2t_step(b, a, out, [s[k + i] for i in range(m)])
            nxt += sn
            k += m
        return out, (ca.vertcat(*nxt) if nxt else ca.SX(0, 1))


class IMC(_ModelBased):
    """Internal model control ``u = Q (r - (y - ym))``, ``ym = Gm_d u`` (thesis eq. 28-36).

    Parameters
    ----------
    context : ControlContext
        Loop context: ``Ts_s`` (s), voltage limits (V), the nominal ``plant_params`` (M, D, K, T
        in SI units) and ``delay_samples``.
    params : dict, optional
        Overrides of :meth:`default_params`:

        - ``lambda_s`` (s, default ``10 Ts``): filter time constant; bounds
          ``[Ts/2, 1]``.  The nominal complementary sensitivity is ``f(s)`` (sampled, with the
          loop's delay), so lambda sets the closed-loop bandwidth, about ``1 / lambda`` rad/s.

        With a feedforward its parameters follow, prefixed ``ff_``.
    filter_order : int
        ``n`` in ``f(s) = 1 / (lambda s + 1)^n``; at least 2 (3 with ``filter="slow-pole"``),
        else :class:`~studio.errors.DesignError` (improper controller).
    feedforward : Controller, optional
        A feedforward controller (e.g. the inverse Dahl plant).  The IMC then corrects its
        residual: ``u = sat(u_ff + u_imc)``, the internal model is driven by
        ``u_imc = u - u_ff`` only (the applied, clipped share), and ``Q`` acts on
        ``-(y - r_k - ym)``, i.e. it rejects whatever makes the measurement differ from the
        reference ``r_k = r(t_k)`` that the feedforward alone would reach (so the feedforward
        must aim at ``x(t_k) = r(t_k)``, delay and hold compensated, as
        :class:`~studio.controllers.feedforward.FeedForward` does).  Its state comes first and
        its preview is inherited.  ``r_k`` and the unclipped ``u_ff`` come from the
        feedforward's ``inverse(state, r, p) -> (u_ff, state_next, r_k)`` when it has one;
        otherwise its (clipped) step output is used and the reference is delayed internally by
        ``preview_samples``.
    filter : {"lowpass", "slow-pole"}
        Filter shape (module docstring); ``"slow-pole"`` suits the feedforward residual loop,
        which has no set-point transient to overshoot.

    Notes
    -----
    State layout: ``[feedforward state, reference delay line (only for a feedforward without
    ``inverse``: preview_samples), Q sections (n),
    internal model x_m and v_m_per_s (2), model input delay line (delay_samples, V)]``.
    The delay lines start at 0 (plant at rest, reference starting at 0).
    """

    name = "imc"
    option_domains = {"filter_order": ORDER, "filter": Choice(FILTERS)}

    def __init__(self, context: ControlContext, params: dict | None = None, filter_order: int = 2,
                 feedforward: Controller | None = None, filter: str = "lowpass"):
        self.linear = linear_model(context)
        _check_design(self.name, filter_order, filter, self.linear)
        # Set before the base constructor, which calls default_params().
        self.filter_order = int(filter_order)
        self.filter = filter
        self.feedforward = feedforward
        self.preview_samples = feedforward.preview_samples if feedforward is not None else 0
        super().__init__(context, params)
        self._setup_model()

    def default_params(self) -> dict:
        d = {"lambda_s": self.default_lambda_s()}
        if self.feedforward is not None:
            d.update({f"ff_{k}": v for k, v in self.feedforward.params.items()})
        return d

    def tunable(self) -> dict:
        b = {"lambda_s": self.lambda_bounds()}
        if self.feedforward is not None:
            b.update({f"ff_{k}": v for k, v in self.feedforward.tunable().items()})
        return b

    @property
    def n_state(self) -> int:
        n_ff = self.feedforward.n_state if self.feedforward is not None else 0
        return n_ff + self._own_delay_line + self.filter_order + 2 + int(self.context.delay_samples)

    def init(self) -> np.ndarray:
        ff = self.feedforward.init() if self.feedforward is not None else np.zeros(0)
        rest = self.n_state - len(np.ravel(ff))
        return np.concatenate([np.asarray(ff, float).ravel(), np.zeros(rest)])

    @property
    def _own_delay_line(self) -> int:
        """Reference samples this controller buffers itself: none when the feedforward exposes
        ``inverse(state, r, p) -> (u_ff, state_next, r_now)`` (it already holds ``r(t_k)``)."""
        ff = self.feedforward
        return 0 if ff is None or hasattr(ff, "inverse") else self.preview_samples

    def _build(self, state, r, y, p):
        ctx = self.context
        ff = self.feedforward
        n_ff = ff.n_state if ff is not None else 0
        P, n, d = self._own_delay_line, self.filter_order, self.delay_samples
        x_ff = state[:n_ff] if n_ff else ca.SX(0, 1)
        r_now = r
        if ff is not None:
            names = ff.param_names
            p_ff = ca.vertcat(*[self.p(p, f"ff_{k}") for k in names]) if names else ca.SX(0, 1)
            if hasattr(ff, "inverse"):
                # the unclipped inverse: only the total voltage is clipped, once
                u_ff, x_ff_next, r_now = ff.inverse(x_ff, r, p_ff)
            else:
                u_ff, x_ff_next = ff.function()(x_ff, r, y, p_ff)
        else:
            u_ff, x_ff_next = 0.0, ca.SX(0, 1)
        i = n_ff
        rbuf = state[i:i + P]
        if P:
            # with preview, r is P samples ahead; the residual needs r(t_k)
            r_now = rbuf[0]
        rbuf_next = ca.vertcat(*[rbuf[j] for j in range(1, P)], r) if P else ca.SX(0, 1)
        i += P
        sq = state[i:i + n]
        i += n
        xm = state[i:i + 2]
        mbuf = state[i + 2:i + 2 + d]
        ym = self._model_output(xm)
        # Without feedforward this is r - (y - ym); with it, -(y - r_k - ym): the same expression,
        # only the model input differs (total voltage vs the IMC's own share).
        e = r_now - y + ym
        v, sq_next = self._q_step(e, sq, self.p(p, "lambda_s"), n, self.filter)
        u = saturate(u_ff + v, ctx.u_min_V, ctx.u_max_V)
        xm_next, mbuf_next = self._model_step(xm, mbuf, u - u_ff)
        return u, ca.vertcat(x_ff_next, rbuf_next, sq_next, xm_next, mbuf_next)


class FeedforwardIMC(IMC):
    """Two-degree-of-freedom IMC whose set-point path is the inverse-Dahl feedforward.

    The reference of a nanopositioning scan is known ahead, so the set-point "filter" of a 2-DOF
    IMC need not lag: the set-point path is the exact model inverse with preview
    (:class:`studio.controllers.feedforward.FeedForward`, thesis eq. 26), and the IMC loop with
    its own filter ``1/(lambda s + 1)^n`` only rejects what the feedforward leaves (model error,
    the hysteresis the model misses, noise).  This is :class:`IMC` with ``feedforward`` given;
    :class:`IMC2DOF` is the classical form with a low-pass set-point filter.

    Parameters
    ----------
    context : ControlContext
    params : dict, optional
        ``lambda_s`` (s) and the feedforward's model parameters ``ff_*``.
    filter_order : int
        Disturbance filter order ``n >= 2``.
    filter : {"lowpass", "slow-pole"}
    """

    name = "imc2dof"

    def __init__(self, context: ControlContext, params: dict | None = None, filter_order: int = 2,
                 filter: str = "lowpass"):
        from studio.controllers.feedforward import FeedForward

        super().__init__(context, params, filter_order=filter_order,
                         feedforward=FeedForward(context), filter=filter)


class IMC2DOF(_ModelBased):
    """Two-degree-of-freedom IMC: ``u = Q_r r - Q_d (y - ym)``, ``ym = Gm_d u``.

    With a perfect model ``y = Gm Q_r r + (1 - Gm Q_d) d``: the set-point filter
    ``f_r = 1 / (lambda_r s + 1)^n_r`` shapes tracking, the disturbance filter ``f_d`` (order
    ``n_d``) shapes rejection and robustness, independently.

    Parameters
    ----------
    context : ControlContext
        Loop context (see :class:`IMC`).
    params : dict, optional
        - ``lambda_r_s`` (s, default ``10 Ts``, bounds ``[Ts/2, 1]``): set-point filter time
          constant;
        - ``lambda_d_s`` (s, default ``10 Ts``, same bounds): disturbance filter time constant.
    setpoint_order : int
        ``n_r >= 2``.
    disturbance_order : int
        ``n_d >= 2`` (``>= 3`` with ``disturbance_filter="slow-pole"``).
    disturbance_filter : {"lowpass", "slow-pole"}
        Shape of ``f_d`` (module docstring).  ``"slow-pole"`` rejects an input disturbance
        (the hysteretic force) without the stage's 0.1 s tail and leaves tracking untouched.

    Notes
    -----
    State layout: ``[Q_r sections (n_r), Q_d sections (n_d), internal model (2), model input
    delay line (delay_samples)]``.  The internal model is driven by the applied (clipped) voltage.
    """

    name = "imc2dof-filter"
    #: ``filter_order`` sets both orders (:func:`studio.controllers.registry.make_controller`)
    option_domains = {"filter_order": ORDER, "setpoint_order": ORDER, "disturbance_order": ORDER,
                      "disturbance_filter": Choice(FILTERS)}

    def __init__(self, context: ControlContext, params: dict | None = None,
                 setpoint_order: int = 2, disturbance_order: int = 2,
                 disturbance_filter: str = "lowpass"):
        self.linear = linear_model(context)
        _check_design(self.name, setpoint_order, "lowpass", self.linear, "setpoint_order")
        _check_design(self.name, disturbance_order, disturbance_filter, self.linear,
                      "disturbance_order")
        self.setpoint_order = int(setpoint_order)
        self.disturbance_order = int(disturbance_order)
        self.disturbance_filter = disturbance_filter
        super().__init__(context, params)
        self._setup_model()

    def default_params(self) -> dict:
        lam = self.default_lambda_s()
        return {"lambda_r_s": lam, "lambda_d_s": lam}

    def tunable(self) -> dict:
        return {"lambda_r_s": self.lambda_bounds(), "lambda_d_s": self.lambda_bounds()}

    @property
    def n_state(self) -> int:
        return self.setpoint_order + self.disturbance_order + 2 + int(self.context.delay_samples)

    def _build(self, state, r, y, p):
        ctx = self.context
        nr, nd, d = self.setpoint_order, self.disturbance_order, self.delay_samples
        sr, sd = state[:nr], state[nr:nr + nd]
        xm, mbuf = state[nr + nd:nr + nd + 2], state[nr + nd + 2:nr + nd + 2 + d]
        ym = self._model_output(xm)
        vr, sr_next = self._q_step(r, sr, self.p(p, "lambda_r_s"), nr, "lowpass")
        vd, sd_next = self._q_step(y - ym, sd, self.p(p, "lambda_d_s"), nd, self.disturbance_filter)
        u = saturate(vr - vd, ctx.u_min_V, ctx.u_max_V)
        xm_next, mbuf_next = self._model_step(xm, mbuf, u)
        return u, ca.vertcat(sr_next, sd_next, xm_next, mbuf_next)


class ModifiedIMC(_ModelBased):
    """Modified IMC (thesis eq. 37-38): ``C'(s) = C(s) / (1 + C(s) Gm(s))`` in the IMC loop.

    The thesis replaces the IMC controller ``C = Q`` by its negative-feedback loop with the model,
    ``C' = Q / (1 + Q Gm_d)``, inside the usual IMC structure ``u = C' (k r - (y - ym))``,
    ``ym = Gm_d u``, and doubles the reference (``k = 2``) because, with a perfect model, the
    output is half of it.

    What the structure is
        The classical-feedback equivalent of an IMC controller ``C'`` is ``C' / (1 - C' Gm)``;
        with ``C' = Q / (1 + Q Gm)`` that is exactly ``Q``.  (Reading eq. 37-38 the other way, with
        ``C`` the classical equivalent ``Q / (1 - Q Gm)`` of the plain IMC, gives
        ``C' = C / (1 + C Gm) = Q`` again.)  So the modified IMC *is* unity feedback
        ``u = Q (k r - y)`` with ``Q = f / Gm``: the model's inner loop and the internal model
        cancel.  The loop gain is ``L = Q G`` (``= f`` for a perfect model), hence
        ``S = 1 / (1 + f)`` and ``T = f / (1 + f)``, ``T(0) = 1/2``: the half output of eq. 38.

    What that implies (measured in the tests)
        - no integral action: ``S(0) = 1/2`` instead of 0, so a constant input disturbance
          ``d`` (the hysteretic force ``Fh / T`` in V) leaves ``G(0) d / 2`` of error, where the
          IMC leaves none;
        - the doubled reference makes tracking depend on the model's DC gain: with
          ``G(0) = (1 + delta) Gm(0)`` the output is ``2 (1 + delta) / (2 + delta) r``, i.e. a
          relative error ``~ delta / 2`` (1 % for a 2 % stiffness error, 1 um on 100 um), where the
          IMC has ``T(0) = 1`` for any ``delta``;
        - measurement noise reaches the output through ``T``, halved at low frequency, but the
          reference is doubled, so the signal-to-noise ratio of the output is that of unity
          feedback with the same ``Q``; nothing is "removed".
        The perfect tracking claimed by eq. 38 holds only for an exact *linear* model.  On the
        benchmark of ``problems/thesis.toml`` (hysteresis in the plant, not in ``Gm``) the
        halved rejection of the hysteretic force leaves about 1.0e-6 m RMS (1.5e-6 m under the
        +-2 % variations), not the thesis' 1.36e-8 m; the IMC with the same lambda does better.

    Parameters
    ----------
    context : ControlContext
        Loop context (see :class:`IMC`).
    params : dict, optional
        ``lambda_s`` (s, default ``10 Ts``, bounds ``[Ts/2, 1]``): filter time constant of ``Q``.
    filter_order : int
        ``n >= 2``.
    double_reference : bool
        Feed ``2 r`` (the thesis' practice, default) or ``r``.

    Notes
    -----
    Realisation: ``u = sat(Q (k r - y))``, the reduced form above (``n`` states instead of
    ``n + 2 (2 + d)``).  ``Q`` is stable and has no integrator, so clipping winds nothing up.  The
    literal structure (an inner model copy driven by the unclipped voltage, the IMC's copy by the
    clipped one) differs from it only while the voltage is clipped, and recovers no better: after a
    50 um reference step that saturates the amplifier both leave about 0.6 % of error at 0.5 s,
    because ``Q`` cancels the stage's slow pole and clipping acts as an input disturbance, which
    decays with that pole (0.1 s) in either form.
    State layout: ``[Q sections (n)]``.
    """

    name = "mimc"
    option_domains = {"filter_order": ORDER, "double_reference": Flag()}

    def __init__(self, context: ControlContext, params: dict | None = None, filter_order: int = 2,
                 double_reference: bool = True):
        self.linear = linear_model(context)
        _check_design(self.name, filter_order, "lowpass", self.linear)
        self.filter_order = int(filter_order)
        self.double_reference = bool(double_reference)
        super().__init__(context, params)
        self._setup_model()

    @property
    def reference_gain(self) -> float:
        """``k``: 2 with the doubled reference, else 1."""
        return 2.0 if self.double_reference else 1.0

    def default_params(self) -> dict:
        return {"lambda_s": self.default_lambda_s()}

    def tunable(self) -> dict:
        return {"lambda_s": self.lambda_bounds()}

    @property
    def n_state(self) -> int:
        return self.filter_order

    def _build(self, state, r, y, p):
        ctx = self.context
        v, s_next = self._q_step(self.reference_gain * r - y, state, self.p(p, "lambda_s"),
                                 self.filter_order, "lowpass")
        return saturate(v, ctx.u_min_V, ctx.u_max_V), s_next
