"""Linear analysis of a sampled control loop: sensitivity, complementary sensitivity, margins.

The loop is the one :mod:`studio.simulate` runs, linearised:

- the plant from the commanded voltage to the measurement is the ZOH discretisation of the linear
  stage ``T / (M s^2 + D s + K)`` followed by ``delay_samples`` of computation delay,
  ``P(z) = ZOH{G}(z) z^-d`` (the measurement ``y_k = x(t_k)`` has no direct feedthrough);
- the controller is its own CasADi step function linearised at a point: the Jacobians of
  ``(state, r, y) -> (u, state_next)`` are the matrices of a discrete state-space system with
  inputs ``[r, y]``, so what is analysed is exactly what is simulated and exported.

With ``C_y = -du/dy`` (the controller seen as negative feedback), the loop gain is
``L = C_y P``, the sensitivity ``S = 1 / (1 + L)`` and the complementary sensitivity
``T = L / (1 + L)`` (thesis eq. 35-36: for an IMC with a perfect model ``S = 1 - Q Gm`` and
``T = Q Gm``).  ``T_ry = P C_r / (1 + L)`` is the reference-to-output response (``C_r = du/dr``;
equal to ``T`` for a one-degree-of-freedom loop).

Frequencies are in Hz up to the Nyquist frequency ``1 / (2 Ts)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from studio.controllers.base import Controller

#: Closed-loop poles must be this far inside the unit circle to count as stable (an IMC has
#: exact pole-zero cancellations that rounding puts a hair either side of their true place).
STABILITY_TOL = 1e-9


def controller_ss(controller: Controller, state=None, r: float = 0.0, y: float = 0.0, p=None):
    """The controller linearised at a point, as a discrete python-control ``StateSpace``.

    Parameters
    ----------
    controller : Controller
    state : array, optional
        Controller state at the linearisation point (default :meth:`Controller.init`).
    r : float
        Reference at the point, m.
    y : float
        Measurement at the point, m.
    p : array, optional
        Parameter vector (default the controller's).

    Returns
    -------
    control.StateSpace
        Inputs ``["r", "y"]`` (m), output ``["u"]`` (V), ``dt = Ts_s``.  The point must lie
        inside the voltage limits, else the clipped output has zero gain.  A controller with a
        voltage table as its set-point path (``n_reference = 2``,
        :mod:`studio.controllers.table`) is linearised with the table's voltage held at 0 V: it
        is an input of its own, not the reference ``r`` (m), and the loop never feeds it back.
    """
    import control

    A, B, C, D = _controller_matrices(controller, state, r, y, p)
    return control.ss(A, B, C, D, controller.context.Ts_s, inputs=["r", "y"], outputs=["u"])


def _controller_matrices(controller: Controller, state=None, r: float = 0.0, y: float = 0.0,
                         p=None) -> tuple:
    """``(A, B, C, D)`` of :func:`controller_ss` as numpy arrays (B and D: columns r, y)."""
    f = controller.function()
    nx = controller.n_state
    st = ca.SX.sym("state", nx)
    rs, ys = ca.SX.sym("r"), ca.SX.sym("y")
    ps = ca.SX.sym("p", len(controller.param_names))
    # only the first row is the reference; a table's voltage row is held (a scalar r given to a
    # two-row input would be broadcast into the voltage row too, as metres read as volts)
    r_in = rs if controller.n_reference == 1 else ca.vertcat(
        rs, ca.SX.zeros(controller.n_reference - 1))
    u, s_next = f(st, r_in, ys, ps)
    w = ca.vertcat(rs, ys)
    jac = ca.Function("lin", [st, rs, ys, ps],
                      [ca.jacobian(s_next, st), ca.jacobian(s_next, w), ca.jacobian(u, st),
                       ca.jacobian(u, w)])
    x0 = controller.init() if state is None else np.asarray(state, float)
    p0 = controller.param_vector() if p is None else np.asarray(p, float)
    A, B, C, D = (np.array(m, float).reshape(sh) for m, sh in zip(
        jac(x0, r, y, p0), [(nx, nx), (nx, 2), (1, nx), (1, 2)]))
    return A, B, C, D


def plant_ss(linear, Ts_s: float, delay_samples: int = 0):
    """ZOH discretisation of the linear stage followed by the loop delay.

    Parameters
    ----------
    linear : studio.models.plant.LinearParams
    Ts_s : float
        Sampling period, s.
    delay_samples : int
        Computation delay ``d``: the voltage commanded at sample k acts from k + d.

    Returns
    -------
    control.StateSpace
        Input ``u`` (V), output ``y`` (m); states ``[x, v]`` then ``d`` delay states.
    """
    import control

    A, B, C, D = _plant_matrices(linear, Ts_s, delay_samples)
    return control.ss(A, B, C, D, Ts_s, inputs=["u"], outputs=["y"])


def _plant_matrices(linear, Ts_s: float, delay_samples: int = 0) -> tuple:
    """``(A, B, C, D)`` of :func:`plant_ss` as numpy arrays."""
    Ad, Bd, Cd = linear.zoh(Ts_s)
    d = int(delay_samples)
    n = 2 + d
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    C = np.zeros((1, n))
    A[:2, :2] = Ad
    C[0, :2] = Cd
    if d == 0:
        B[:2, 0] = Bd
    else:
        # delay line z_1 .. z_d: z_1 receives u, the plant receives z_d
        A[:2, 2 + d - 1] = Bd
        B[2, 0] = 1.0
        for i in range(1, d):
            A[2 + i, 2 + i - 1] = 1.0
    return A, B, C, np.zeros((1, 1))


@dataclass(frozen=True)
class _Siso:
    """A discrete SISO state-space system as plain arrays, for the loop analysis itself.

    python-control's ``StateSpace`` is what the public functions return; the analysis needs
    only series and feedback connections and its own frequency response (:func:`_freqresp`),
    and importing python-control (with scipy.signal and matplotlib) takes longer than the
    whole analysis of a tuned design, which :func:`loop_analysis` does for every margin check.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float

    def then(self, other: "_Siso") -> "_Siso":
        """``other`` driven by this system's output (python-control's ``series(self, other)``)."""
        n1, n2 = self.A.shape[0], other.A.shape[0]
        A = np.block([[self.A, np.zeros((n1, n2))], [other.B @ self.C, other.A]])
        B = np.vstack([self.B, other.B @ self.D])
        C = np.hstack([other.D @ self.C, other.C])
        return _Siso(A, B, C, other.D @ self.D, self.dt)

    def feedback(self, H: "_Siso") -> "_Siso":
        """This system with ``H`` in its negative feedback path (``control.feedback(self, H)``)."""
        n1, n2 = self.A.shape[0], H.A.shape[0]
        F = np.linalg.inv(np.eye(1) + H.D @ self.D)  # u = F (r - H.C xh - H.D P.C xp)
        A = np.block([[self.A - self.B @ F @ H.D @ self.C, -self.B @ F @ H.C],
                      [H.B @ (self.C - self.D @ F @ H.D @ self.C), H.A - H.B @ self.D @ F @ H.C]])
        B = np.vstack([self.B @ F, H.B @ self.D @ F])
        C = np.hstack([self.C - self.D @ F @ H.D @ self.C, -self.D @ F @ H.C])
        return _Siso(A, B, C, self.D @ F, self.dt)


def _freqresp(sys, f_Hz):
    """Frequency response of a discrete SISO ``StateSpace`` at ``f_Hz`` (complex array)."""
    A, B, C, D = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    z = np.exp(2j * np.pi * np.asarray(f_Hz, float) * sys.dt)
    n = A.shape[0]
    out = np.empty(z.shape, complex)
    for i, zi in enumerate(z):
        out[i] = (C @ np.linalg.solve(zi * np.eye(n) - A, B))[0, 0] + D[0, 0] if n else D[0, 0]
    return out


def _refine(fun, a, b):
    """Root of ``fun`` in ``[a, b]`` (sign change), to 1e-12 relative."""
    from scipy.optimize import brentq

    return brentq(fun, a, b, xtol=1e-14, rtol=1e-12)


def margins(L, f_Hz) -> dict:
    """Gain and phase margins of the loop gain ``L`` (negative feedback).

    Crossings are located on the grid ``f_Hz`` and refined by root finding on the exact
    response; the Nyquist frequency is checked too (a discrete ``L`` is real there).

    Parameters
    ----------
    L : control.StateSpace
        Discrete SISO loop gain.
    f_Hz : array
        Increasing frequency grid, Hz, within ``(0, 1 / (2 dt)]``.

    Returns
    -------
    dict
        ``gain_margin`` (factor; inf if the Nyquist curve never crosses the negative real axis),
        ``f_phase_crossover_Hz`` (NaN if none), ``phase_margin_deg`` (inf if ``|L|`` never
        crosses 1), ``f_gain_crossover_Hz`` (NaN if none), ``stability_margin`` (min ``|1 + L|``
        on the grid).  With several crossings the worst margin is reported.
    """
    f = np.asarray(f_Hz, float)
    Lf = _freqresp(L, f)
    ev = lambda x: _freqresp(L, [x])[0]  # noqa: E731

    gm, f_pc = math.inf, math.nan
    im = Lf.imag
    cand = []
    for k in np.nonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0)[0]:
        cand.append(_refine(lambda x: ev(x).imag, f[k], f[k + 1]))
    cand += list(f[im == 0.0])
    f_nyq = 0.5 / L.dt
    if abs(f[-1] - f_nyq) < 1e-9 * f_nyq:
        cand.append(f_nyq)
    for fc in cand:
        v = ev(fc)
        if v.real < 0 and -1.0 / v.real < gm:
            gm, f_pc = -1.0 / v.real, fc

    pm, f_gc = math.inf, math.nan
    with np.errstate(divide="ignore"):  # a loop without feedback: |L| = 0, log -inf
        lm = np.log(np.abs(Lf))
    for k in np.nonzero(np.sign(lm[:-1]) * np.sign(lm[1:]) < 0)[0]:
        fc = _refine(lambda x: math.log(abs(ev(x))), f[k], f[k + 1])
        ph = math.degrees(np.angle(-ev(fc)))
        if ph < pm:
            pm, f_gc = ph, fc
    return {
        "gain_margin": gm,
        "f_phase_crossover_Hz": f_pc,
        "phase_margin_deg": pm,
        "f_gain_crossover_Hz": f_gc,
        "stability_margin": float(np.min(np.abs(1.0 + Lf))),
    }


