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
    Given increasing centres ``c0 <= c1 <= c2 <= c3 <= c4`` (V), set ``i`` is a *symmetric*
    triangle on ``[c_i - h_i, c_i + h_i]``; by default ``h_i`` is the distance to the nearer
    neighbouring centre (the end sets use their only neighbour), and given half-widths are
    clipped to it.  So a set never reaches past its neighbours' centres and at most two adjacent
    sets overlap; the output universe is ``[c0 - h0, c4 + h4]``.  Symmetric sets make the
    centres mean what they say: when one rule fires alone (``e`` at an input peak, or beyond
    the outer peaks) every defuzzification returns its centre.  (Triangles with their feet at
    the neighbouring centres would not: a fully fired asymmetric set has its centroid at
    ``(c_{i-1} + c_i + c_{i+1}) / 3``, and centre of gravity then becomes non-monotone in ``e``
    when neighbouring spacings differ strongly, because the centroid of a clipped asymmetric
    set moves towards its long side as its firing drops.)

Centre of gravity is computed *exactly* in closed form: with at most two sets overlapping, the
max-aggregate equals the sum of the clipped sets minus the pairwise overlaps, each of which is a
clipped triangle (no output grid).  Centre of sums is the same sum without the overlap
correction.  A sampled universe of ``n_grid`` points (trapezoidal centroid of the
piecewise-linear interpolant, as toolboxes do) is available for comparison with sampled
implementations.

Everything is branch-free (``fmin``, ``fmax``, ``if_else``), so the same expression serves
simulation, gradient-based tuning and C export.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller, saturate
from studio.controllers.domains import Choice, Integer
from studio.errors import DesignError

#: Input set labels in order of their peaks.
INPUT_SETS = ("NL", "NM", "Z", "PM", "PL")
#: Output set labels (the thesis' names), rule i maps ``INPUT_SETS[i]`` to ``OUTPUT_SETS[i]``.
OUTPUT_SETS = ("-ve", "-med ve", "Z", "+med ve", "+ve")
#: Defuzzification methods accepted by :func:`fuzzy_inference`.
METHODS = ("cog", "cos", "mom")
_ALIASES = {"centroid": "cog", "centre_of_gravity": "cog", "center_of_gravity": "cog",
            "centre_of_sums": "cos", "center_of_sums": "cos", "mean_of_maxima": "mom"}
#: Fuzzy action modes of :class:`FuzzyController`.
MODES = ("absolute", "incremental")
#: The finest sampled output universe a parameters file may ask for (``n_grid``; the grid is
#: unrolled into the step function, one fuzzy evaluation per point).
MAX_N_GRID = 1001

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
    """``int_0^t min(w, s) ds`` for ``t, w >= 0`` (branch-free)."""
    m = ca.fmin(t, w)
    return 0.5 * m * m + w * (t - m)


def _F1(w, t):
    """``int_0^t s min(w, s) ds`` for ``t, w >= 0`` (branch-free)."""
    m = ca.fmin(t, w)
    return m * m * m / 3.0 + 0.5 * w * (t * t - m * m)


def output_half_widths(centres, half_widths=None):
    """Half-widths of the symmetric output triangles.

    Parameters
    ----------
    centres : sequence of 5
        Increasing output centres.
    half_widths : sequence of 5, optional
        Requested half-widths; default: the distance to the nearer neighbouring centre (the end
        sets use their only neighbour).

    Returns
    -------
    list of 5
        ``h_i = min(requested_i, c_i - c_{i-1}, c_{i+1} - c_i)``: a set never reaches past its
        neighbours' centres, so at most two (adjacent) sets overlap anywhere.
    """
    c = list(centres)
    d = [c[i + 1] - c[i] for i in range(4)]
    near = [d[0]] + [ca.fmin(d[i - 1], d[i]) for i in (1, 2, 3)] + [d[3]]
    if half_widths is None:
        return near
    hw = list(half_widths)
    if len(hw) != 5:
        raise DesignError(f"fuzzy: need 5 output half-widths, got {len(hw)}")
    return [ca.fmin(hw[i], near[i]) for i in range(5)]


