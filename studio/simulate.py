"""Fixed-step sampled-data simulation of the stage with its actuator and sensor chains.

One control period ``k`` (row k of every output holds the values at ``t_k``):

1. measure: ``y_k = ADC(clip(x_k + noise_k))`` (quantised over the sensor range);
2. control: ``(u_cmd_k, c_{k+1}) = controller(c_k, r_{k+P}, y_k, p_c)`` (P: the controller's preview);
3. actuate: ``u_k = clip(gain * DAC(clip(u_cmd / gain)), u_min, u_max)``, delayed by the
   computation delay (the voltage computed from ``y_k`` is applied from ``t_{k+d}``);
4. integrate the plant over ``[t_k, t_k + Ts)`` with ``u`` held (zero-order hold).

Converged by construction
-------------------------
:func:`simulate` checks every run against a converged reference: the applied voltage of each
scenario is replayed open loop with classical RK4 at :meth:`~studio.models.plant.Plant.reference_substeps`
(an integrator independent of the default exponential one), and the deviation of the true
position is the run's accuracy (:attr:`SimResult.accuracy`).  When it exceeds
``[simulation] tolerance_m`` (RMS, default 0.02 nm), the sub-steps are doubled and the run
repeated, up to ``[simulation] max_substeps``; a fixed ``[simulation] substeps`` is checked but
not refined.  Replaying the applied voltage is the right reference for a closed loop: a loop
simulated twice with different integrators follows different noise-driven paths (the ADC rounds
differently), whereas the plant's response to a given voltage is a deterministic quantity.
A run that misses the tolerance twice over already against a replay a quarter as fine
(:func:`studio.replay.clearly_inaccurate`) is refined without the full replay: the same
decision at a quarter of its cost.

The whole loop is one named CasADi function ``loop_step``; a run is that step accumulated over
the horizon, as one compiled C loop per scenario on parallel threads
(:class:`studio.numerics.c_loop.CLoop`) or in CasADi's interpreter (``mapaccum`` mapped over
scenarios), to the same bit; gradient-based tuning gets its exact derivatives from the same step
(:mod:`studio.tune.objective`).  The replay and the accuracy check live in
:mod:`studio.replay`.

Quantisers have zero derivative almost everywhere.  ``quantize="dither"`` replaces each quantiser
by its additive-noise model (uniform error of one LSB, a fixed seeded sequence) so gradients pass
through the loop; ``"exact"`` (the default) rounds.  Tuning optimises with ``"dither"`` and reports
the ``"exact"`` simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from studio.controllers.base import ControlContext, Controller
from studio.controllers.table import with_table
from studio.numerics.compile import CompileError, compile_function
from studio.numerics.c_loop import C_LOOP_SEGMENT_WORK, CLoop
from studio.numerics.horizon import (chunk_steps, chunked_horizon, horizon, map_scenarios,
                                     run_segmented, segment_steps, unrolled)
from studio.replay import accuracy_check, clearly_inaccurate, replay  # noqa: F401  (replay: API)


@dataclass(frozen=True)
class IOChain:
    """Actuator and sensor chain of a sampled-data loop (all SI; None disables a stage).

    Attributes
    ----------
    amplifier_gain : float
        Amplifier voltage gain (actuator V per DAC V).
    dac_min_V, dac_max_V : float or None
        DAC output range in V (None: no DAC clip).
    dac_lsb_V : float or None
        DAC step in V (None: no quantisation).
    u_min_V, u_max_V : float or None
        Amplifier output clip at the actuator in V (None: none).
    adc_min_m, adc_max_m : float or None
        Sensor range in m (None: unbounded).
    adc_lsb_m : float or None
        Sensor quantisation step in m (None: none).
    noise_rms_m : float
        Gaussian sensor noise, RMS, m.
    delay_samples : int
        Computation delay in control periods.
    """

    amplifier_gain: float = 1.0
    dac_min_V: float | None = None
    dac_max_V: float | None = None
    dac_lsb_V: float | None = None
    u_min_V: float | None = None
    u_max_V: float | None = None
    adc_min_m: float | None = None
    adc_max_m: float | None = None
    adc_lsb_m: float | None = None
    noise_rms_m: float = 0.0
    delay_samples: int = 0

    @classmethod
    def from_problem(cls, problem, ideal: bool = False) -> "IOChain":
        """The problem's chain; ``ideal=True``: no quantisation, noise or delay (limits kept)."""
        a, s = problem.actuator, problem.sensor
        act_ideal = ideal or a.ideal
        sen_ideal = ideal or s.ideal
        return cls(
            amplifier_gain=a.amplifier_gain,
            dac_min_V=None if act_ideal else a.dac_min_V,
            dac_max_V=None if act_ideal else a.dac_max_V,
            dac_lsb_V=None if act_ideal else a.dac_lsb_V,
            u_min_V=a.u_min_V,
            u_max_V=a.u_max_V,
            adc_min_m=None if sen_ideal else s.range_min_m,
            adc_max_m=None if sen_ideal else s.range_max_m,
            adc_lsb_m=None if sen_ideal else s.adc_lsb_m,
            noise_rms_m=0.0 if sen_ideal else s.noise_rms_m,
            delay_samples=0 if sen_ideal else s.delay_samples,
        )

    @classmethod
    def direct(cls) -> "IOChain":
        """The voltage is applied exactly as commanded and the position measured exactly."""
        return cls()