@dataclass
class LoopAnalysis:
    """Linearised sampled loop: frequency responses, margins and closed-loop poles.

    Attributes
    ----------
    controller : str
        Controller name.
    Ts_s : float
        Sampling period, s.
    delay_samples : int
        Loop delay, samples.
    f_Hz : (n,) ndarray
        Frequency grid, Hz.
    L, S, T, T_ry : (n,) complex ndarray
        Loop gain, sensitivity, complementary sensitivity, reference-to-output response.
    gain_margin : float
        Factor (inf: no phase crossover).
    phase_margin_deg : float
        Degrees (inf: no gain crossover).
    f_gain_crossover_Hz, f_phase_crossover_Hz : float
        Hz (NaN when there is none).
    stability_margin : float
        ``min |1 + L|`` (= 1 / peak ``|S|``).
    peak_S, peak_T : float
        Peaks of ``|S|`` and ``|T|`` on the grid.
    f_bandwidth_Hz : float
        First frequency where ``|S|`` reaches ``1/sqrt(2)`` from below, Hz (NaN if never).
    poles : ndarray
        Closed-loop poles (z-plane).
    stable : bool
        All poles inside the unit circle (by :data:`STABILITY_TOL`).
    """

    controller: str
    Ts_s: float
    delay_samples: int
    f_Hz: np.ndarray
    L: np.ndarray
    S: np.ndarray
    T: np.ndarray
    T_ry: np.ndarray
    gain_margin: float
    phase_margin_deg: float
    f_gain_crossover_Hz: float
    f_phase_crossover_Hz: float
    stability_margin: float
    peak_S: float
    peak_T: float
    f_bandwidth_Hz: float
    poles: np.ndarray
    stable: bool
    plant: dict = field(default_factory=dict)

    @property
    def gain_margin_dB(self) -> float:
        return 20.0 * math.log10(self.gain_margin) if math.isfinite(self.gain_margin) else math.inf

    @property
    def S_mag(self) -> np.ndarray:
        """``|S|`` on :attr:`f_Hz`."""
        return np.abs(self.S)

    @property
    def T_mag(self) -> np.ndarray:
        """``|T|`` on :attr:`f_Hz`."""
        return np.abs(self.T)

    @property
    def S_dB(self) -> np.ndarray:
        return 20.0 * np.log10(np.abs(self.S))

    @property
    def T_dB(self) -> np.ndarray:
        return 20.0 * np.log10(np.abs(self.T))

    @property
    def spectral_radius(self) -> float:
        """Largest closed-loop pole magnitude."""
        return float(np.max(np.abs(self.poles))) if len(self.poles) else 0.0

    def to_dict(self) -> dict:
        """JSON-ready summary and plotting arrays (non-finite numbers as None)."""

        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        return {
            "controller": self.controller,
            "Ts_s": self.Ts_s,
            "delay_samples": self.delay_samples,
            "plant": dict(self.plant),
            "stable": bool(self.stable),
            "spectral_radius": self.spectral_radius,
            "gain_margin": num(self.gain_margin),
            "gain_margin_dB": num(self.gain_margin_dB),
            "phase_margin_deg": num(self.phase_margin_deg),
            "f_gain_crossover_Hz": num(self.f_gain_crossover_Hz),
            "f_phase_crossover_Hz": num(self.f_phase_crossover_Hz),
            "stability_margin": num(self.stability_margin),
            "peak_S": num(self.peak_S),
            "peak_T": num(self.peak_T),
            "f_bandwidth_Hz": num(self.f_bandwidth_Hz),
            "f_Hz": self.f_Hz.tolist(),
            "S_mag": self.S_mag.tolist(),
            "T_mag": self.T_mag.tolist(),
            "S_phase_deg": np.degrees(np.angle(self.S)).tolist(),
            "T_phase_deg": np.degrees(np.angle(self.T)).tolist(),
            "L_mag": np.abs(self.L).tolist(),
            "L_phase_deg": np.degrees(np.angle(self.L)).tolist(),
            "T_ry_mag": np.abs(self.T_ry).tolist(),
        }


