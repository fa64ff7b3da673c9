"""The per-step closed loop: the problem's plant and I/O chain with a controller called each sample.

:func:`run_loop` steps :meth:`studio.simulate.ClosedLoop.step_function` itself, built around a
pass-through controller whose output is its ``r`` input: the measurement (noise, sensor clip,
ADC), the actuator chain (DAC clip and quantisation, amplifier, clip), the computation delay and
the plant step/jump are therefore exactly those of :func:`studio.simulate.simulate`, and the real
controller -- Python or compiled C -- runs outside CasADi between the measurement and the
actuation.  Each sample evaluates ``loop_step`` twice: once to read ``y_k`` (which depends only on
the loop state and the noise), once with the controller's voltage to advance.  With the Python
controller it reproduces :func:`studio.simulate.simulate` (checked by :func:`check_loop`).

Reference derivatives
---------------------
Controllers with a feedforward (``ff``, ``ff-pid``, ``fuzzy``) need the reference's velocity and
acceleration.  They are not tabulated: the step at sample ``k`` receives ``r(t_{k+P})``, the
reference ``P = preview_samples`` ahead, keeps the last samples in its own state and forms the
derivatives online with five-point formulas.  That way the exported module has no table whose
size would limit the trajectory (any length, any shape, computed on the DSP as it arrives), and
the C is the very function that was simulated and tuned, not a re-implementation.  The generated
header says so, with the ``P`` the caller must respect.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from studio.codegen.buffer import BufferedFunction
from studio.controllers.base import Controller
from studio.errors import StudioError

__all__ = ["LOOP_CHECK_REL_TOL", "LoopTrace", "PythonController", "check_loop", "loop_check_ok",
           "loop_time", "make_loop", "run_loop"]

#: Agreement required of the per-step loop with the simulation, relative to the signals' scale:
#: the same operations, evaluated in one CasADi call per sample or two (in practice bit-equal).
LOOP_CHECK_REL_TOL = 1e-13


class _PassThrough(Controller):
    """Stand-in controller of the loop: its output voltage is its ``r`` input (V)."""

    name = "pass-through"

    def default_params(self) -> dict:
        return {}

    @property
    def n_state(self) -> int:
        return 0

    def _build(self, state, r, y, p):
        return r, ca.SX(0, 1)


class PythonController:
    """A controller's CasADi step evaluated in double, exactly as the simulation runs it.

    Parameters
    ----------
    controller : studio.controllers.base.Controller
        The controller; its :meth:`~Controller.function`, :meth:`~Controller.init` and
        :meth:`~Controller.param_vector` are used as they are.

    Notes
    -----
    No clamp or input check is added: the simulation feeds the function's ``u`` (V) straight to
    the actuator chain, and so does this class.
    """

    def __init__(self, controller: Controller):
        self._ev = ev = BufferedFunction(controller.function())
        self._x, self._r, self._y = ev.arg("state"), ev.arg("r"), ev.arg("y")
        ev.arg("p")[:] = controller.param_vector()
        self._u, self._xn = ev.out("u"), ev.out("state_next")
        self._x0 = np.asarray(controller.init(), dtype=float).ravel()
        self.init()

    def init(self) -> None:
        """Reset to the controller's initial state."""
        self._x[:] = self._x0

    def step(self, r_m: float, y_m: float) -> float:
        """One period: reference and measurement in m, returns the commanded voltage in V."""
        self._r[0] = r_m
        self._y[0] = y_m
        self._ev()
        self._x[:] = self._xn
        return float(self._u[0])

    @property
    def state(self) -> np.ndarray:
        """Current state vector (copy)."""
        return self._x.copy()