def control_context(problem, io: IOChain | None = None) -> ControlContext:
    """What a controller designed for ``problem`` may know (limits, nominal model, delay)."""
    io = io or IOChain.from_problem(problem)
    return ControlContext(
        Ts_s=problem.Ts_s,
        u_min_V=problem.actuator.u_min_V,
        u_max_V=problem.actuator.u_max_V,
        plant_params=problem.plant_params(),
        hysteresis=problem.hysteresis(),
        delay_samples=io.delay_samples,
        creep=problem.design_stage().creep(),
    )


def _quantise(v, lsb, dither, mode):
    if lsb is None:
        return v
    if mode == "dither":
        return v + lsb * dither
    return lsb * ca.floor(v / lsb + 0.5)


def _clip(v, lo, hi):
    if lo is not None:
        v = ca.fmax(v, lo)
    if hi is not None:
        v = ca.fmin(v, hi)
    return v


@dataclass
class SimResult:
    """Closed-loop time response (python-control's TimeResponseData in spirit).

    Arrays have shape ``(n_scenarios, n_samples)`` (``squeeze()`` drops a single scenario).
    Row k holds ``x(t_k)`` and the voltage held over ``[t_k, t_k + Ts)``.

    Attributes
    ----------
    t_s : (n,) time, s.
    r_m : (n,) reference position, m.
    x_m : true position, m.
    y_m : measured position (after noise, ADC and range), m.
    u_V : voltage applied at the actuator, V.
    u_cmd_V : voltage commanded by the controller, V.
    states : (n_scenarios, n_states, n) plant states (None: not kept, ``simulate(...,
        states=False)``).
    scenarios : list of dict, the plant-parameter overrides per scenario.
    """

    t_s: np.ndarray
    r_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    u_V: np.ndarray
    u_cmd_V: np.ndarray
    states: np.ndarray | None
    scenarios: list = field(default_factory=list)
    controller: str = ""
    #: the run's own accuracy check (see the module docstring); empty when not checked
    accuracy: dict = field(default_factory=dict)

    @property
    def e_m(self) -> np.ndarray:
        """Tracking error ``r - x`` (true position), m."""
        return self.r_m - self.x_m

    def require_finite(self, what: str) -> None:
        """Refuse a diverged run: the position or voltage of some scenario is NaN or infinite.

        Parameters
        ----------
        what : str
            What was simulated, for the message (the controller and where its parameters came
            from, e.g. ``"ff-pid (params.json)"``).

        Raises
        ------
        SolverError
            One line: which scenario diverged, from which time on, and what to do.
        """
        from studio.errors import SolverError

        for i in range(self.x_m.shape[0]):
            bad = ~(np.isfinite(self.x_m[i]) & np.isfinite(self.u_V[i]))
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                scen = self.scenarios[i] if i < len(self.scenarios) else {}
                label = f"scenario {i} ({scen})" if scen else "the nominal scenario"
                raise SolverError(
                    f"{what} diverged in {label}: the position is not finite from t = "
                    f"{float(self.t_s[k]):.6g} s on; the loop is unstable on this stage, retune "
                    "the controller or check its parameters")

    def scenario(self, i: int) -> "SimResult":
        return SimResult(self.t_s, self.r_m, self.x_m[i:i + 1], self.y_m[i:i + 1], self.u_V[i:i + 1],
                         self.u_cmd_V[i:i + 1],
                         None if self.states is None else self.states[i:i + 1], [self.scenarios[i]],
                         self.controller, self.accuracy)

    def to_dict(self) -> dict:
        return {
            "controller": self.controller,
            "t_s": self.t_s.tolist(),
            "r_m": self.r_m.tolist(),
            "x_m": self.x_m.tolist(),
            "y_m": self.y_m.tolist(),
            "u_V": self.u_V.tolist(),
            "scenarios": self.scenarios,
            "accuracy": self.accuracy,
        }


