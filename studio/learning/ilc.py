"""Iterative learning control of the applied voltage over trials of a periodic scan.

A trial is the problem's whole reference horizon, started from rest (plant at rest, hysteresis
state zero).  The set-point path of the loop is a voltage table (:mod:`studio.controllers.table`)
on top of a feedback controller, or alone (``"ff"``: no feedback).  After trial ``j`` the table is
updated from the measured error ``e_j = r - y_j`` (what the DSP sees) by

    ``v_j = v_0 + dv_j``,  ``dv_{j+1} = Q (dv_j + gamma L e_j)``,

with ``L = (J^T J + rho I)^{-1} J^T`` the norm-optimal learning filter of the design model's
lifted system ``J`` (:mod:`studio.learning.lifted`, shifted by the loop's relative delay so that
every command has an effect), ``gamma`` the learning gain and ``Q`` a zero-phase low-pass (robustness)
filter acting on the learned correction ``dv`` (not on the starting table ``v_0``, the
inverse-model or optimal feedforward, whose corners it would round).  Each variation scenario learns its own table on its own plant, as each physical stage
would, with fresh sensor noise in every trial.

Design (:func:`design_ilc`).  Every candidate ``(gamma, Q cutoff, rho)`` of a fixed, problem-
independent grid is checked on every scenario's lifted system ``J_s``: convergence is monotonic
in the 2-norm of the table when ``||Q (I - gamma L J_s)||_2 < 1``.  Among the monotonic ones the
design takes the one whose predicted worst-case RMS after the requested number of trials (the
lifted linear iteration run from each scenario's first-trial error, with the sensor's noise) is
smallest.  The prediction is a design aid; every reported RMS comes from the simulated trials.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from studio.controllers.registry import TABLE_HOSTS, with_table_feedforward
from studio.controllers.table import table_samples
from studio.errors import DesignError
from studio.learning.constrained import box_step, normal_inverse
from studio.learning.filters import _contraction, learning_filter, q_filter_matrix
from studio.learning.guard import GUARD_BACKOFF, GUARD_GROWTH, TrialGuard
from studio.learning import lifted
from studio.learning.lifted import (MEMORY_SHARE, causal_floor_rms_m, lifted_design_bytes,
                                    lifted_jacobian, relative_delay, rms_from_sample_m)

__all__ = ["ILCDesign", "ILCResult", "design_ilc", "run_ilc", "q_filter_matrix",
           "learning_filter", "learning_operators", "design_jacobian", "MAX_ILC_SAMPLES",
           "rms_from_sample_m", "causal_floor_rms_m", "lifted_design_bytes",
           "GAINS", "Q_CUTOFFS", "RHOS", "GUARD_GROWTH", "GUARD_BACKOFF"]

#: the longest trial whose learning matrices are exported to C (dense (N - m)^2 matrices on the
#: DSP: 5000 samples, 100 MB in float); the design in Python is bounded by memory instead
MAX_ILC_SAMPLES = 5000
#: learning gains tried by the design
GAINS = (1.0, 0.8, 0.6, 0.4)
#: Q-filter cutoffs tried, as fractions of the Nyquist frequency (None: no filter)
Q_CUTOFFS = (None, 0.8, 0.6, 0.4, 0.25)
#: regularisations of the learning filter, relative to ``||J||_2^2``
RHOS = (1e-6, 1e-4, 1e-2)


@dataclass
class ILCDesign:
    """The chosen learning law and the evidence for it.

    Attributes
    ----------
    gain : float
        Learning gain ``gamma``.
    q_cutoff : float or None
        Q-filter cutoff as a fraction of the Nyquist frequency (None: no filter).
    q_cutoff_Hz : float or None
        The same in Hz.
    rho_rel : float
        Regularisation of the learning filter relative to ``||J||_2^2``.
    shift : int
        The loop's relative delay in samples (commands act ``shift`` samples later).
    contraction : list of float
        ``||Q (I - gamma L J_s)||_2`` per scenario (< 1: monotonic convergence).
    predicted_rms_m : list of float
        Predicted RMS per scenario after the design's trial count (lifted linear model), m.
    candidates : list of dict
        Every candidate: its settings and predicted worst RMS, and for those checked the
        contraction per scenario (up to the first scenario at or above 1, which rejects it).
    """

    gain: float
    q_cutoff: float | None
    q_cutoff_Hz: float | None
    rho_rel: float
    shift: int
    contraction: list = field(default_factory=list)
    predicted_rms_m: list = field(default_factory=list)
    candidates: list = field(default_factory=list)
    #: what the law was certified on: the design model, its uncertainty set and the number of
    #: design scenarios (:func:`studio.tune.result.design_record`); never the truth
    certified_on: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        if not self.certified_on:
            del d["certified_on"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ILCDesign":
        """The design :meth:`to_dict` wrote (``scenarios.json``'s ``design`` of ``studio tune
        ilc --out``); ValueError naming the key that is missing or of the wrong type."""
        out = {}
        for name, kind in (("gain", float), ("rho_rel", float), ("shift", int)):
            v = d.get(name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"design.{name}: expected a finite number, got {v!r}")
            out[name] = kind(v)
        for name in ("q_cutoff", "q_cutoff_Hz"):
            v = d.get(name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not 0 < v):
                raise ValueError(f"design.{name}: expected a positive number or null, got {v!r}")
            out[name] = None if v is None else float(v)
        if not 0 < out["gain"] <= 2 or out["rho_rel"] <= 0 or out["shift"] < 0:
            raise ValueError("design: need 0 < gain <= 2, rho_rel > 0 and shift >= 0")
        return cls(contraction=list(d.get("contraction", [])),
                   predicted_rms_m=list(d.get("predicted_rms_m", [])), candidates=[],
                   certified_on=dict(d.get("certified_on") or {}), **out)


@dataclass
class ILCResult:
    """The trials of an ILC run.

    Attributes
    ----------
    controller : str
        The feedback controller under the table (``"ff"``: none).
    design : ILCDesign
    rms_m : numpy.ndarray, shape (trials + 1, S)
        RMS of ``x - r`` over the whole horizon after every trial (row 0: the starting table), m.
    tables_V : numpy.ndarray, shape (S, N)
        Each scenario's table after the last update (what the next trial would play), V.
    last : studio.simulate.SimResult
        The last simulated trial (every scenario).
    seeds : list of int
        The sensor-noise seed of every trial.
    scenarios : list of dict
    start : str
        What the first table was (``"inverse"``, ``"optimal"``, ``"zero"``).
    wall_s : float
    start_V : numpy.ndarray, shape (S, N), optional
        Each scenario's first table ``v_0``, what the learned correction is added to, V.
    dv_V : numpy.ndarray, shape (S, N - shift), optional
        Each scenario's learned correction after the last update, V: ``tables_V[:, :N - shift]
        = start_V[:, :N - shift] + dv_V``, the rest holding sample ``N - shift - 1``.
    reachable_rms_m : numpy.ndarray, shape (trials + 1, S), optional
        RMS of ``x - r`` over the samples a command can reach, ``shift`` to ``N - 1``, after
        every trial, m.  The first ``shift`` samples (the loop's relative delay: computation
        delay and hold) keep ``x = 0`` whatever the table is, so on a reference that leaves 0
        at speed they set a floor under the whole-horizon RMS that no input can lower
        (:func:`causal_floor_rms_m`); this is the error learning acts on, the usual
        trial-domain definition of lifted ILC (the error shifted by the relative degree).
    bounded_steps : list of dict
        The updates whose unconstrained step would have left the voltage range, solved within
        it instead (:mod:`studio.learning.constrained`): ``trial``, ``scenario`` and
        ``samples_at_bound``.
    voltage_range_V : tuple of float, optional
        The range every table is kept in, V (the actuator's, :func:`voltage_bounds`).
    """

    controller: str
    design: ILCDesign
    rms_m: np.ndarray
    tables_V: np.ndarray
    last: object
    seeds: list
    scenarios: list
    start: str
    wall_s: float = 0.0
    start_V: np.ndarray | None = None
    dv_V: np.ndarray | None = None
    reachable_rms_m: np.ndarray | None = None
    bounded_steps: list = field(default_factory=list)
    voltage_range_V: tuple | None = None
    #: the trial-to-trial guard (:class:`studio.learning.guard.TrialGuard`): its settings and
    #: back-offs (``trial`` whose measured error grew, ``scenario``, ``measured_rms_m``,
    #: ``best_rms_m`` and the ``gain`` after it)
    guard: dict = field(default_factory=dict)

    @property
    def worst_rms_m(self) -> float:
        """Worst RMS over the scenarios in the last trial, m."""
        return float(np.max(self.rms_m[-1]))

    def to_dict(self) -> dict:
        out = {"controller": self.controller, "start": self.start,
               "design": self.design.to_dict(), "trials": int(self.rms_m.shape[0] - 1),
               "rms_m_per_trial": self.rms_m.tolist(), "worst_rms_m": self.worst_rms_m,
               "nominal_rms_m": float(self.rms_m[-1, 0]), "seeds": list(self.seeds),
               "scenarios": list(self.scenarios), "wall_s": self.wall_s}
        if self.voltage_range_V is not None:
            out.update({"voltage_range_V": list(self.voltage_range_V),
                        "bounded_steps": list(self.bounded_steps)})
        if self.guard:
            out["guard"] = dict(self.guard)
        if self.reachable_rms_m is not None:
            out.update({"reachable_from_sample": int(self.design.shift),
                        "reachable_rms_m_per_trial": self.reachable_rms_m.tolist(),
                        "reachable_worst_rms_m": float(np.max(self.reachable_rms_m[-1]))})
        return out


def trial_seed(problem_seed: int, trial: int) -> int:
    """The sensor-noise seed of trial ``trial`` (0: the starting table), from the problem's.

    The constant keeps these streams apart from the other seeded steps derived from the same
    problem seed (tuning, identification)."""
    return int(np.random.SeedSequence([int(problem_seed), 4110, int(trial)]).generate_state(1)[0])


def inverse_table(problem, context) -> np.ndarray:
    """The inverse-model feedforward's commands along the reference (V), as a starting table."""
    from studio.controllers.feedforward import FeedForward
    from studio.simulate import reference_for_controller

    ff = FeedForward(context)
    t = problem.time_s()
    rc = reference_for_controller(problem, ff, t)
    s, p = ff.init(), ff.param_vector()
    u = np.empty(len(t))
    step = ff.function()
    for k in range(len(t)):
        uk, s = step(s, rc[k], 0.0, p)
        u[k] = float(uk)
    return u


class _Trials:
    """Simulates trials of a table-driven loop on the problem's truth plant, per scenario."""

    def __init__(self, problem, host, scenarios):
        self.problem, self.host, self.scenarios = problem, host, scenarios

    def run(self, tables, seed):
        from studio.simulate import simulate

        res = simulate(self.problem, self.host, scenarios=self.scenarios, table_V=tables,
                       seed=seed)
        res.require_finite("an ILC trial")
        return res


def _linearised(problem, host, plant, scenarios, tables, seed):
    """Each scenario's lifted matrix along its trajectory with its table, and the loop data."""
    from studio.simulate import (ClosedLoop, IOChain, noise_sequences, reference_for_controller,
                                 with_table)

    io = IOChain.from_problem(problem)
    loop = ClosedLoop(plant, host, io, problem.Ts_s, quantize="dither")
    t = problem.time_s()
    rc = reference_for_controller(problem, host, t)
    noise, dither = noise_sequences(len(t), io, seed)
    out = []
    for s, v in zip(scenarios, tables):
        r_in = with_table(host, rc, v, 1)
        pp = plant.param_vector(s)
        w, _ = loop.run(r_in, noise, dither, pp, host.param_vector())
        J = lifted_jacobian(loop, w[0], r_in, noise, dither, pp, host.param_vector())
        if not np.all(np.isfinite(J)):
            raise DesignError(_diverging(host, s))
        out.append(J)
    return out


def _diverging(host, scenario: dict) -> str:
    """Why the learning cannot be designed: the loop under the table diverges when linearised
    along its trial (an unstable feedback, the default gains of another stage, say), so its
    lifted matrix overflows and no learning law can be derived from it."""
    from studio.controllers.analysis import loop_analysis

    base = host.name[:-len("-table")] if host.name.endswith("-table") else host.name
    where = "the design model" if not scenario else f"scenario {scenario}"
    why = ""
    try:
        la = loop_analysis(host)
        if not la.stable:
            gm = la.gain_margin_dB
            why = (f"; its nominal linearised loop is unstable (largest closed-loop pole "
                   f"|z| = {np.max(np.abs(la.poles)):.3g}"
                   + (f", gain margin {gm:.1f} dB" if np.isfinite(gm) else "") + ")")
    except Exception:  # noqa: BLE001 - the diagnosis is an addition to the message
        pass
    return (f"ilc: the loop of {base} under the table diverges on {where} (its linearisation "
            f"along the first trial overflows){why}: its parameters do not stabilise this "
            "stage; give the feedback parameters that do, or learn without feedback (base ff)")


def design_jacobian(problem, host, start_V, seed: int) -> np.ndarray:
    """The design model's lifted matrix ``J`` (N x N, m/V) along the trajectory of the first
    table ``start_V`` (V), with the sensor noise of seed ``seed`` (trial 0's,
    :func:`trial_seed`): what :func:`run_ilc` derives its learning filter from."""
    v = np.asarray(start_V, dtype=float).reshape(1, -1)
    return _linearised(problem, host, problem.plant(), [{}], v, seed)[0]


def learning_operators(Jd: np.ndarray, design: ILCDesign) -> tuple[np.ndarray, np.ndarray]:
    """The learning law's matrices ``(L, Q)``, both ``(N - m) x (N - m)``, ``m = design.shift``.

    ``L`` (V/m) is :func:`learning_filter` of the shifted design matrix ``Jd[m:, :N - m]``,
    ``Q`` (dimensionless) :func:`q_filter_matrix` at ``design.q_cutoff`` (the identity for
    None); the update is ``dv_next = Q (dv + gain L e[m:])``."""
    n, m = Jd.shape[0], int(design.shift)
    if not 0 <= m < n:
        raise DesignError(f"ilc: shift {m} leaves nothing to learn in a trial of {n} samples")
    return (learning_filter(Jd[m:, :n - m], design.rho_rel),
            q_filter_matrix(n - m, design.q_cutoff))


def _noise_rms(problem) -> float:
    """What the learning sees of the sensor per sample: noise and ADC rounding, m RMS."""
    sensor = problem.sensor
    lsb = 0.0 if sensor.ideal else sensor.adc_lsb_m
    return float(np.hypot(sensor.noise_rms_m, lsb / np.sqrt(12.0)))


def design_ilc(J_design: np.ndarray, J_scen: list, e0: list, trials: int, noise_rms_m: float,
               Ts_s: float, seed: int = 0, gains=GAINS, cutoffs=Q_CUTOFFS, rhos=RHOS,
               progress=None) -> ILCDesign:
    """Choose the learning gain, Q cutoff and regularisation (see the module docstring).

    Parameters
    ----------
    J_design : numpy.ndarray, (N, N)
        The design model's lifted matrix (m/V).
    J_scen : list of numpy.ndarray
        The lifted matrix (m/V) of every design scenario (the design model under its
        uncertainty): the certificate must hold on each.
    e0 : list of numpy.ndarray
        The error ``r - x`` of the first trial on every design scenario (m), simulated on the
        design model: the prediction's start.
    trials : int
        Trials the prediction runs.
    noise_rms_m : float
        Measurement noise per sample, m RMS.
    Ts_s : float
        Control period, s (for the cutoff in Hz).

    Returns
    -------
    ILCDesign

    Raises
    ------
    DesignError
        No candidate converges monotonically on every scenario.
    """
    m = relative_delay(J_design)
    n = J_design.shape[0]
    Jd = J_design[m:, :n - m]
    Js = [J[m:, :n - m] for J in J_scen]
    es = [np.asarray(e)[m:] for e in e0]
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((trials, n - m)) * noise_rms_m
    qs = {c: q_filter_matrix(n - m, c) for c in cutoffs}
    combos = [(c, g) for c in cutoffs for g in gains]
    cands = []
    for rho in rhos:
        L = learning_filter(Jd, rho)
        pred = np.zeros((len(combos), len(Js)))
        for si, (J, e) in enumerate(zip(Js, es)):
            # every (Q, gain) at once: the lifted iteration of the module docstring from dv = 0
            dv = np.zeros((n - m, len(combos)))
            for j in range(trials):
                step = dv + np.array([g for _, g in combos]) * (
                    L @ (e[:, None] - J @ dv + noise[j][:, None]))
                for ci, c in enumerate(cutoffs):
                    cols = [k for k, (cc, _) in enumerate(combos) if cc == c]
                    dv[:, cols] = qs[c] @ step[:, cols]
            pred[:, si] = np.sqrt(np.mean((e[:, None] - J @ dv) ** 2, axis=0))
        for k, (c, g) in enumerate(combos):
            cands.append({"gain": g, "q_cutoff": c, "rho_rel": rho,
                          "predicted_worst_rms_m": float(pred[k].max()),
                          "predicted_rms_m": pred[k].tolist(), "_L": L})
    cands.sort(key=lambda d: d["predicted_worst_rms_m"])
    for d in cands:
        rad = []
        for J in Js:   # a scenario at or above 1 rejects the candidate: the rest is not needed
            rad.append(_contraction(qs[d["q_cutoff"]], d["gain"], d["_L"], J))
            if rad[-1] >= 1.0:
                break
        d["contraction"] = rad
        if progress:
            progress(f"ILC candidate gamma={d['gain']}, Q={d['q_cutoff']}, rho={d['rho_rel']}: "
                     f"predicted worst {d['predicted_worst_rms_m'] * 1e9:.3f} nm, "
                     f"contraction {max(rad):.4f}")
        if max(rad) < 1.0:
            break
    else:
        raise DesignError("no learning gain and Q filter converge monotonically on every "
                          "design scenario; narrow the design-side uncertainty ([variation] or "
                          "[design_variation]) or use a feedback controller under the table")
    listed = [{k: v for k, v in c.items() if not k.startswith("_")} for c in cands]
    nyq = 0.5 / Ts_s
    return ILCDesign(gain=d["gain"], q_cutoff=d["q_cutoff"],
                     q_cutoff_Hz=None if d["q_cutoff"] is None else d["q_cutoff"] * nyq,
                     rho_rel=d["rho_rel"], shift=m, contraction=d["contraction"],
                     predicted_rms_m=d["predicted_rms_m"], candidates=listed)


def run_ilc(problem, controller: str = "ff", params: dict | None = None, *, trials: int = 10,
            start: str = "inverse", start_table_V: np.ndarray | None = None,
            scenarios: list | None = None, seed: int | None = None, design: ILCDesign | None = None,
            progress=None, trial_runner=None, on_design=None, constrained: bool = True,
            guard: bool = True, **options) -> ILCResult:
    """Learn each scenario's voltage table over ``trials`` trials.

    Parameters
    ----------
    problem : studio.problem.Problem
    controller : str
        The feedback under the table: one of :data:`studio.controllers.table.TABLE_HOSTS`
        (``"ff"``: none, the table alone).
    params : dict, optional
        The feedback controller's parameters (a tuned controller's; ``ff_*`` are dropped).
    trials : int
        Learning trials after the first (>= 1).
    start : {"inverse", "optimal", "zero"}
        The first table: the inverse-model feedforward's commands, ``start_table_V`` (the
        optimal feedforward's, say), or zero.
    start_table_V : numpy.ndarray, optional
        The first table (V) for ``start="optimal"``: ``(N,)`` or ``(S, N)``.
    scenarios : list of dict, optional
        Default: ``problem.scenarios()`` (nominal first).
    seed : int, optional
        Default: the problem's seed; trial ``j`` uses :func:`trial_seed`.
    design : ILCDesign, optional
        A fixed learning law (default: :func:`design_ilc`).
    progress : callable, optional
        Called with one line per trial.
    trial_runner : callable, optional
        Runs the trials somewhere else than in simulation (a device, say):
        ``trial_runner(table_V (1, N), seed) -> result`` with ``r_m`` (N,), ``x_m`` and ``y_m``
        (1, N), m: one stage, whose RMS is that of its ``x_m``.  The learning law is still
        designed over ``scenarios`` in simulation (unless ``design`` is given); the result then
        has one scenario, the runner's, with empty overrides.
    on_design : callable, optional
        Called with the :class:`ILCDesign` once it is known (before the first learning trial).
    constrained : bool
        When an update would take a table out of the actuator's voltage range: solve the
        norm-optimal step within the range (True, :func:`studio.learning.constrained.box_step`)
        or clip the updated table to it (False: the plain projection, which keeps asking for the
        voltage the actuator cannot give; for comparison).
    guard : bool
        Watch each stage's measured error trial to trial and back off when it grows
        (:class:`studio.learning.guard.TrialGuard`; its back-offs are in the result).
    **options
        Structural options of the feedback controller (``filter_order=``...).

    Returns
    -------
    ILCResult
    """
    from studio.simulate import control_context
    from studio.tune.optimal_ff import voltage_bounds

    t0 = time.perf_counter()
    if controller not in TABLE_HOSTS:
        raise DesignError(f"ilc: controller '{controller}' has no set-point path for a table; "
                          f"use one of {', '.join(TABLE_HOSTS)}")
    if int(trials) < 1:
        raise DesignError("ilc: trials must be at least 1")
    n = len(problem.time_s())
    ctx = control_context(problem)
    host = with_table_feedforward(controller, ctx, params, **options)
    scen = list(scenarios if scenarios is not None else problem.scenarios())
    S = len(scen)
    need = lifted_design_bytes(n, S if design is None else 1)
    have = lifted.physical_memory_bytes()
    if have is not None and need > MEMORY_SHARE * have:
        raise DesignError(f"ilc: a trial of {n} samples over {S} scenarios needs about "
                          f"{need / 1e9:.1f} GB of dense lifted matrices, above "
                          f"{100 * MEMORY_SHARE:.0f} % of this machine's {have / 1e9:.1f} GB; "
                          "shorten [reference] duration_s to a few periods or vary fewer "
                          "[variation] parameters")
    base_seed = problem.seed if seed is None else int(seed)
    if start == "inverse":
        v0 = inverse_table(problem, ctx)
    elif start == "optimal":
        if start_table_V is None:
            raise DesignError("ilc: start='optimal' needs start_table_V (the optimal voltage)")
        v0 = np.asarray(start_table_V, float)
    elif start == "zero":
        v0 = np.zeros(n)
    else:
        raise DesignError(f"ilc: unknown start '{start}'; use inverse, optimal or zero")
    tables = np.broadcast_to(v0, (S, n)).copy()
    seeds = [trial_seed(base_seed, 0)]
    run = _Trials(problem, host, scen).run
    if trial_runner is None:
        res = run(tables, seeds[0])
    Jd = design_jacobian(problem, host, tables[0], seeds[0])
    if design is None:
        # certified on the design model under its uncertainty (the design view's scenarios),
        # never on the truth: a user has the model and the trials, not the stage's J
        from studio.tune.result import design_record

        dview = problem.design_view()
        dscen = dview.scenarios()
        Js = [Jd] + _linearised(problem, host, problem.plant(), dscen[1:],
                                np.broadcast_to(tables[0], (len(dscen) - 1, n)), seeds[0])
        # the prediction starts from the design model's first trial in every design scenario,
        # so that the law is a function of the model and its uncertainty alone
        pred = _Trials(dview, host, dscen).run(np.broadcast_to(tables[0], (len(dscen), n)),
                                               seeds[0])
        e0 = [pred.r_m - pred.x_m[i] for i in range(len(dscen))]
        design = design_ilc(Jd, Js, e0, int(trials), _noise_rms(problem), problem.Ts_s,
                            seed=base_seed, progress=progress)
        design.certified_on = design_record(dview)
    if on_design is not None:
        on_design(design)
    if trial_runner is not None:   # one stage, elsewhere: its own first trial
        run, scen, S = trial_runner, [{}], 1
        tables = tables[:1].copy()
        res = run(tables, seeds[0])
    rms = [np.sqrt(np.mean((res.x_m - res.r_m) ** 2, axis=1))]
    m = design.shift
    reach = [rms_from_sample_m(res.r_m, res.x_m, m)]
    if progress:
        progress(f"ilc trial 0 (start: {start}): worst {rms[0].max() * 1e9:.2f} nm RMS")
    L, Q = learning_operators(Jd, design)
    v_start = tables.copy()
    dv = np.zeros((S, n - m))
    lo, hi = voltage_bounds(problem)
    Hinv, bounded = None, []
    watch = TrialGuard(S, design.gain, m, enabled=guard)
    for j in range(1, int(trials) + 1):
        e = res.r_m[None, :] - res.y_m   # measured: what the controller sees
        e, dv = watch.check(j - 1, e, dv, progress)
        step = e[:, m:] @ L.T
        v_now = v_start[:, :n - m] + dv
        out = (v_now + step > hi) | (v_now + step < lo)
        for i in np.flatnonzero(out.any(axis=1)):
            # the table would leave the voltage range: the norm-optimal step within it
            if Hinv is None and constrained:
                Hinv = normal_inverse(Jd[m:, :n - m], design.rho_rel)
            active = int(np.sum(out[i]))
            if constrained:
                step[i], active = box_step(Hinv, step[i], lo - v_now[i], hi - v_now[i])
            bounded.append({"trial": j, "scenario": int(i), "samples_at_bound": active,
                            "constrained": bool(constrained)})
        dv = (dv + watch.gains[:, None] * step) @ Q.T
        tables = v_start.copy()
        tables[:, :n - m] += dv
        if bounded:   # the Q filter may round a clipped corner past the range
            tables[:, :n - m] = np.clip(tables[:, :n - m], lo, hi)
            dv = tables[:, :n - m] - v_start[:, :n - m]
        tables[:, n - m:] = tables[:, n - m - 1:n - m]   # never acts within the horizon
        seeds.append(trial_seed(base_seed, j))
        res = run(tables, seeds[-1])
        rms.append(np.sqrt(np.mean((res.x_m - res.r_m) ** 2, axis=1)))
        reach.append(rms_from_sample_m(res.r_m, res.x_m, m))
        if progress:
            progress(f"ilc trial {j}/{trials}: worst {rms[-1].max() * 1e9:.3f} nm RMS, nominal "
                     f"{rms[-1][0] * 1e9:.3f} nm (from sample {m}: worst "
                     f"{reach[-1].max() * 1e9:.3f} nm)")
    return ILCResult(controller=controller, design=design, rms_m=np.array(rms), tables_V=tables,
                     last=res, seeds=seeds, scenarios=scen, start=start,
                     wall_s=time.perf_counter() - t0, start_V=v_start, dv_V=dv,
                     reachable_rms_m=np.array(reach), bounded_steps=bounded,
                     voltage_range_V=(lo, hi), guard=watch.to_dict())


def applied_table(problem, u_applied_V) -> np.ndarray:
    """The table that applies ``u_applied_V`` through the problem's computation delay."""
    return table_samples(u_applied_V, problem.sensor.delay_samples)