def _sums(w, c, h, overlap=True):
    """Area and first moment of the aggregated output, in closed form.

    Each clipped symmetric set has area ``h w (2 - w)`` centred on ``c``.  With at most two
    sets overlapping, ``max`` aggregation equals the sum minus the pairwise ``min``
    (inclusion-exclusion), and ``min`` of two adjacent clipped sets is the triangle under their
    facing edges clipped at the lower firing level.  ``overlap=False`` gives the centre of sums.
    """
    area = 0.0
    moment = 0.0
    for i in range(5):
        a = h[i] * w[i] * (2.0 - w[i])
        area += a
        moment += c[i] * a
    if not overlap:
        return area, moment
    for i in range(4):
        hl, hr = h[i], h[i + 1]
        q1 = c[i] + hl  # right foot of set i (end of its falling edge)
        q2 = c[i + 1] - hr  # left foot of set i + 1 (start of its rising edge)
        hs = hl + hr
        # The facing edges cross at height H; no overlap when the feet do not cross.
        H = ca.fmax(q1 - q2, 0.0) / ca.fmax(hs, _TINY)
        m = ca.fmin(ca.fmin(w[i], w[i + 1]), H)
        f0 = _F0(m, H)
        f1 = _F1(m, H)
        area -= hs * f0
        moment -= f0 * (hr * q2 + hl * q1) + f1 * (hr * hr - hl * hl)
    return area, moment


def _cog_grid(w, c, h, n_grid):
    """Trapezoidal centroid of the aggregate sampled at ``n_grid`` uniform points."""
    lo = c[0] - h[0]
    hi = c[4] + h[4]
    k = [1.0 / h[i] for i in range(5)]
    dx = (hi - lo) / (n_grid - 1)
    xs = [lo + dx * j for j in range(n_grid)]
    ys = []
    for x in xs:
        y = 0.0
        for i in range(5):
            tri = ca.fmax(1.0 - ca.fabs(x - c[i]) * k[i], 0.0)
            y = ca.fmax(y, ca.fmin(w[i], tri))
        ys.append(y)
    area = 0.0
    moment = 0.0
    for j in range(n_grid - 1):
        # Exact area and moment of the linear piece between two samples.
        area += 0.5 * dx * (ys[j] + ys[j + 1])
        moment += dx / 6.0 * (xs[j] * (2 * ys[j] + ys[j + 1]) + xs[j + 1] * (ys[j] + 2 * ys[j + 1]))
    return area, moment


def _mom(w, c, h):
    """Mean of maxima: centroid of the set where the aggregate reaches its maximum."""
    wmax = w[0]
    for i in range(1, 5):
        wmax = ca.fmax(wmax, w[i])
    num = 0.0
    den = 0.0
    num_pts = 0.0
    n_pts = 0.0
    for i in range(5):
        top = w[i] >= wmax  # 1 for the rule(s) reaching the maximum, else 0
        length = 2.0 * (1.0 - wmax) * h[i]  # plateau of set i clipped at wmax, centred on c_i
        num += top * length * c[i]
        den += top * length
        num_pts += top * c[i]
        n_pts += top
    # The Ruspini input partition keeps the maximum >= 1/2, and h_i is at most the distance to a
    # neighbour, so plateaus of different sets never overlap: the length-weighted mean is the
    # centroid of the maximiser set.  At maximum 1 the plateau is the single point c_i.
    pts = num_pts / ca.fmax(n_pts, 1.0)
    return ca.if_else(den > _TINY, num / ca.fmax(den, _TINY), pts)