class ClosedLoop:
    """A plant, a controller and an I/O chain, compiled into CasADi functions.

    Parameters
    ----------
    plant : studio.models.plant.Plant
    controller : studio.controllers.base.Controller
    io : IOChain
    Ts_s : float
        Control period, s.
    substeps : int or None
        RK4 sub-steps per period (None: from the fast pole).
    quantize : {"exact", "dither"}
        Quantiser model (see module docstring).
    integrator : {"exp", "rk4"}
        Plant integrator (see :meth:`studio.models.plant.Plant.functions`).
    jit : bool
        :meth:`run` the whole horizon as one compiled C loop over the generated step
        (:class:`studio.numerics.c_loop.CLoop`: the system C compiler, ``-O2``, a fraction of a
        second once per structure, then cached), scenarios on parallel threads.  The result is
        identical to the interpreted loop (the same instructions in the same order), 20-50x
        faster.  If compilation fails the loop falls back to the interpreter and
        :attr:`jit_error` says why.  Default False (interpreted).
    jit_chunk : int
        Control periods per compiled chunk of :meth:`horizon_function` (a CasADi function of
        the horizon, for callers that need one; compile time grows with it).
    """

    def __init__(self, plant, controller: Controller, io: IOChain, Ts_s: float,
                 substeps: int | None = None, quantize: str = "exact", integrator: str = "exp",
                 jit: bool = False, jit_chunk: int = 25):
        if quantize not in ("exact", "dither"):
            raise ValueError("quantize must be 'exact' or 'dither'")
        self.plant = plant
        self.controller = controller
        self.io = io
        self.Ts_s = float(Ts_s)
        self.integrator = integrator
        self.substeps = substeps or plant.substeps_for(Ts_s, integrator)
        self.quantize = quantize
        self.jit = bool(jit)
        self.jit_chunk = max(1, int(jit_chunk))
        #: why the JIT was not used (None: not requested, or it worked)
        self.jit_error = None
        self._step = None
        self._horizon = {}
        self._c_loop = None

    @property
    def n_state(self) -> int:
        """Loop state: plant, controller, delay buffer, last applied voltage."""
        return self.plant.n_state + self.controller.n_state + self.io.delay_samples + 1

    def step_function(self) -> ca.Function:
        """``loop_step(w, r, noise, dither, p_plant, p_ctrl) -> (w_next, out)``;
        ``out = [x_m, y_m, u_V (applied), u_cmd_V]``."""
        if self._step is not None:
            return self._step
        pl, ctrl, io = self.plant, self.controller, self.io
        nz, nc, nd = pl.n_state, ctrl.n_state, io.delay_samples
        w = ca.SX.sym("w", self.n_state)
        r = ca.SX.sym("r", ctrl.n_reference)
        noise = ca.SX.sym("noise")
        dither = ca.SX.sym("dither", 2)
        pp = ca.SX.sym("p_plant", len(pl.param_names))
        pc = ca.SX.sym("p_ctrl", len(ctrl.param_names))
        z = w[:nz]
        c = w[nz:nz + nc]
        buf = w[nz + nc:nz + nc + nd]
        u_last = w[nz + nc + nd]
        x = pl.position(z)
        y = _clip(x + noise, io.adc_min_m, io.adc_max_m)
        y = _quantise(y, io.adc_lsb_m, dither[0], self.quantize)
        u_cmd, c_next = ctrl.function()(c, r, y, pc)
        g = io.amplifier_gain
        v_dac = _clip(u_cmd / g, io.dac_min_V, io.dac_max_V)
        v_dac = _quantise(v_dac, io.dac_lsb_V, dither[1], self.quantize)
        u_out = _clip(g * v_dac, io.u_min_V, io.u_max_V)
        if nd > 0:
            u_app = buf[0]
            buf_next = ca.vertcat(*[buf[i] for i in range(1, nd)], u_out)
        else:
            u_app = u_out
            buf_next = ca.SX(0, 1)
        f = pl.functions(self.Ts_s, self.substeps, self.integrator)
        zj = f["jump"](z, u_app - u_last, pp)
        z_next = f["step"](zj, u_app, u_app, pp)
        w_next = ca.vertcat(z_next, c_next, buf_next, u_app)
        out = ca.vertcat(x, y, u_app, u_cmd)
        self._step = ca.Function("loop_step", [w, r, noise, dither, pp, pc], [w_next, out],
                                 ["w", "r", "noise", "dither", "p_plant", "p_ctrl"], ["w_next", "out"])
        return self._step

    def horizon_function(self, n_samples: int, whole: int | None = None) -> ca.Function:
        """``loop(w0, r[1xN], noise[1xN], dither[2xN], p_plant, p_ctrl) -> (w[.xN], out[4xN])``.

        ``whole``: the horizon this one is a segment of (default ``n_samples``); a compiled
        segment is made of the chunks of the whole horizon, so that its numbers are those of
        the whole (see :meth:`run`).
        """
        whole = n_samples if whole is None else whole
        key = (n_samples, whole)
        if key not in self._horizon:
            f = self._jit_horizon(n_samples, whole) if self.jit else None
            self._horizon[key] = f if f is not None else horizon(self.step_function(), n_samples)
        return self._horizon[key]

    def _chunk_steps(self, whole: int) -> int:
        """Steps per compiled chunk (1: not compiled; :func:`~studio.numerics.horizon.chunk_steps`)."""
        if not self.jit:
            return 1
        return chunk_steps(self.step_function().n_instructions(), self.jit_chunk, whole)

    def _jit_horizon(self, n_samples: int, whole: int):
        """The compiled horizon function, or None (and :attr:`jit_error` set) if compiling fails."""
        if self.jit_error is not None:  # failed once: do not pay for the compiler again
            return None
        L = self._chunk_steps(whole)
        try:
            # the chunk of compiled_horizon (same name, so the same cached library)
            chunk = compile_function(unrolled(self.step_function(), L, name="loop_chunk"),
                                     jit=True, flags=("-O1",))
        except CompileError as exc:  # no compiler, or it failed: the interpreter still works
            self.jit_error = str(exc)
            return None
        return chunked_horizon(chunk, self.step_function(), n_samples)

    def c_loop(self):
        """The compiled C loop of :meth:`run` (None: not requested, or it failed to compile)."""
        if not self.jit or self.jit_error is not None:
            return None
        if self._c_loop is None:
            try:
                self._c_loop = CLoop(self.step_function())
            except CompileError as exc:  # no compiler, or it failed: the interpreter still works
                self.jit_error = str(exc)
                return None
        return self._c_loop

    def initial_state(self) -> np.ndarray:
        w0 = np.zeros(self.n_state)
        nz = self.plant.n_state
        w0[nz:nz + self.controller.n_state] = self.controller.init()
        return w0

    def scenario_function(self, n_samples: int, n_scenarios: int, whole: int | None = None):
        """The horizon function mapped over scenarios (in parallel threads): ``p_plant`` is
        ``(n_par, n_scenarios)``; ``r``, ``noise``, ``dither`` and ``p_ctrl`` are shared."""
        f = self.horizon_function(n_samples, whole)
        return f if n_scenarios == 1 else map_scenarios(f, n_scenarios)

    def _reference_rows(self, r_ctrl_m, S: int) -> np.ndarray:
        """The ``r`` input of ``S`` scenarios side by side, ``(n_reference, S * N)``, from
        ``(N,)`` or ``(n_reference, N)`` (shared) or ``(S, n_reference, N)`` (per scenario)."""
        nr = self.controller.n_reference
        r = np.asarray(r_ctrl_m, float)
        if r.ndim == 1:
            r = r[None, :]
        if r.ndim == 2:
            if r.shape[0] != nr:
                raise ValueError(f"controller '{self.controller.name}' takes {nr} reference "
                                 f"row(s), got {r.shape[0]}")
            return np.tile(r, (1, S))
        if r.ndim != 3 or r.shape[:2] != (S, nr):
            raise ValueError(f"per-scenario reference must be (S={S}, {nr}, N), got {r.shape}")
        return np.concatenate(list(r), axis=1)

    def run(self, r_ctrl_m, noise_m, dither, p_plant: np.ndarray, p_ctrl: np.ndarray,
            states: bool = True):
        """Numerical run; ``p_plant`` ``(n_par,)`` or ``(n_par, S)``; ``r_ctrl_m`` as in
        :meth:`_reference_rows`.  Returns ``(w, out)``: ``out`` ``(S, 4, N)`` (x_m, y_m, u_V,
        u_cmd_V), ``w`` the loop state at every sample ``(S, nw, N)``, or with
        ``states=False`` only the state after the last step ``(S, nw)`` (no memory for the
        states in between: what a long many-scenario run that needs only the outputs wants).

        The horizon is evaluated in segments (:func:`~studio.numerics.horizon.run_segmented`),
        so that Ctrl-C is seen within about a second; the numbers are those of one call.
        """
        pp = np.atleast_2d(np.asarray(p_plant, float).T).T
        if pp.ndim == 1:
            pp = pp[:, None]
        S = pp.shape[1]
        r = np.asarray(r_ctrl_m, float)
        n = r.shape[-1]
        noise = np.asarray(noise_m, float)[None, :]
        dither = np.asarray(dither, float)
        pc = np.asarray(p_ctrl, float)
        w0 = np.tile(self.initial_state()[:, None], (1, S))
        work = self.step_function().n_instructions() * S
        c_loop = self.c_loop()
        if c_loop is not None:
            # shared per-step inputs stay one copy: the C loop reads them for every scenario
            rc = self._reference_rows(r, 1) if r.ndim < 3 else self._reference_rows(r, S)
            args = [w0, rc, noise, dither, pp, pc]
            w, out = run_segmented(c_loop.make(S, "all" if states else "last"), n,
                                   segment_steps(n, work, work=C_LOOP_SEGMENT_WORK), args,
                                   (1, 2, 3), S, last_state=not states)
        else:
            args = [w0, self._reference_rows(r, S), np.tile(noise, (1, S)),
                    np.tile(dither, (1, S)), pp, pc]
            mapped = {}

            def make(L):
                if L not in mapped:
                    mapped[L] = self.scenario_function(L, S, whole=n)
                return mapped[L]

            seg = segment_steps(n, work, self._chunk_steps(n))
            w, out = run_segmented(make, n, seg, args, (1, 2, 3), S)
        out = np.asarray(out).reshape(4, S, n).transpose(1, 0, 2)
        if not states:
            w = np.asarray(w)
            last = (w.reshape(self.n_state, S) if c_loop is not None
                    else w.reshape(self.n_state, S, n)[:, :, -1])
            return last.T, out
        w = np.asarray(w).reshape(self.n_state, S, n).transpose(1, 0, 2)
        # the step returns the state after each step; row k must hold the state at t_k
        w_k = np.empty_like(w)
        w_k[:, :, 0] = self.initial_state()[None, :]
        w_k[:, :, 1:] = w[:, :, :-1]
        return w_k, out