@dataclass
class LoopTrace:
    """One run of the per-step closed loop (row k: values at ``t_k``; SI units).

    Attributes
    ----------
    t_s : numpy.ndarray
        Time, s.
    r_m : numpy.ndarray
        Reference ``r(t_k)``, m.
    r_ctrl_m : numpy.ndarray
        What the controller received on its ``r`` input (``r(t_{k+P})``), m.
    x_m, y_m : numpy.ndarray
        True and measured position, m.
    u_V : numpy.ndarray
        Voltage applied at the actuator over ``[t_k, t_k + Ts)``, V.
    u_cmd_V : numpy.ndarray
        Voltage returned by the controller, V.
    u_twin_V : numpy.ndarray or None
        Output of the twin controller fed the same ``(r, y)`` at every step, V.
    wall_s : float
        Run time, s.
    """

    t_s: np.ndarray
    r_m: np.ndarray
    r_ctrl_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    u_V: np.ndarray
    u_cmd_V: np.ndarray
    u_twin_V: np.ndarray | None = None
    wall_s: float = 0.0

    @property
    def e_m(self) -> np.ndarray:
        """Tracking error ``r - x``, m."""
        return self.r_m - self.x_m

    @property
    def rms_m(self) -> float:
        """RMS tracking error over the run, m (as :mod:`studio.metrics` defines it)."""
        return float(np.sqrt(np.mean(self.e_m ** 2)))


def loop_time(problem, horizon_s: float | None = None) -> np.ndarray:
    """The problem's time grid, optionally cut to ``horizon_s`` (s)."""
    t = problem.time_s()
    if horizon_s is not None:
        if not horizon_s > 0:
            raise StudioError(f"horizon {horizon_s} s must be positive")
        t = t[: int(round(horizon_s / problem.Ts_s)) + 1]
    return t


def make_loop(problem):
    """The problem's :class:`studio.simulate.ClosedLoop` around the pass-through controller.

    Parameters
    ----------
    problem : studio.problem.Problem
        Plant, I/O chain, period, sub-steps and integrator as :func:`studio.simulate.simulate`
        takes them.

    Returns
    -------
    studio.simulate.ClosedLoop
        Its ``loop_step`` takes the controller's voltage (V) on its ``r`` input.
    """
    from studio.simulate import ClosedLoop, IOChain, control_context

    io = IOChain.from_problem(problem)
    return ClosedLoop(problem.truth_plant(), _PassThrough(control_context(problem, io)), io,
                      problem.Ts_s, substeps=problem.simulation.substeps or None,
                      quantize="exact", integrator=problem.simulation.integrator)


def run_loop(problem, controller: Controller, step, t_s: np.ndarray | None = None, twin=None,
             loop=None) -> LoopTrace:
    """Closed loop of the problem's plant and I/O chain with a controller called every sample.

    Parameters
    ----------
    problem : studio.problem.Problem
        Plant (nominal parameters), I/O chain, reference, period and noise seed.
    controller : studio.controllers.base.Controller
        The designed controller; it gives the preview ``P`` of the reference fed to ``step``.
    step : object or callable
        A controller with ``step(r_m, y_m) -> u_V`` (a :class:`PythonController`,
        :class:`studio.codegen.sil.CController` or :class:`~studio.codegen.sil.ModelController`,
        already initialised), or such a function; called once per sample, in order.
    t_s : numpy.ndarray, optional
        Time grid, s (default the problem's); the noise sequences are drawn for its length, as
        :func:`studio.simulate.simulate` draws them.
    twin : object, optional
        Another controller with ``step(r_m, y_m)``, fed the same inputs as ``step`` every sample;
        its outputs are recorded (``u_twin_V``) but not applied.
    loop : studio.simulate.ClosedLoop, optional
        A loop from :func:`make_loop` to reuse (it caches its CasADi function).

    Returns
    -------
    LoopTrace
        The run, in the layout of :class:`studio.simulate.SimResult`.
    """
    from studio.simulate import noise_sequences, reference_for_controller

    t0 = time.perf_counter()
    step = getattr(step, "step", step)
    twin_step = None if twin is None else twin.step
    loop = loop or make_loop(problem)
    t = problem.time_s() if t_s is None else np.asarray(t_s, dtype=float)
    n = t.size
    r = problem.reference_m(t)
    rc = reference_for_controller(problem, controller, t)
    noise, dither = noise_sequences(n, loop.io, problem.seed)
    ev = BufferedFunction(loop.step_function())
    w, r_in = ev.arg("w"), ev.arg("r")
    nz_in, d_in = ev.arg("noise"), ev.arg("dither")
    ev.arg("p_plant")[:] = loop.plant.param_vector({})
    w_next, out = ev.out("w_next"), ev.out("out")
    w[:] = loop.initial_state()
    x, y, u, u_cmd = (np.empty(n) for _ in range(4))
    u_twin = np.empty(n) if twin is not None else None
    for k in range(n):
        nz_in[0] = noise[k]
        d_in[0], d_in[1] = dither[0, k], dither[1, k]
        # First pass: the measurement y_k; it does not depend on the voltage input.
        r_in[0] = 0.0
        ev()
        yk = float(out[1])
        uk = step(float(rc[k]), yk)
        if twin_step is not None:
            u_twin[k] = twin_step(float(rc[k]), yk)
        # Second pass: the controller's voltage through the actuator chain and the plant.
        r_in[0] = uk
        ev()
        x[k], y[k], u[k], u_cmd[k] = out
        w[:] = w_next
    return LoopTrace(t, r, rc, x, y, u, u_cmd, u_twin, time.perf_counter() - t0)


