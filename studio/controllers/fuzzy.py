"""Fuzzy logic control of the position error (thesis Chapter 3), built as a CasADi expression.

The inference is the thesis' single-input Mamdani controller:

- **input** the position error ``e = r - y`` in m, fuzzified by five sets NL, NM, Z, PM, PL;
- **rules** NL -> "-ve", NM -> "-med ve", Z -> "Z", PM -> "+med ve", PL -> "+ve"
  (one rule per set, output set ``i`` fired by input set ``i``);
- **implication** min (each output set clipped at its rule's firing strength), **aggregation** max;
- **defuzzification** by centre of gravity (the thesis' choice), centre of sums or mean of maxima.

Input sets
    Given ordered peaks ``b0 < b1 < b2 < b3 < b4`` (m), NM, Z and PM are triangles with their feet
    at the neighbouring peaks (NM on ``[b0, b2]`` peaking at ``b1``, etc.).  NL and PL are
    *shoulders*: NL is 1 for ``e <= b0`` and falls linearly to 0 at ``b1``; PL rises from 0 at
    ``b3`` to 1 at ``b4`` and stays 1 above.  The five memberships therefore sum to 1 for every
    ``e`` (a Ruspini partition): at most two adjacent rules fire, and the total firing strength
    never vanishes, however large the error.

Output sets
    Given ordered centres ``c0 <= c1 <= c2 <= c3 <= c4`` (V), set ``i`` is a triangle peaking at
    ``c_i`` with its feet at the neighbouring centres ``c_{i-1}`` and ``c_{i+1}``; the two end
    sets are symmetric about their centre (feet at ``c0 - (c1 - c0)`` and
    ``c4 + (c4 - c3)``).  So only adjacent output sets overlap, and the output universe is
    ``[2 c0 - c1, 2 c4 - c3]``.  With these end sets a saturated error (only NL or PL firing)
    yields exactly ``c0`` or ``c4`` under every defuzzification.

Centre of gravity is computed *exactly*: on each interval between neighbouring centres the
aggregated membership is ``max(min(a, 1 - s), min(b, s))`` in the normalised coordinate ``s``,
whose area and first moment have closed forms (no output grid).  A sampled universe of ``n_grid``
points (trapezoidal centroid of the piecewise-linear interpolant, as toolboxes do) is available
for comparison with sampled implementations.

Everything is branch-free (``fmin``, ``fmax``, ``if_else``), so the same expression serves
simulation, gradient-based tuning and C export.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.errors import DesignError

#: Input set labels in order of their peaks.
INPUT_SETS = ("NL", "NM", "Z", "PM", "PL")
#: Output set labels (the thesis' names), rule i maps ``INPUT_SETS[i]`` to ``OUTPUT_SETS[i]``.
OUTPUT_SETS = ("-ve", "-med ve", "Z", "+med ve", "+ve")
#: Defuzzification methods accepted by :func:`fuzzy_inference`.
METHODS = ("cog", "cos", "mom")
_ALIASES = {"centroid": "cog", "centre_of_gravity": "cog", "center_of_gravity": "cog",
            "centre_of_sums": "cos", "center_of_sums": "cos", "mean_of_maxima": "mom"}

# Below this total area (V) the centroid is replaced by the fallback; far smaller than any
# physically meaningful output set, and keeps the division finite for the gradient.
_TINY = 1e-300


def _is_symbolic(x) -> bool:
    return isinstance(x, (ca.SX, ca.MX))


def input_memberships(e, breakpoints):
    """Memberships of the error in NL, NM, Z, PM, PL.

    Parameters
    ----------
    e : casadi.SX, casadi.MX, casadi.DM or float
        Position error in m.
    breakpoints : sequence of 5
        Strictly increasing peaks ``b0..b4`` of NL, NM, Z, PM, PL in m.

    Returns
    -------
    list of 5
        Membership degrees in ``[0, 1]`` (same type as the arithmetic of the inputs); NL and PL
        are shoulders, so the five sum to 1 for every ``e``.
    """
    b = list(breakpoints)
    if len(b) != 5:
        raise DesignError(f"fuzzy: need 5 breakpoints, got {len(b)}")
    # Slopes as reciprocals: each is used twice (rising edge of one set, falling edge of the next).
    k = [1.0 / (b[i + 1] - b[i]) for i in range(4)]
    mu = [ca.fmin(ca.fmax((b[1] - e) * k[0], 0.0), 1.0)]
    for i in (1, 2, 3):
        rise = (e - b[i - 1]) * k[i - 1]
        fall = (b[i + 1] - e) * k[i]
        mu.append(ca.fmax(ca.fmin(rise, fall), 0.0))
    mu.append(ca.fmin(ca.fmax((e - b[3]) * k[3], 0.0), 1.0))
    return mu


def _F0(w, t):
    """``int_0^t min(w, s) ds`` for ``0 <= t <= 1`` (branch-free)."""
    m = ca.fmin(t, w)
    return 0.5 * m * m + w * (t - m)


def _F1(w, t):
    """``int_0^t s min(w, s) ds`` for ``0 <= t <= 1`` (branch-free)."""
    m = ca.fmin(t, w)
    return m * m * m / 3.0 + 0.5 * w * (t * t - m * m)


def _ramp_integrals(w):
    """Area and first moment of ``min(w, s)`` over ``s in [0, 1]`` (``0 <= w <= 1``)."""
    return w - 0.5 * w * w, 0.5 * w - w * w * w / 6.0


def _cog_exact(w, c):
    """Exact centroid of ``max_i min(w_i, T_i(v))`` for the neighbour-footed output triangles."""
    area = 0.0
    moment = 0.0
    # Left half of the first set: v = c0 - h + h s with membership min(w0, s).
    h = c[1] - c[0]
    a0, m0 = _ramp_integrals(w[0])
    area += h * a0
    moment += h * ((c[0] - h) * a0 + h * m0)
    # Between neighbouring centres only sets i (falling, min(a, 1 - s)) and i + 1 (rising,
    # min(b, s)) are non-zero; the falling curve dominates left of the crossing s*.
    for i in range(4):
        a, b = w[i], w[i + 1]
        L = c[i + 1] - c[i]
        s_star = ca.if_else(a <= b, ca.fmin(a, 0.5), 1.0 - ca.fmin(b, 0.5))
        lo = 1.0 - s_star
        fa0, fa1 = _ramp_integrals(a)
        fb0, fb1 = _ramp_integrals(b)
        # Falling part mirrored onto the rising ramp: int_0^{s*} min(a, 1-s) ds = int_lo^1 min(a, t) dt.
        ia0 = fa0 - _F0(a, lo)
        ia1 = fa1 - _F1(a, lo)
        ib0 = fb0 - _F0(b, s_star)
        ib1 = fb1 - _F1(b, s_star)
        A = ia0 + ib0
        M = ia0 - ia1 + ib1
        area += L * A
        moment += L * (c[i] * A + L * M)
    # Right half of the last set: v = c4 + h s with membership min(w4, 1 - s).
    h = c[4] - c[3]
    a4, m4 = _ramp_integrals(w[4])
    area += h * a4
    moment += h * (c[4] * a4 + h * (a4 - m4))
    return area, moment


def _cog_grid(w, c, n_grid):
    """Trapezoidal centroid of the aggregate sampled at ``n_grid`` uniform points."""
    lo = 2 * c[0] - c[1]
    hi = 2 * c[4] - c[3]
    feet = [lo] + list(c) + [hi]
    k_up = [1.0 / (feet[i + 1] - feet[i]) for i in range(5)]
    k_dn = [1.0 / (feet[i + 2] - feet[i + 1]) for i in range(5)]
    dx = (hi - lo) / (n_grid - 1)
    xs = [lo + dx * j for j in range(n_grid)]
    ys = []
    for x in xs:
        y = 0.0
        for i in range(5):
            tri = ca.fmax(ca.fmin((x - feet[i]) * k_up[i], (feet[i + 2] - x) * k_dn[i]), 0.0)
            y = ca.fmax(y, ca.fmin(w[i], tri))
        ys.append(y)
    area = 0.0
    moment = 0.0
    for j in range(n_grid - 1):
        # Exact area and moment of the linear piece between two samples.
        area += 0.5 * dx * (ys[j] + ys[j + 1])
        moment += dx / 6.0 * (xs[j] * (2 * ys[j] + ys[j + 1]) + xs[j + 1] * (ys[j] + 2 * ys[j + 1]))
    return area, moment


def _cos(w, c):
    """Area and moment sums of the individually clipped output sets (centre of sums)."""
    feet = [2 * c[0] - c[1]] + list(c) + [2 * c[4] - c[3]]
    area = 0.0
    moment = 0.0
    for i in range(5):
        hl = feet[i + 1] - feet[i]
        hr = feet[i + 2] - feet[i + 1]
        a, m = _ramp_integrals(w[i])
        area += (hl + hr) * a
        moment += hl * ((c[i] - hl) * a + hl * m) + hr * (c[i] * a + hr * (a - m))
    return area, moment


def _mom(w, c):
    """Mean of maxima: centroid of the set where the aggregate reaches its maximum."""
    feet = [2 * c[0] - c[1]] + list(c) + [2 * c[4] - c[3]]
    wmax = w[0]
    for i in range(1, 5):
        wmax = ca.fmax(wmax, w[i])
    num = 0.0
    den = 0.0
    num_pts = 0.0
    n_pts = 0.0
    for i in range(5):
        hl = feet[i + 1] - feet[i]
        hr = feet[i + 2] - feet[i + 1]
        top = w[i] >= wmax  # 1 for the rule(s) reaching the maximum, else 0
        length = (1.0 - wmax) * (hl + hr)  # plateau of set i clipped at wmax
        mid = c[i] + 0.5 * (1.0 - wmax) * (hr - hl)
        num += top * length * mid
        den += top * length
        num_pts += top * c[i]
        n_pts += top
    # With the Ruspini input partition the maximum is >= 1/2, so plateaus of different sets never
    # overlap (they touch at 1/2), and the length-weighted mean is the centre of the maximiser
    # set.  At maximum 1 the plateau shrinks to the single point c_i: use it directly.
    pts = num_pts / ca.fmax(n_pts, 1.0)
    return ca.if_else(den > _TINY, num / ca.fmax(den, _TINY), pts)


def fuzzy_inference(e, breakpoints, centres, method: str = "cog", n_grid: int | None = None):
    """Mamdani inference of the thesis' five-rule fuzzy controller.

    Parameters
    ----------
    e : casadi.SX, casadi.MX, casadi.DM or float
        Position error in m (scalar).
    breakpoints : sequence of 5
        Strictly increasing peaks of the input sets NL, NM, Z, PM, PL in m (NL and PL are
        shoulders, see the module docstring).
    centres : sequence of 5
        Increasing centres of the output sets "-ve", "-med ve", "Z", "+med ve", "+ve" (in the
        output's unit, V for an absolute fuzzy controller).  Each output set is a triangle with
        its feet at the neighbouring centres; the end sets are symmetric.
    method : {"cog", "cos", "mom"}
        Defuzzification: centre of gravity of the max-aggregated output (default, the thesis'
        choice), centre of sums (centroid of the sum of the clipped sets, overlaps counted
        twice), or mean of maxima (centre of the set where the aggregate is largest; a
        discontinuous function of ``e`` at equal firing of two rules, so not for gradient
        tuning).  ``"centroid"``, ``"centre_of_sums"`` and ``"mean_of_maxima"`` are accepted.
    n_grid : int or None
        Only for ``"cog"``: None (default) computes the exact centroid in closed form; an
        integer ``>= 2`` samples the aggregate at ``n_grid`` uniform points of the output
        universe ``[2 c0 - c1, 2 c4 - c3]`` and takes the centroid of its piecewise-linear
        interpolant (requires strictly increasing centres).

    Returns
    -------
    casadi.SX, casadi.MX, casadi.DM or float
        The crisp output (unit of ``centres``); a float when ``e`` is a float.

    Notes
    -----
    Zero total membership cannot come from the input (the shoulder sets fire with total
    strength 1 for every error); it arises only for degenerate output sets of zero width (all
    centres equal).  Then the total area is zero and the output falls back to the Z centre
    ``c2`` (mean of maxima: the centre of the most fired set), instead of 0/0.
    """
    m = _ALIASES.get(method.lower(), method.lower())
    if m not in METHODS:
        raise DesignError(f"fuzzy: unknown defuzzification '{method}'; use one of {list(METHODS)}")
    if n_grid is not None and (m != "cog" or int(n_grid) < 2):
        raise DesignError("fuzzy: n_grid applies to method 'cog' only and must be >= 2")
    c = list(centres)
    if len(c) != 5:
        raise DesignError(f"fuzzy: need 5 output centres, got {len(c)}")
    numeric = not any(_is_symbolic(x) for x in [e, *breakpoints, *c])
    as_float = numeric and not isinstance(e, ca.DM)
    if numeric:
        # DM arithmetic evaluates the very same branch-free formulas numerically.
        e = ca.DM(float(e) if as_float else e)
        breakpoints = [ca.DM(float(x)) for x in breakpoints]
        c = [ca.DM(float(x)) for x in c]
    w = input_memberships(e, breakpoints)
    if m == "mom":
        u = _mom(w, c)
    else:
        if m == "cos":
            area, moment = _cos(w, c)
        elif n_grid is None:
            area, moment = _cog_exact(w, c)
        else:
            area, moment = _cog_grid(w, c, int(n_grid))
        u = ca.if_else(area > _TINY, moment / ca.fmax(area, _TINY), c[2])
    return float(u) if as_float else u


def symmetric_design(e_pm, de_pl, u_pm, du_pl):
    """Ordered breakpoints and centres from positive increments (symmetric about zero).

    Parameters
    ----------
    e_pm : float or casadi.SX
        Peak of PM (m); NM peaks at ``-e_pm``, Z at 0.
    de_pl : float or casadi.SX
        Distance from the PM peak to the PL peak (m).
    u_pm : float or casadi.SX
        Centre of "+med ve" (output unit); "-med ve" at ``-u_pm``, Z at 0.
    du_pl : float or casadi.SX
        Distance from the "+med ve" centre to the "+ve" centre (output unit).

    Returns
    -------
    breakpoints, centres : list of 5
        Strictly ordered for any positive increments.
    """
    e_pl = e_pm + de_pl
    u_pl = u_pm + du_pl
    return [-e_pl, -e_pm, 0 * e_pm, e_pm, e_pl], [-u_pl, -u_pm, 0 * u_pm, u_pm, u_pl]


class FuzzyController(Controller):
    """Fuzzy feedback of the position error on top of an optional feedforward.

    ``u = sat(u_ff + u_fb)`` with ``e = r - y`` and, in the default ``mode="absolute"``,

        ``u_fb = F(e) + x_I``,  ``x_I += Ts ki e`` (conditional integration),

    or, with ``mode="incremental"`` (fuzzy-PI), ``u_fb = x``, ``x += Ts (F(e) + ki e)``.
    ``F`` is :func:`fuzzy_inference` with the symmetric design of :func:`symmetric_design`.

    Parameters
    ----------
    context : ControlContext
        Loop context (``Ts_s``, voltage limits).
    params : dict, optional
        Overrides of :meth:`default_params`.  Absolute mode:

        - ``e_pm_m`` (m, 1e-6): error at the peak of PM (NM at ``-e_pm_m``, Z at 0);
        - ``de_pl_m`` (m, 4e-6): PL peak minus PM peak (PL peak at ``e_pm_m + de_pl_m``;
          the error saturates to "large" beyond it);
        - ``u_pm_V`` (V, 2.0): centre of "+med ve" ("-med ve" at ``-u_pm_V``);
        - ``du_pl_V`` (V, 8.0): "+ve" centre minus "+med ve" centre;
        - ``ki_V_per_m_s`` (V/(m s), 0.0): integral channel gain.

        Incremental mode replaces the two output parameters by rates
        ``udot_pm_V_per_s`` (100.0) and ``dudot_pl_V_per_s`` (400.0).
        With a feedforward its parameters follow, prefixed ``ff_``.
    feedforward : Controller, optional
        Feedforward controller whose output ``u_ff`` (V) the fuzzy voltage is added to.  Its
        state comes first in this controller's state; its preview is inherited (the reference
        is then delayed internally by ``preview_samples`` so the error uses ``r(t_k)``).
    mode : {"absolute", "incremental"}
        Absolute (``u_fb = F(e)``) or incremental (``u_fb`` integrates ``F(e)``) fuzzy action.
    defuzzify : {"cog", "cos", "mom"}
        Defuzzification method (see :func:`fuzzy_inference`).
    n_grid : int or None
        Sampled output universe for ``"cog"``; None (default) for the exact centroid.

    Notes
    -----
    State layout: ``[feedforward state, reference delay line (preview_samples), x]`` with ``x``
    the integral (absolute mode) or the accumulated fuzzy voltage (incremental mode), in V.
    The delay line starts at 0 m, i.e. the reference is assumed to start at 0 (plant at rest).
    Anti-windup: ``x`` is not updated when the candidate output is beyond a limit and the
    update would push it further.
    """

    name = "fuzzy"

    def __init__(
        self,
        context: ControlContext,
        params: dict | None = None,
        feedforward: Controller | None = None,
        mode: str = "absolute",
        defuzzify: str = "cog",
        n_grid: int | None = None,
    ):
        if mode not in ("absolute", "incremental"):
            raise DesignError(f"fuzzy: unknown mode '{mode}'; use 'absolute' or 'incremental'")
        method = _ALIASES.get(defuzzify.lower(), defuzzify.lower())
        if method not in METHODS:
            raise DesignError(
                f"fuzzy: unknown defuzzification '{defuzzify}'; use one of {list(METHODS)}"
            )
        if n_grid is not None and (method != "cog" or int(n_grid) < 2):
            raise DesignError("fuzzy: n_grid applies to defuzzify='cog' only and must be >= 2")
        # Set before the base constructor, which calls default_params().
        self.feedforward = feedforward
        self.mode = mode
        self.defuzzify = method
        self.n_grid = None if n_grid is None else int(n_grid)
        self.preview_samples = feedforward.preview_samples if feedforward is not None else 0
        super().__init__(context, params)

    # -- parameters ----------------------------------------------------------------------
    def _out_names(self) -> tuple[str, str]:
        if self.mode == "absolute":
            return "u_pm_V", "du_pl_V"
        return "udot_pm_V_per_s", "dudot_pl_V_per_s"

    def default_params(self) -> dict:
        """Defaults: at the thesis' static gain (1.8 um/V) 1 um of error asks 2 V, 5 um or more 10 V."""
        n_med, n_large = self._out_names()
        out = (2.0, 8.0) if self.mode == "absolute" else (100.0, 400.0)
        d = {"e_pm_m": 1e-6, "de_pl_m": 4e-6, n_med: out[0], n_large: out[1], "ki_V_per_m_s": 0.0}
        if self.feedforward is not None:
            d.update({f"ff_{k}": v for k, v in self.feedforward.params.items()})
        return d

    def tunable(self) -> dict:
        """Bounds keeping every increment positive, so breakpoints and centres stay ordered."""
        span = float(self.context.u_max_V - self.context.u_min_V)
        n_med, n_large = self._out_names()
        # Output magnitudes: up to the voltage span (absolute), or the span in 10 ms (rates).
        top = span if self.mode == "absolute" else span / 1e-2
        b = {
            "e_pm_m": (1e-9, 1e-4),
            "de_pl_m": (1e-9, 1e-4),
            n_med: (1e-6 * top, top),
            n_large: (1e-6 * top, top),
            "ki_V_per_m_s": (0.0, 1e10),
        }
        if self.feedforward is not None:
            b.update({f"ff_{k}": v for k, v in self.feedforward.tunable().items()})
        return b

    def design(self, p=None) -> tuple[np.ndarray, np.ndarray]:
        """Numeric breakpoints (m) and output centres (V, or V/s in incremental mode)."""
        p = self.param_vector() if p is None else np.asarray(p, float)
        v = dict(zip(self.param_names, p))
        n_med, n_large = self._out_names()
        bp, cs = symmetric_design(v["e_pm_m"], v["de_pl_m"], v[n_med], v[n_large])
        return np.array(bp, float), np.array(cs, float)

    # -- structure -----------------------------------------------------------------------
    @property
    def n_state(self) -> int:
        n_ff = self.feedforward.n_state if self.feedforward is not None else 0
        return n_ff + self.preview_samples + 1

    def init(self) -> np.ndarray:
        ff = self.feedforward.init() if self.feedforward is not None else np.zeros(0)
        return np.concatenate([np.asarray(ff, float).ravel(), np.zeros(self.preview_samples + 1)])

    def _build(self, state, r, y, p):
        ctx = self.context
        n_ff = self.feedforward.n_state if self.feedforward is not None else 0
        P = self.preview_samples
        if self.feedforward is not None:
            names = self.feedforward.param_names
            p_ff = ca.vertcat(*[self.p(p, f"ff_{k}") for k in names]) if names else ca.SX(0, 1)
            x_ff = state[:n_ff] if n_ff else ca.SX(0, 1)
            u_ff, x_ff_next = self.feedforward.function()(x_ff, r, y, p_ff)
        else:
            u_ff, x_ff_next = 0.0, ca.SX(0, 1)
        # With preview, r is P samples ahead; the error needs the current sample r(t_k).
        buf = state[n_ff:n_ff + P]
        r_now = buf[0] if P else r
        buf_next = ca.vertcat(buf[1:], r) if P else ca.SX(0, 1)
        x = state[n_ff + P]

        n_med, n_large = self._out_names()
        bp, cs = symmetric_design(
            self.p(p, "e_pm_m"), self.p(p, "de_pl_m"), self.p(p, n_med), self.p(p, n_large)
        )
        e = r_now - y
        f = fuzzy_inference(e, bp, cs, method=self.defuzzify, n_grid=self.n_grid)
        ki = self.p(p, "ki_V_per_m_s")
        if self.mode == "absolute":
            prop, dx = f, ctx.Ts_s * ki * e
        else:
            prop, dx = 0.0, ctx.Ts_s * (f + ki * e)
        # Conditional integration: freeze x when the candidate output is beyond a limit and the
        # update points further out, so x never winds up against the amplifier clip.
        v = u_ff + prop + x + dx
        wind = ca.logic_or(ca.logic_and(v > ctx.u_max_V, dx > 0), ca.logic_and(v < ctx.u_min_V, dx < 0))
        x_next = ca.if_else(wind, x, x + dx)
        u = saturate(u_ff + prop + x_next, ctx.u_min_V, ctx.u_max_V)
        return u, ca.vertcat(x_ff_next, buf_next, x_next)
