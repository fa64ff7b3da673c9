"""``studio simulate``: the problem's stage in open loop, or driven by a recorded voltage.

Without ``--voltage`` the reference of the problem is applied through the static inverse
``u = K r / T`` and the problem's whole I/O chain (DAC, amplifier clip, sensor noise and ADC, one
sample of delay).  With ``--voltage FILE`` (CSV ``t_s,u_V``, uniform step; extra columns such as
a record's ``x_m`` are ignored) that voltage is applied *at the actuator* through the direct chain
(no DAC, no clip, no delay), on the file's own time grid.

``--out`` writes ``t_s,u_V,x_m``: row k is the true position ``x(t_k)`` and the voltage held over
``[t_k, t_k + Ts)``; row 0 is the initial state (the stage at rest).

The flow lives in :func:`run_simulation` (a controller may be passed in), so the command stays a
thin wrapper: load, simulate, summarise, write.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from studio.commands._common import (
    add_force, add_json, add_problem, filter_order_type, load, seed_type)
from studio.outputs import check_out_file
from studio.errors import DataError, StudioError

__all__ = ["add_parser", "run", "run_simulation", "read_voltage", "simulation_summary",
           "VoltageRecord"]

#: signals whose ``frequency_Hz`` option is the repetition rate (period 1/f) of the reference


@dataclasses.dataclass(frozen=True)
class VoltageRecord:
    """A validated voltage sequence at the actuator.

    Attributes
    ----------
    t_s : numpy.ndarray
        Sample times in s, uniform step.
    u_V : numpy.ndarray
        Voltage in V, held over ``[t_k, t_k + Ts)``.
    path : str
        The file it was read from.
    """

    t_s: np.ndarray
    u_V: np.ndarray
    path: str = ""

    @property
    def Ts_s(self) -> float:
        """Mean sampling step in s."""
        return float((self.t_s[-1] - self.t_s[0]) / (self.t_s.size - 1))


def read_voltage(path, u_min_V: float | None = None, u_max_V: float | None = None,
                 min_samples: int = 10) -> VoltageRecord:
    """Read and validate a voltage CSV (header with ``t_s`` and ``u_V``).

    The checks are those of :func:`studio.identify.data.load_record` (uniform step within
    :data:`studio.identify.data.STEP_RTOL` of the median, increasing time, finite numbers), and
    the voltage must lie within the actuator's limits when they are given.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file.
    u_min_V, u_max_V : float, optional
        Allowed voltage range at the actuator, V.
    min_samples : int
        Fewest samples accepted.

    Returns
    -------
    VoltageRecord

    Raises
    ------
    DataError
        One line naming the file, the line and the fix.
    """
    from studio.identify.data import STEP_RTOL, _is_number

    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise DataError("voltage file not found; pass a CSV with header t_s,u_V", where=where)
    from studio.limits import MAX_RECORD_BYTES, MAX_RECORD_ROWS

    if p.stat().st_size > MAX_RECORD_BYTES:
        raise DataError(f"larger than the studio's limit MAX_RECORD_BYTES = "
                        f"{MAX_RECORD_BYTES / 2 ** 20:.0f} MB; use a shorter voltage sequence",
                        where=where)
    try:
        with open(p, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"cannot read the file as CSV text ({exc}); save it as CSV",
                        where=where) from None
    if not rows:
        raise DataError("empty file; expected a header line t_s,u_V and data rows", where=where)
    if len(rows) - 1 > MAX_RECORD_ROWS:
        raise DataError(f"{len(rows) - 1} rows, above the studio's limit MAX_RECORD_ROWS = "
                        f"{MAX_RECORD_ROWS}; use a shorter voltage sequence", where=where)
    header = [c.strip() for c in rows[0]]
    if all(_is_number(c) for c in header if c):
        raise DataError("line 1 is data, not a header; insert the header line t_s,u_V",
                        where=where)
    missing = [c for c in ("t_s", "u_V") if c not in header]
    if missing:
        raise DataError(f"line 1 (header): missing column(s) {', '.join(missing)}; found "
                        f"'{','.join(header)}', expected t_s,u_V", where=where)
    it, iu = header.index("t_s"), header.index("u_V")
    t, u = [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DataError(f"line {line}: {len(row)} cell(s), the header has {len(header)}; fix "
                            "the row's separators or remove it", where=where)
        vals = []
        for j, name in ((it, "t_s"), (iu, "u_V")):
            cell = row[j].strip()
            try:
                v = float(cell)
            except ValueError:
                raise DataError(f"line {line}, column {name}: non-numeric value {cell!r}; write a "
                                "number (decimal point '.', no units)", where=where) from None
            if not math.isfinite(v):
                raise DataError(f"line {line}, column {name}: {cell!r} is not finite; remove or "
                                "fill the sample", where=where)
            vals.append(v)
        t.append(vals[0])
        u.append(vals[1])
    if len(t) < min_samples:
        raise DataError(f"{len(t)} data row(s), fewer than the {min_samples} required; use a "
                        "longer voltage sequence", where=where)
    t_arr, u_arr = np.array(t), np.array(u)
    dt = np.diff(t_arr)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0]) + 2
        raise DataError(f"data row {k}: time {t_arr[k - 1]!r} s is not after the previous "
                        f"{t_arr[k - 2]!r} s; sort the rows by t_s and remove duplicates",
                        where=where)
    med = float(np.median(dt))
    bad = np.flatnonzero(np.abs(dt - med) > STEP_RTOL * med)
    if bad.size:
        k = int(bad[0]) + 2
        raise DataError(f"data row {k}: time step {float(dt[k - 2])!r} s differs from the median "
                        f"step {med!r} s by more than {STEP_RTOL:g} relative; resample the "
                        "voltage to a uniform step", where=where)
    for lim, cmp, word in ((u_min_V, np.less, "below"), (u_max_V, np.greater, "above")):
        if lim is None:
            continue
        out = np.flatnonzero(cmp(u_arr, lim))
        if out.size:
            k = int(out[0]) + 1
            raise DataError(f"data row {k}: u_V = {u_arr[k - 1]!r} V is {word} the actuator limit "
                            f"{lim!r} V of the problem; scale the voltage into "
                            f"[{u_min_V!r}, {u_max_V!r}] V", where=where)
    return VoltageRecord(t_s=t_arr, u_V=u_arr, path=where)


def run_simulation(problem, controller=None, *, voltage: VoltageRecord | None = None,
                   scenarios: list[dict] | None = None, seed: int | None = None,
                   quantize: str = "exact", table_V=None):
    """Simulate ``problem`` with ``controller``, or with a voltage at the actuator.

    Parameters
    ----------
    problem : studio.problem.Problem
        The stage, its I/O chain and its reference.
    controller : studio.controllers.base.Controller, optional
        Default: the static inverse ``u = K r / T`` (open loop).  Ignored with ``voltage``.
    voltage : VoltageRecord, optional
        Drive the stage with this voltage (V, at the actuator) through the direct chain on its
        own time grid (its step replaces the problem's control period).
    scenarios : list of dict, optional
        Plant-parameter overrides (default: nominal only; ``problem.scenarios()`` for the
        variation set).
    seed : int, optional
        Sensor-noise seed (default: the problem's).
    quantize : {"exact", "dither"}
        Quantiser model.
    table_V : numpy.ndarray, optional
        The voltage table of a controller with one (``--feedforward optimal``), V.

    Returns
    -------
    studio.simulate.SimResult
    """
    from studio.controllers.open_loop import OpenLoopVoltage
    from studio.simulate import IOChain, control_context, simulate

    if voltage is None:
        return simulate(problem, controller, scenarios=scenarios, seed=seed, quantize=quantize,
                        table_V=table_V)
    prob = dataclasses.replace(problem, Ts_s=voltage.Ts_s)
    io = IOChain.direct()
    ctrl = OpenLoopVoltage(control_context(prob, io))
    try:
        return simulate(prob, ctrl, scenarios=scenarios, io=io, seed=seed, quantize=quantize,
                        r_ctrl=voltage.u_V, t_s=voltage.t_s)
    except StudioError as exc:
        if exc.where is None and "sub-steps" in exc.message:  # the file's step is too coarse
            raise StudioError(exc.message, where=f"{voltage.path}: t_s") from None
        raise


def simulation_summary(result, problem, with_reference: bool = True) -> dict:
    """Metrics of a simulation, per scenario, for ``--json`` and reports.

    Parameters
    ----------
    result : studio.simulate.SimResult
    problem : studio.problem.Problem
    with_reference : bool
        Include the tracking metrics against the problem's reference (False for a voltage run).

    Returns
    -------
    dict
        ``problem``, ``controller``, ``n_samples``, ``Ts_s``, ``duration_s``, ``scenarios``
        (a list: ``u_min_V``, ``u_max_V``, ``x_min_m``, ``x_max_m`` and, with the reference,
        :class:`studio.metrics.TrackingMetrics` fields), the nominal scenario's values at the
        top level, and ``accuracy``, the run's own check against its converged reference
        (:func:`studio.simulate.accuracy_check`).  Metrics use the true position (m), voltages
        are those applied (V).
    """
    from studio.metrics import tracking_metrics

    result.require_finite(f"the {result.controller or 'open-loop'} run")
    t = result.t_s
    period = problem.reference_period_s() if with_reference else None
    if period is not None and t[-1] - t[0] < period * (1 - 1e-9):
        period = None  # shorter than a period: no loop area
    per = []
    for i in range(result.x_m.shape[0]):
        x, u = result.x_m[i], result.u_V[i]
        d = {"u_min_V": float(u.min()), "u_max_V": float(u.max()),
             "x_min_m": float(x.min()), "x_max_m": float(x.max())}
        if with_reference:
            r = result.r_m if result.r_m.ndim == 1 else result.r_m[i]
            d.update(tracking_metrics(t, r, x, u, period_s=period).to_dict())
        per.append(d)
    out = {"problem": problem.name, "controller": result.controller, "n_samples": int(t.size),
           "Ts_s": float(t[1] - t[0]) if t.size > 1 else None,
           "duration_s": float(t[-1] - t[0]), "reference": problem.reference.signal
           if with_reference else None}
    out.update(per[0])
    out["scenarios"] = per
    out["accuracy"] = dict(result.accuracy)
    return out


def write_trajectory(path, result, force: bool = False) -> Path:
    """Write the nominal scenario as CSV ``t_s,u_V,x_m`` (true position), atomically."""
    from studio.identify.data import write_record

    return write_record(path, result.t_s, result.u_V[0], result.x_m[0], "u_V", force=force)


def write_closed_loop(path, result, force: bool = False) -> Path:
    """Write the nominal scenario as CSV ``t_s,r_m,x_m,y_m,u_V`` atomically (``repr`` floats, so
    a reload is bit-identical).  Row k holds x(t_k) and the voltage held over [t_k, t_k + Ts)."""
    from studio.outputs import write_csv

    return write_csv(path, {"t_s": result.t_s, "r_m": result.r_m, "x_m": result.x_m[0],
                            "y_m": result.y_m[0], "u_V": result.u_V[0]}, force=force)


def _with_optimal_feedforward(problem, controller):
    """``controller`` with the optimal voltage of the nominal design model as its set-point
    path (:func:`studio.tune.optimal_ff.optimal_feedforward`), and that voltage table (V)."""
    from studio.controllers.registry import TABLE_HOSTS, with_table_feedforward
    from studio.simulate import control_context
    from studio.tune.optimal_ff import optimal_feedforward

    name = controller.name
    if name not in TABLE_HOSTS:
        raise StudioError(f"controller {name!r} has no set-point path for --feedforward optimal; "
                          f"use one of {', '.join(TABLE_HOSTS)}", where="--feedforward")
    opt = optimal_feedforward(problem, scenarios=[{}])
    host = with_table_feedforward(name, control_context(problem), controller.params,
                                  **dict(getattr(controller, "options", None) or {}))
    return host, opt.u_cmd_V


def _controller_from_args(problem, args):
    from studio.tune.params_file import load_params
    from studio.controllers.registry import build_controller

    params, options = None, {}
    if args.params:
        doc = load_params(args.params, args.controller, problem,
                          args.any_problem or args.force, feedforward=args.feedforward)
        params, options = doc["params"], dict(doc["options"])
        if args.filter_order is not None:
            raise StudioError("--filter-order comes from the parameters file; drop one of them")
    if args.filter_order is not None:
        from studio.controllers.registry import FILTER_ORDER

        if args.controller not in FILTER_ORDER:
            raise StudioError(f"controller {args.controller!r} has no filter order; it is an "
                              f"option of {', '.join(FILTER_ORDER)}", where="--filter-order")
        options["filter_order"] = args.filter_order
    return build_controller(problem, args.controller, params, **options)


def add_parser(sub):
    p = sub.add_parser(
        "simulate", help="simulate the stage in open loop or with a voltage file",
        description="Simulate the problem's stage: the static-inverse voltage of its reference "
                    "through its I/O chain, or (--voltage) a CSV voltage t_s,u_V applied at the "
                    "actuator through the ideal chain on the file's time grid.")
    add_problem(p)
    p.add_argument("--voltage", metavar="FILE", default=None,
                   help="CSV t_s,u_V (uniform step, V at the actuator) to drive the stage with")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="write t_s,u_V,x_m (true position; row 0 = initial state)")
    p.add_argument("--controller", default=None, metavar="NAME",
                   help="closed loop with this controller (ff, ff-pid, pid, imc, imc2dof, mimc, "
                        "fuzzy, damped-pi, rc: a periodic reference); --out then writes t_s,r_m,x_m,y_m,u_V, and with --scenarios "
                        "--out is a directory: <index>.csv per scenario and scenarios.json")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="tuned parameters (JSON from 'studio tune --out'); default: the "
                        "controller's defaults")
    p.add_argument("--any-problem", action="store_true",
                   help="use a --params file tuned for another problem (or for an edited problem "
                        "file): refused by default; --force implies it")
    p.add_argument("--filter-order", type=filter_order_type(), default=None, metavar="N",
                   help="IMC filter order (without --params)")
    p.add_argument("--feedforward", choices=["inverse", "optimal"], default="inverse",
                   help="the controller's set-point path: its inverse-model feedforward "
                        "(default) or the optimal voltage over the known reference (computed on "
                        "the nominal design model within the actuator range; ff, ff-pid, pid, "
                        "imc, imc2dof, fuzzy)")
    p.add_argument("--scenarios", action="store_true",
                   help="simulate the whole parameter-variation set (nominal first)")
    p.add_argument("--seed", type=seed_type(),
                   default=None, help="sensor-noise seed (default: problem's)")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from studio.cli import emit_json

    problem = load(args)
    per_scenario = bool(args.out and args.controller and args.scenarios)
    out = None
    if per_scenario:   # a directory of every scenario's run
        from studio.outputs import check_target

        check_target(args.out, args.force, "scenario runs")
        out = args.out
    elif args.out:
        out = check_out_file(args.out, args.force)  # before the work
    voltage = None
    if args.voltage:
        voltage = read_voltage(args.voltage, problem.actuator.u_min_V, problem.actuator.u_max_V)
    controller = None
    if args.controller:
        if voltage is not None:
            raise StudioError("--controller and --voltage exclude each other: a voltage file is "
                              "an open-loop input")
        controller = _controller_from_args(problem, args)
    elif args.params or args.filter_order is not None:
        raise StudioError("--params and --filter-order need --controller NAME")
    table = None
    if args.feedforward == "optimal":
        if controller is None:
            raise StudioError("--feedforward optimal needs --controller NAME")
        controller, table = _with_optimal_feedforward(problem, controller)
    scenarios = problem.scenarios() if args.scenarios else None
    result = run_simulation(problem, controller, voltage=voltage, seed=args.seed,
                            scenarios=scenarios, table_V=table)
    summary = simulation_summary(result, problem, with_reference=voltage is None)
    summary["voltage_file"] = voltage.path if voltage else None
    if out is not None:
        if per_scenario:
            from studio.scenario_runs import write_scenario_runs

            write_scenario_runs(out, result, problem, force=args.force, document={
                "params": dict(controller.params),
                "options": dict(getattr(controller, "options", None) or {}),
                "params_file": args.params})
        elif controller is not None:
            write_closed_loop(out, result, force=args.force)
        else:
            write_trajectory(out, result, force=args.force)
        summary["out"] = str(out)
    if args.json:
        emit_json(summary)
        return 0
    src = (f"voltage {voltage.path}" if voltage else f"{result.controller} closed loop"
           if controller is not None else f"{result.controller} open loop")
    print(f"simulate {problem.name}: {src}, {summary['n_samples']} samples at "
          f"{summary['Ts_s']:.3g} s")
    print(f"  u in [{summary['u_min_V']:.3f}, {summary['u_max_V']:.3f}] V, x in "
          f"[{summary['x_min_m'] * 1e6:.3f}, {summary['x_max_m'] * 1e6:.3f}] um")
    if voltage is None:
        pct = "" if summary["pp_pct"] is None else f" ({summary['pp_pct']:.3f} % of the amplitude)"
        print(f"  tracking error RMS {summary['rms_m'] * 1e9:.2f} nm, p-p "
              f"{summary['pp_m'] * 1e9:.2f} nm{pct}")
    acc = summary["accuracy"]
    if acc:
        print(f"  accuracy: x within {acc['rms_dx_m'] * 1e9:.4f} nm RMS "
              f"({acc['max_abs_dx_m'] * 1e9:.4f} nm max) of the converged reference, "
              f"{acc['substeps']} sub-step(s) per period"
              f"{'' if acc['converged'] else ' (NOT within the tolerance)'}")
    if out is not None:
        print(f"  wrote {out}")
    return 0