def _plant_linear(controller: Controller, plant):
    from studio.controllers.imc import linear_model
    from studio.models.plant import LinearParams

    if isinstance(plant, LinearParams):
        return plant
    nominal = linear_model(controller.context)
    if plant is None:
        return nominal
    values = nominal.as_dict()
    # a scenario dict may carry hysteresis parameters too: they do not enter the linear loop
    values.update({k: float(v) for k, v in plant.items() if k in values})
    return LinearParams(**values)


def frequency_grid(Ts_s: float, n: int = 600, f_min_Hz: float | None = None) -> np.ndarray:
    """Log-spaced grid from ``f_min_Hz`` (default ``1e-5 / Ts``) to the Nyquist frequency, Hz."""
    f_nyq = 0.5 / Ts_s
    f_min = 1e-5 / Ts_s if f_min_Hz is None else f_min_Hz
    return np.logspace(math.log10(f_min), math.log10(f_nyq), n)


def closed_loop_ss(controller: Controller, plant=None, **lin):
    """Closed loop from the reference (m) to ``[y (m), u (V)]`` as a discrete ``StateSpace``.

    Parameters
    ----------
    controller : Controller
    plant : LinearParams or dict, optional
        The true linear stage (default: the controller's nominal model); a dict overrides
        nominal values by name (``M_kg``, ``D_Ns_per_m``, ``K_N_per_m``, ``T_N_per_V``).
    **lin
        Linearisation point passed to :func:`controller_ss`.
    """
    import control

    K = controller_ss(controller, **lin)
    P = plant_ss(_plant_linear(controller, plant), controller.context.Ts_s,
                 controller.context.delay_samples)
    Ap, Bp, Cp = np.asarray(P.A), np.asarray(P.B), np.asarray(P.C)
    Ac, Bc, Cc, Dc = (np.asarray(m) for m in (K.A, K.B, K.C, K.D))
    Bcr, Bcy, Dcr, Dcy = Bc[:, :1], Bc[:, 1:], Dc[:, :1], Dc[:, 1:]
    # u = Cc xc + Dcr r + Dcy Cp xp;  xp+ = Ap xp + Bp u;  xc+ = Ac xc + Bcr r + Bcy Cp xp
    A = np.block([[Ap + Bp @ Dcy @ Cp, Bp @ Cc], [Bcy @ Cp, Ac]])
    B = np.vstack([Bp @ Dcr, Bcr])
    C = np.vstack([np.hstack([Cp, np.zeros((1, Ac.shape[0]))]), np.hstack([Dcy @ Cp, Cc])])
    D = np.vstack([np.zeros((1, 1)), Dcr])
    return control.ss(A, B, C, D, controller.context.Ts_s, inputs=["r"], outputs=["y", "u"])