def fuzzy_inference(e, breakpoints, centres, method: str = "cog", n_grid: int | None = None,
                    half_widths=None):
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
        output's unit, V for an absolute fuzzy controller).
    method : {"cog", "cos", "mom"}
        Defuzzification: centre of gravity of the max-aggregated output (default, the thesis'
        choice), centre of sums (centroid of the sum of the clipped sets, overlaps counted
        twice), or mean of maxima (centroid of the set where the aggregate is largest; a
        staircase in ``e`` that jumps where two rules fire equally, so not for gradient
        tuning).  ``"centroid"``, ``"centre_of_sums"`` and ``"mean_of_maxima"`` are accepted.
    n_grid : int or None
        Only for ``"cog"``: None (default) computes the exact centroid in closed form; an
        integer ``>= 2`` samples the aggregate at ``n_grid`` uniform points of the output
        universe ``[c0 - h0, c4 + h4]`` and takes the centroid of its piecewise-linear
        interpolant (requires strictly increasing centres).  The sampled centroid ripples
        with the grid (it is not exactly monotone in ``e``, unlike the exact one) and costs
        about 51 operations per grid point.
    half_widths : sequence of 5, optional
        Half-widths of the symmetric output triangles, see :func:`output_half_widths`
        (default: distance to the nearer neighbouring centre).

    Returns
    -------
    casadi.SX, casadi.MX, casadi.DM or float
        The crisp output (unit of ``centres``); a float when ``e`` is a float.

    Notes
    -----
    Zero total membership cannot come from the input (the shoulder sets fire with total
    strength 1 for every error); it arises only for degenerate output sets of zero width (equal
    centres).  Then the total area is zero and the output falls back to the Z centre ``c2``
    (mean of maxima: the mean centre of the most fired sets), instead of 0/0.
    """
    m = _ALIASES.get(method.lower(), method.lower())
    if m not in METHODS:
        raise DesignError(f"fuzzy: unknown defuzzification '{method}'; use one of {list(METHODS)}")
    if n_grid is not None and (m != "cog" or int(n_grid) < 2):
        raise DesignError("fuzzy: n_grid applies to method 'cog' only and must be >= 2")
    c = list(centres)
    if len(c) != 5:
        raise DesignError(f"fuzzy: need 5 output centres, got {len(c)}")
    hw = None if half_widths is None else list(half_widths)
    if hw is not None and len(hw) != 5:
        raise DesignError(f"fuzzy: need 5 output half-widths, got {len(hw)}")
    numeric = not any(_is_symbolic(x) for x in [e, *breakpoints, *c, *(hw or [])])
    if numeric:
        # Evaluate the very same symbolic expression, built once per option set.
        fun = _numeric_function(m, None if n_grid is None else int(n_grid), hw is not None)
        args = [e, ca.DM([float(x) for x in breakpoints]), ca.DM([float(x) for x in c])]
        if hw is not None:
            args.append(ca.DM([float(x) for x in hw]))
        u = fun(*args)
        return u if isinstance(e, ca.DM) else float(u)
    w = input_memberships(e, breakpoints)
    h = output_half_widths(c, hw)
    if m == "mom":
        u = _mom(w, c, h)
    else:
        if n_grid is None:
            area, moment = _sums(w, c, h, overlap=(m == "cog"))
        else:
            area, moment = _cog_grid(w, c, h, int(n_grid))
        u = ca.if_else(area > _TINY, moment / ca.fmax(area, _TINY), c[2])
    return u


@functools.lru_cache(maxsize=None)
def _numeric_function(method: str, n_grid: int | None, with_half_widths: bool) -> ca.Function:
    e = ca.SX.sym("e")
    b = ca.SX.sym("b", 5)
    c = ca.SX.sym("c", 5)
    ins = [e, b, c]
    hw = None
    if with_half_widths:
        hw = ca.SX.sym("h", 5)
        ins.append(hw)
        hw = ca.vertsplit(hw)
    u = fuzzy_inference(e, ca.vertsplit(b), ca.vertsplit(c), method, n_grid, hw)
    return ca.Function("fuzzy_inference", ins, [u])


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

    ``u_k = sat(u_ff,k + u_fb,k)`` with ``e_k = r_k - y_k`` and, in the default
    ``mode="absolute"``,

        ``x_{k+1} = x_k + Ts ki e_k`` (conditional integration),  ``u_fb,k = F(e_k) + x_{k+1}``,

    or, with ``mode="incremental"`` (fuzzy-PI), ``x_{k+1} = x_k + Ts (F(e_k) + ki e_k)``,
    ``u_fb,k = x_{k+1}``; the new sample acts at once (backward-Euler integration).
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
    option_domains = {"mode": Choice(MODES),
                      "defuzzify": Choice(METHODS + tuple(_ALIASES), casefold=True),
                      "n_grid": Integer(2, MAX_N_GRID, allow_none=True)}

    def __init__(
        self,
        context: ControlContext,
        params: dict | None = None,
        feedforward: Controller | None = None,
        mode: str = "absolute",
        defuzzify: str = "cog",
        n_grid: int | None = None,
    ):
        if mode not in MODES:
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
        # a voltage table's two rows (studio.controllers.table): the reference is the first
        r_now = buf[0] if P else (r[0] if self.n_reference == 2 else r)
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