def check_loop(problem, controller: Controller, horizon_s: float | None = None,
               trace: LoopTrace | None = None, table_V=None) -> dict:
    """Compare :func:`run_loop` with the Python controller against :func:`studio.simulate.simulate`.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem.
    controller : studio.controllers.base.Controller
        The controller.
    horizon_s : float, optional
        Simulated time, s (default the problem's).
    trace : LoopTrace, optional
        A run of :func:`run_loop` with :class:`PythonController` over that horizon, to check
        instead of running one.
    table_V : numpy.ndarray, optional
        The voltage table of a controller that plays one (V, one sample per step of the
        horizon), for the simulation; such a controller needs ``trace``.

    Returns
    -------
    dict
        ``max_abs_dx_m``, ``max_abs_dy_m``, ``max_abs_du_V`` (applied), ``max_abs_du_cmd_V``:
        the largest differences over the run (0 up to rounding, when the per-step loop has the
        simulation's semantics; :data:`LOOP_CHECK_REL_TOL` of ``x_scale_m`` and ``u_scale_V``,
        the largest position in m and commanded voltage in V, is the pass mark);
        ``rms_m`` and ``simulate_rms_m``, the tracking RMS of each in m; ``n_samples``.
    """
    from studio.simulate import simulate

    t = loop_time(problem, horizon_s)
    sim = simulate(problem, controller, t_s=t, converge=False, table_V=table_V)
    tr = trace if trace is not None else run_loop(problem, controller,
                                                  PythonController(controller), t)
    if tr.t_s.size != t.size:
        raise ValueError(f"trace has {tr.t_s.size} samples, the horizon {t.size}")
    d = {
        "n_samples": int(t.size),
        "max_abs_dx_m": float(np.max(np.abs(tr.x_m - sim.x_m[0]))),
        "max_abs_dy_m": float(np.max(np.abs(tr.y_m - sim.y_m[0]))),
        "max_abs_du_V": float(np.max(np.abs(tr.u_V - sim.u_V[0]))),
        "max_abs_du_cmd_V": float(np.max(np.abs(tr.u_cmd_V - sim.u_cmd_V[0]))),
        "x_scale_m": float(np.max(np.abs(sim.x_m[0]))),
        "u_scale_V": float(np.max(np.abs(sim.u_cmd_V[0]))),
        "rms_m": tr.rms_m,
        "simulate_rms_m": float(np.sqrt(np.mean((sim.r_m - sim.x_m[0]) ** 2))),
    }
    return d




def loop_check_ok(lc: dict) -> bool:
    """True if a :func:`check_loop` result is within :data:`LOOP_CHECK_REL_TOL` of its scales."""
    return (lc["max_abs_dx_m"] <= LOOP_CHECK_REL_TOL * lc["x_scale_m"]
            and lc["max_abs_du_V"] <= LOOP_CHECK_REL_TOL * lc["u_scale_V"]
            and lc["max_abs_du_cmd_V"] <= LOOP_CHECK_REL_TOL * lc["u_scale_V"])