def reference_for_controller(problem, controller: Controller, t_s: np.ndarray) -> np.ndarray:
    """The reference fed to the controller at each sample: ``r(t_{k+P})`` (P = preview)."""
    P = controller.preview_samples
    Ts = problem.Ts_s
    t_ext = t_s + P * Ts
    return problem.reference_m(t_ext)


def noise_sequences(n: int, io: IOChain, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded sensor noise (m, shape (n,)) and quantiser dithers (shape (2, n), in LSB, U(-1/2, 1/2))."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(n) * io.noise_rms_m
    dither = rng.uniform(-0.5, 0.5, size=(2, n))
    return noise, dither


def _check_substeps(plant, Ts_s: float, substeps: int, integrator: str) -> None:
    """Refuse a step the integrator would need an unbounded number of sub-steps for (a voltage
    file sampled every few seconds, say): at most :data:`studio.limits.MAX_SUBSTEPS` per step
    for the run and 16 times that for its converged reference."""
    from studio.errors import StudioError
    from studio.limits import MAX_SUBSTEPS

    n_ref = 16 * substeps if integrator == "exp" else plant.reference_substeps(Ts_s)
    if substeps > MAX_SUBSTEPS or n_ref > 16 * MAX_SUBSTEPS:
        need = max(substeps, n_ref / 16)
        raise StudioError(f"a step of {Ts_s:g} s needs {need:.3g} integrator sub-steps on this "
                          f"stage, above the studio's limit MAX_SUBSTEPS = {MAX_SUBSTEPS}; use a "
                          f"step of at most {Ts_s * MAX_SUBSTEPS / need:.3g} s")


def simulate(problem, controller: Controller | None = None, *, scenarios: list[dict] | None = None,
             io: IOChain | None = None, quantize: str = "exact", seed: int | None = None,
             r_ctrl: np.ndarray | None = None, t_s: np.ndarray | None = None,
             plant=None, converge: bool = True, table_V: np.ndarray | None = None,
             states: bool = True) -> SimResult:
    """Simulate ``controller`` on ``problem`` (closed loop; open loop if the controller ignores y).

    Parameters
    ----------
    problem : studio.problem.Problem
    controller : Controller, optional
        Default: the static inverse of the reference (open loop, ``u = K r / T``).
    scenarios : list of dict, optional
        Plant-parameter overrides per scenario (default: nominal only; ``problem.scenarios()``
        for the whole variation set).
    io : IOChain, optional
        Default: the problem's chain.
    quantize : {"exact", "dither"}
    seed : int, optional
        Noise seed (default: the problem's seed).
    r_ctrl : array, optional
        What the controller receives on its ``r`` channel at each sample (default: the problem's
        reference with the controller's preview); with :class:`OpenLoopVoltage` the voltage in V.
    t_s : array, optional
        Time grid (default: the problem's).
    plant : Plant, optional
        The plant the loop runs on.  Default: ``problem.truth_plant()`` (the design model
        unless the problem has a ``[truth]``).
    states : bool
        Keep the plant states of every sample (:attr:`SimResult.states`); False saves their
        memory (a thousand scenarios of the thesis' 10 s hold 2.4 GB of states).
    converge : bool
        Check the run against its converged reference and refine the sub-steps until it agrees
        (see the module docstring); False: one run with the default sub-steps, unchecked (what
        a per-step loop that must reproduce it bit for bit needs).
    table_V : array, optional
        For a controller with a voltage table (``n_reference = 2``,
        :class:`studio.controllers.table.VoltageTable`): the table's voltage for the command at
        each sample, V, ``(N,)`` shared by the scenarios or ``(S, N)`` one per scenario.

    Returns
    -------
    SimResult
    """
    from studio.controllers.open_loop import StaticInverse

    io = io or IOChain.from_problem(problem)
    plant = plant or problem.truth_plant()
    if controller is None:
        controller = StaticInverse(control_context(problem, io))
    t = problem.time_s() if t_s is None else np.asarray(t_s, float)
    if r_ctrl is None:
        r = problem.reference_m(t)
        rc = reference_for_controller(problem, controller, t)
    else:
        r = rc = np.asarray(r_ctrl, float)
    scen = scenarios if scenarios is not None else [{}]
    rc = with_table(controller, rc, table_V, len(scen))
    pp = np.stack([plant.param_vector(s) for s in scen], axis=1)
    noise, dither = noise_sequences(len(t), io, problem.seed if seed is None else seed)
    sim = problem.simulation
    integrator = sim.integrator
    substeps = sim.substeps or plant.substeps_for(problem.Ts_s, integrator)
    _check_substeps(plant, problem.Ts_s, substeps, integrator)
    refine = converge and not sim.substeps
    while True:
        loop = ClosedLoop(plant, controller, io, problem.Ts_s, substeps=substeps,
                          quantize=quantize, integrator=integrator, jit=len(t) > 2000)
        w, out = loop.run(rc, noise, dither, pp, controller.param_vector(), states=states)
        nz = plant.n_state
        res = SimResult(t_s=t, r_m=r, x_m=out[:, 0], y_m=out[:, 1], u_V=out[:, 2],
                        u_cmd_V=out[:, 3], states=w[:, :nz] if states else None, scenarios=scen,
                        controller=controller.name)
        if not converge:
            return res
        can_refine = refine and 2 * substeps <= sim.max_substeps
        if can_refine and clearly_inaccurate(plant, problem.Ts_s, res, pp, sim.tolerance_m):
            substeps *= 2  # the same decision as the full check below, at a quarter of its cost
            continue
        acc = accuracy_check(plant, problem.Ts_s, res, pp, substeps)
        acc["tolerance_m"] = sim.tolerance_m
        acc["converged"] = bool(acc["rms_dx_m"] <= sim.tolerance_m)
        if acc["converged"] or not can_refine:
            res.accuracy = acc
            return res
        substeps *= 2