def loop_analysis(controller: Controller, plant=None, *, f_Hz=None, n_freq: int = 600,
                  state=None, r: float = 0.0, y: float = 0.0, p=None) -> LoopAnalysis:
    """Linearise the loop of ``controller`` around a point and analyse it.

    Parameters
    ----------
    controller : Controller
        Any controller; its context gives ``Ts_s`` and ``delay_samples``.
    plant : LinearParams or dict, optional
        The true linear stage (default: the controller's nominal model, i.e. a perfect model);
        a dict overrides nominal values by name (a scenario of :meth:`Problem.scenarios`).
    f_Hz : array, optional
        Frequency grid, Hz (default :func:`frequency_grid` with ``n_freq`` points).
    n_freq : int
        Grid size when ``f_Hz`` is not given.
    state, r, y, p
        Linearisation point (see :func:`controller_ss`): state, reference (m), measurement (m),
        parameter vector.

    Returns
    -------
    LoopAnalysis
    """
    lin = _plant_linear(controller, plant)
    ctx = controller.context
    Ak, Bk, Ck, Dk = _controller_matrices(controller, state=state, r=r, y=y, p=p)
    P = _Siso(*_plant_matrices(lin, ctx.Ts_s, ctx.delay_samples), ctx.Ts_s)
    Cy = _Siso(Ak, Bk[:, 1:2], -Ck, -Dk[:, 1:2], ctx.Ts_s)
    Cr = _Siso(Ak, Bk[:, 0:1], Ck, Dk[:, 0:1], ctx.Ts_s)
    L = Cy.then(P)
    f = frequency_grid(ctx.Ts_s, n_freq) if f_Hz is None else np.asarray(f_Hz, float)
    Lf = _freqresp(L, f)
    Sf = 1.0 / (1.0 + Lf)
    Tf = Lf / (1.0 + Lf)
    Tryf = _freqresp(Cr.then(P), f) * Sf
    m = margins(L, f)
    # the feedback loop's poles (reference-only feedforward states excluded, see _loop_modes)
    poles = _loop_modes(P, Cy)
    stable = bool(np.all(np.abs(poles) < 1.0 - STABILITY_TOL))
    Smag = np.abs(Sf)
    above = np.nonzero(Smag >= 1.0 / math.sqrt(2.0))[0]
    f_bw = float(f[above[0]]) if len(above) and above[0] > 0 else math.nan
    return LoopAnalysis(
        controller=controller.name, Ts_s=ctx.Ts_s, delay_samples=int(ctx.delay_samples),
        f_Hz=f, L=Lf, S=Sf, T=Tf, T_ry=Tryf,
        gain_margin=m["gain_margin"], phase_margin_deg=m["phase_margin_deg"],
        f_gain_crossover_Hz=m["f_gain_crossover_Hz"],
        f_phase_crossover_Hz=m["f_phase_crossover_Hz"],
        stability_margin=m["stability_margin"], peak_S=float(np.max(Smag)),
        peak_T=float(np.max(np.abs(Tf))), f_bandwidth_Hz=f_bw, poles=poles, stable=stable,
        plant=lin.as_dict(),
    )


