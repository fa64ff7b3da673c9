"""``studio device identify|play|learn``: a design taken to a PI controller.

- :func:`identify_on_device` plays the problem's identification excitation
  (:func:`studio.identify.synthetic.excitation`, the same voltage ``studio datagen`` simulates)
  through the wave generator and writes what the data recorder saw as a record for
  ``studio identify`` (``t_s,u_V,x_m``: the output voltage and the measured position).
- :func:`play_on_device` plays a wave table (a ``table.json`` of ``studio tune ilc`` or ``studio
  device learn``, the optimal feedforward, or the inverse-model feedforward of the reference) for
  N cycles of the problem's horizon and returns the trace and its RMS.
- :func:`learn_on_device` runs the ILC trials of :func:`studio.learning.ilc.run_ilc` on the
  device: play, record, update on the host, upload.  The learning law is the one ``studio tune
  ilc`` designs for the problem (over its variation scenarios, in simulation) or one read from
  a ``studio tune ilc --out`` directory; the device is one stage, learning its own table.

What a device measures
----------------------
A controller records its output voltage and its sensor's position; it has no other measure of
the displacement.  Every trace from a device therefore holds the recorded position as both
``y_m`` and ``x_m``, and every RMS reported here is that of ``r - y`` (tracking error plus sensor
noise and ADC rounding), where the studio's simulations report ``r - x``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from studio.errors import StudioError

__all__ = ["DeviceTrace", "identify_on_device", "play_on_device", "learn_on_device",
           "write_run", "trace_columns", "feedforward_table", "STOP_RISE"]

#: ``learn`` stops when a trial's RMS exceeds the best so far by this factor (divergence)
STOP_RISE = 1.5


@dataclass
class DeviceTrace:
    """A played table and what the recorder saw, per control period (m, V, s).

    ``x_m`` is the recorded position, as ``y_m`` (see the module docstring)."""

    t_s: np.ndarray
    r_m: np.ndarray
    y_m: np.ndarray
    u_V: np.ndarray
    table_V: np.ndarray
    cycles: int
    rms_per_cycle_m: list = field(default_factory=list)

    @property
    def x_m(self) -> np.ndarray:
        return self.y_m

    @property
    def rms_m(self) -> float:
        """RMS of ``r - y`` over the whole run, m."""
        return float(np.sqrt(np.mean((self.r_m - self.y_m) ** 2)))

    def to_dict(self) -> dict:
        return {"cycles": self.cycles, "n_points": int(self.table_V.size),
                "rms_m": self.rms_m, "rms_per_cycle_m": list(self.rms_per_cycle_m),
                "rms_of": "r - y (the recorded position)"}


def _trace(problem, table_V, rec, cycles: int) -> DeviceTrace:
    n = table_V.size
    r = np.tile(problem.reference_m(problem.time_s()), cycles)
    if r.size != rec.y_m.size:
        raise StudioError(f"the table has {n} points but the problem's horizon has "
                          f"{problem.time_s().size}; play a table made for this problem")
    per = [float(np.sqrt(np.mean((r[i * n:(i + 1) * n] - rec.y_m[i * n:(i + 1) * n]) ** 2)))
           for i in range(cycles)]
    return DeviceTrace(t_s=rec.t_s, r_m=r, y_m=rec.y_m, u_V=rec.u_V, table_V=table_V,
                       cycles=cycles, rms_per_cycle_m=per)


def trace_columns(trace: DeviceTrace) -> dict:
    """``t_s,r_m,x_m,y_m,u_V`` of a device run (``x_m`` = ``y_m``, see the module docstring)."""
    return {"t_s": trace.t_s, "r_m": trace.r_m, "x_m": trace.x_m, "y_m": trace.y_m,
            "u_V": trace.u_V}


def write_run(directory, problem, session, traces: list, document: dict, *, table_V=None,
              source: str = "device-learn", force: bool = False):
    """Write a device run into ``directory`` at once (:class:`studio.outputs.StagedDirectory`):
    ``<i>.csv`` per played table (``t_s,r_m,x_m,y_m,u_V``), ``device.json`` (the problem, the
    controller's identity, the ``[device]`` settings, every RMS and ``document``) and, with
    ``table_V``, ``table.json`` (a wave-table file for ``studio device play`` and ``studio
    codegen table``)."""
    import json

    from studio.controllers.table_file import table_document, table_text
    from studio.outputs import StagedDirectory, csv_text, json_safe

    doc = {"problem": problem.name, "problem_sha256": problem.sha256, "seed": problem.seed,
           "Ts_s": float(problem.Ts_s), "device": session.identity,
           "device_spec": session.spec.to_dict(),
           "columns": ["t_s", "r_m", "x_m", "y_m", "u_V"],
           "x_m": "the recorded position (a device measures nothing else), as y_m",
           "runs": [dict(t.to_dict(), file=f"{i}.csv") for i, t in enumerate(traces)]}
    doc.update(document)
    with StagedDirectory(directory, force=force, what="a device run") as stage:
        for i, t in enumerate(traces):
            (stage.path / f"{i}.csv").write_text(csv_text(trace_columns(t)))
        if table_V is not None:
            tdoc = table_document(table_V, problem, period_s=problem.Ts_s, source=source,
                                  base="ff", result={k: v for k, v in document.items()
                                                     if k.endswith("rms_m")})
            (stage.path / "table.json").write_text(table_text(tdoc))
        (stage.path / "device.json").write_text(json.dumps(json_safe(doc), indent=2) + "\n")
        return stage.publish()


def identify_on_device(problem, session, path, *, seed: int | None = None,
                       duration_s: float | None = None, force: bool = False) -> dict:
    """Play the identification excitation, write the record to ``path`` (``t_s,u_V,x_m``).

    Returns
    -------
    dict
        ``{"path", "n_samples", "excitation", "seed"}``.
    """
    from studio.identify.data import write_record
    from studio.identify.synthetic import excitation
    from studio.outputs import check_out_file

    check_out_file(path, force)
    Ts = problem.Ts_s
    duration = problem.identification.duration_s if duration_s is None else float(duration_s)
    n = int(round(duration / Ts)) + 1
    if n < 10:
        raise StudioError(f"the record must last at least ten periods ({10 * Ts:g} s)")
    seed = problem.seed if seed is None else int(seed)
    u, spec = excitation(problem, np.arange(n) * Ts, seed)
    rec = session.play(u, cycles=1)
    write_record(path, rec.t_s, rec.u_V, rec.y_m, force=force)
    return {"path": str(path), "n_samples": n, "excitation": spec, "seed": seed}


def feedforward_table(problem, kind: str) -> np.ndarray:
    """The table of the inverse-model (``"inverse"``) or optimal (``"optimal"``) feedforward
    along the problem's reference (V)."""
    from studio.simulate import control_context

    if kind == "inverse":
        from studio.learning.ilc import inverse_table

        return inverse_table(problem, control_context(problem))
    if kind == "optimal":
        from studio.learning.ilc import applied_table
        from studio.tune.optimal_ff import optimal_feedforward

        return applied_table(problem, optimal_feedforward(problem, scenarios=[{}]).u_cmd_V)
    raise StudioError(f"unknown feedforward {kind!r}; use inverse or optimal")


def play_on_device(problem, session, table_V, cycles: int = 1) -> DeviceTrace:
    """Play ``table_V`` (one point per control period of the problem's horizon) ``cycles``
    times; the trace and its RMS against the reference repeated as often."""
    v = np.asarray(table_V, float)
    if v.ndim != 1 or v.size != problem.time_s().size:
        raise StudioError(f"the table has {v.size} points but the problem's horizon has "
                          f"{problem.time_s().size}; play a table made for this problem")
    rec = session.play(v, cycles=int(cycles))
    return _trace(problem, v, rec, int(cycles))


class _DeviceTrials:
    """``run_ilc``'s trial runner on a device: one stage, one table per trial."""

    def __init__(self, problem, session, progress):
        self.problem, self.session, self.progress = problem, session, progress
        self.traces = []
        self.best_rms_m = np.inf

    def __call__(self, tables, seed):
        trace = play_on_device(self.problem, self.session, np.asarray(tables)[0], 1)
        self.traces.append(trace)
        rms = trace.rms_m
        if len(self.traces) > 1 and rms > STOP_RISE * self.best_rms_m:
            raise _Diverged(rms, self.best_rms_m)
        self.best_rms_m = min(self.best_rms_m, rms)
        return _Run(trace)


class _Run:
    """A device trial in the shape ``run_ilc`` reads (one scenario)."""

    def __init__(self, trace: DeviceTrace):
        self.r_m, self.x_m, self.y_m = trace.r_m, trace.y_m[None, :], trace.y_m[None, :]


class _Diverged(Exception):
    def __init__(self, rms, best):
        super().__init__(f"trial RMS {rms * 1e9:.3g} nm is above {STOP_RISE:g} x the best "
                         f"{best * 1e9:.3g} nm")


@dataclass
class LearnResult:
    """The trials of ``learn`` on a device.

    Attributes
    ----------
    rms_m : list of float
        Every played trial's RMS of ``r - y``, m (index 0: the starting table).
    tables_V : list of numpy.ndarray
        The table of every played trial, V.
    best : int
        The trial with the smallest RMS (its table is the result).
    stopped : str
        Why the trials ended.
    design : dict
        The learning law.
    """

    rms_m: list
    tables_V: list
    traces: list
    best: int
    stopped: str
    design: dict

    def to_dict(self) -> dict:
        return {"rms_m_per_trial": list(self.rms_m), "best_trial": self.best,
                "best_rms_m": float(self.rms_m[self.best]), "stopped": self.stopped,
                "trials_played": len(self.rms_m), "design": self.design,
                "rms_of": "r - y (the recorded position)"}


def learn_on_device(problem, session, *, trials: int = 10, start: str = "inverse",
                    design=None, target_rms_m: float | None = None, progress=None) -> LearnResult:
    """ILC trials on the device (see the module docstring); stops after ``trials`` updates,
    when a trial reaches ``target_rms_m``, or when a trial's RMS rises above
    :data:`STOP_RISE` x the best (the table of the best trial is kept).  An error or an
    interrupt after some trials carries them as its ``partial_learning`` (a
    :class:`LearnResult`), so that the caller can still write them."""
    from studio.learning.ilc import run_ilc

    runner = _DeviceTrials(problem, session, progress)
    if target_rms_m is not None:
        inner = runner.__call__

        def runner_with_target(tables, seed):
            out = inner(tables, seed)
            if runner.traces[-1].rms_m <= target_rms_m:
                raise _Reached()
            return out
        run = runner_with_target
    else:
        run = runner
    stopped = f"{int(trials)} trials"
    used = {}
    try:
        run_ilc(problem, "ff", None, trials=int(trials), start=start, design=design,
                progress=progress, trial_runner=run,
                on_design=lambda d: used.update(d.to_dict()))
    except _Reached:
        stopped = f"reached the target {target_rms_m * 1e9:.3g} nm RMS"
    except _Diverged as exc:
        stopped = f"diverging: {exc}; kept the best trial"
    except BaseException as exc:   # a device error, Ctrl-C: the trials played are not lost
        if runner.traces:
            why = str(exc)[:200] or type(exc).__name__
            exc.partial_learning = _result(runner.traces, f"interrupted: {why}", used)
        raise
    if not runner.traces:
        raise StudioError("no trial was played")
    return _result(runner.traces, stopped, used)


def _result(traces, stopped: str, design: dict) -> "LearnResult":
    rms = [t.rms_m for t in traces]
    design = {k: v for k, v in design.items() if k != "candidates"}
    return LearnResult(rms_m=rms, tables_V=[t.table_V for t in traces], traces=list(traces),
                       best=int(np.argmin(rms)), stopped=stopped, design=design)


class _Reached(Exception):
    pass