def _loop_modes(P, Cy) -> np.ndarray:
    """Closed-loop eigenvalues of the feedback loop proper.

    Controller states that the measurement cannot reach, directly or through other states (a
    feedforward's reference buffer and hysteresis model, driven by the reference alone), are not
    modes of the feedback loop: linearised at rest the feedforward's hysteresis state is a pure
    integrator of the reference increments (eigenvalue 1) although it stays bounded on any
    trajectory.  They act on the loop like the reference does, as an input, and are removed
    here.  Reachability is structural: CasADi's Jacobians are exactly zero where the step
    function does not depend on an input, so no rank tolerance is involved.
    """
    A = np.asarray(Cy.A, float)
    n = A.shape[0]
    if n:
        B = np.asarray(Cy.B, float).ravel()
        reach = B != 0.0
        while True:
            grown = reach | np.any(A[:, reach] != 0.0, axis=1)
            if np.array_equal(grown, reach):
                break
            reach = grown
        idx = np.nonzero(reach)[0]
        Cy = _Siso(A[np.ix_(idx, idx)], np.asarray(Cy.B, float)[idx],
                   np.asarray(Cy.C, float)[:, idx], np.asarray(Cy.D, float), Cy.dt)
    fb = P.feedback(Cy)
    return np.linalg.eigvals(fb.A) if fb.A.size else np.zeros(0)


def is_stable(controller: Controller, plant=None, **lin) -> bool:
    """Whether the linearised sampled loop is stable (closed-loop poles inside the unit circle).

    Parameters are those of :func:`closed_loop_ss`.
    """
    cl = closed_loop_ss(controller, plant, **lin)
    poles = np.linalg.eigvals(np.asarray(cl.A))
    return bool(np.all(np.abs(poles) < 1.0 - STABILITY_TOL))
