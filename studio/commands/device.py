"""``studio device identify|play|learn``: run a design on a PI controller through PIPython.

The controller is reached with ``--tcp HOST[:PORT]``, ``--usb SERIAL[:PID]`` or ``--sim`` (the
studio's own GCS simulator of the problem's stage, started in-process on a free loopback port:
the same protocol, through the same PIPython client code).  Ids, rates and limits come from the
problem's ``[device]`` section (:mod:`studio.device.spec`).  See :mod:`studio.device.deploy`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys

from studio.commands._common import (
    add_force, add_json, add_problem, count_type, duration_type, load, number_type, seed_type)


#: with --sim, how long a run or a read may take beyond its duration, s (the simulated stage
#: is computed, some ten times slower than real time on a fast-scan problem)
SIM_TIMEOUT_S = 600.0


def _connection(p):
    g = p.add_argument_group("connection (one of)")
    g.add_argument("--tcp", metavar="HOST[:PORT]", default=None,
                   help="the controller's TCP/IP address (PIPython's PISocket; port 50000)")
    g.add_argument("--usb", metavar="SERIAL[:PID]", default=None,
                   help="the controller's USB serial number (PIPython's pure-Python USB gateway)")
    g.add_argument("--sim", action="store_true",
                   help="the studio's GCS simulator of the problem's stage, on loopback")
    g.add_argument("--sim-scenario", type=number_type(integer=True, at_least=0), default=0,
                   metavar="I", help="with --sim: the variation scenario the simulated stage is "
                                     "(default 0, nominal)")


def add_parser(sub):
    p = sub.add_parser(
        "device", help="identify, play and learn on a PI controller (PIPython)",
        description="Run a design on a PI controller (E-517, E-727, E-712 class) through "
                    "PIPython: play the identification excitation and record it, play a wave "
                    "table, or learn one over ILC trials.  Ids and limits: [device] of the "
                    "problem.  The stage is left safe (generator stopped, output at "
                    "safe_voltage_V) on any error or Ctrl-C.")
    verbs = p.add_subparsers(dest="verb", metavar="ACTION")

    q = verbs.add_parser("identify", help="record the identification excitation",
                         description="Play the problem's [identification] excitation through "
                                     "the wave generator and write the recorded output voltage "
                                     "and position as a record for 'studio identify'.")
    add_problem(q)
    _connection(q)
    q.add_argument("--out", required=True, metavar="FILE", help="the record (CSV t_s,u_V,x_m)")
    q.add_argument("--duration-s", type=duration_type(), default=None, metavar="S",
                   help="record length, s (default [identification] duration_s)")
    q.add_argument("--seed", type=seed_type(), default=None,
                   help="seed of the excitation (default the problem's)")
    add_force(q)
    add_json(q)
    q.set_defaults(func=run_identify)

    q = verbs.add_parser("play", help="play a wave table and record it",
                         description="Upload a wave table, play it N cycles of the problem's "
                                     "horizon, record, and write the trace and its RMS.")
    add_problem(q)
    _connection(q)
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--table", metavar="FILE", default=None,
                     help="a wave-table file (table.json of 'studio tune ilc --out' or "
                          "'studio device learn --out')")
    src.add_argument("--feedforward", choices=["inverse", "optimal"], default=None,
                     help="the inverse-model or the optimal feedforward along the reference")
    q.add_argument("--cycles", type=count_type(1000, "cycles"), default=1, metavar="N",
                   help="times the table is played (default 1)")
    q.add_argument("--out", required=True, metavar="DIR",
                   help="directory for 0.csv (t_s,r_m,x_m,y_m,u_V) and device.json")
    q.add_argument("--any-problem", action="store_true",
                   help="accept a table file made for another problem (same length)")
    add_force(q)
    add_json(q)
    q.set_defaults(func=run_play)

    q = verbs.add_parser("learn", help="learn a wave table over ILC trials on the device",
                         description="Iterative learning on the device: play the table, "
                                     "record, update it on the host, upload, for --trials "
                                     "trials or until --target-rms-nm; writes every trial and "
                                     "the best table (table.json, for 'studio device play' and "
                                     "'studio codegen table').")
    add_problem(q)
    _connection(q)
    q.add_argument("--trials", type=count_type(1000, "MAX_TRIALS"), default=10, metavar="N",
                   help="learning trials after the first (default 10)")
    q.add_argument("--start", choices=["inverse", "zero"], default="inverse",
                   help="the first table (default the inverse-model feedforward)")
    q.add_argument("--design", metavar="DIR", default=None,
                   help="reuse the learning law of a 'studio tune ilc --out DIR' run (its "
                        "scenarios.json); default: design it for the problem, as tune ilc does")
    q.add_argument("--target-rms-nm", type=number_type(above=0.0, unit="nm"), default=None,
                   metavar="NM", help="stop when a trial's measured RMS is at most this")
    q.add_argument("--out", required=True, metavar="DIR",
                   help="directory for <trial>.csv, device.json and table.json")
    add_force(q)
    add_json(q)
    q.set_defaults(func=run_learn)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


@contextlib.contextmanager
def _session(args, problem, progress):
    """A :class:`studio.device.session.DeviceSession` on the chosen connection (and the
    simulator's server when ``--sim``), closed on the way out."""
    from studio.device.session import DeviceSession, connect, disconnect
    from studio.errors import StudioError

    server = None
    if args.sim:
        from studio.device.server import DeviceServer
        from studio.device.simulator import SimulatedController

        n = len(problem.scenarios())
        if args.sim_scenario >= n:
            raise StudioError(f"--sim-scenario {args.sim_scenario}: the problem has {n} "
                              f"scenarios (0..{n - 1})")
        server = DeviceServer(SimulatedController(problem, scenario=args.sim_scenario))
        server.start()
    elif args.sim_scenario:
        raise StudioError("--sim-scenario needs --sim")
    spec = problem.device_spec()
    if server is not None:   # the simulator runs slower than real time: wait for it longer
        spec = dataclasses.replace(spec, timeout_s=max(spec.timeout_s, SIM_TIMEOUT_S))
    try:
        dev = connect(tcp=args.tcp, usb=args.usb, sim=server)
        try:
            yield DeviceSession(dev, spec, problem.Ts_s, progress)
        finally:
            disconnect(dev)
    finally:
        if server is not None:
            server.close()


def _progress(args):
    def say(msg: str) -> None:
        if not args.json and sys.stderr.isatty():
            print(f"  {msg}", file=sys.stderr, flush=True)
    return say


def run_identify(args) -> int:
    from studio.cli import emit_json
    from studio.device.deploy import identify_on_device
    from studio.outputs import check_out_file

    problem = load(args)
    check_out_file(args.out, args.force)
    with _session(args, problem, _progress(args)) as session:
        out = identify_on_device(problem, session, args.out, seed=args.seed,
                                 duration_s=args.duration_s, force=args.force)
    out["device"] = session.identity
    if args.json:
        emit_json(out)
    else:
        print(f"recorded {out['n_samples']} samples of the {out['excitation']['signal']} "
              f"excitation on {session.identity} -> {args.out}")
    return 0


def _table(args, problem):
    from studio.controllers.table_file import load_table_file
    from studio.device.deploy import feedforward_table

    if args.table is not None:
        return load_table_file(args.table, problem, any_problem=args.any_problem)["table_V"]
    return feedforward_table(problem, args.feedforward)


def run_play(args) -> int:
    from studio.cli import emit_json
    from studio.device.deploy import play_on_device, write_run
    from studio.outputs import check_target

    problem = load(args)
    check_target(args.out, args.force, what="a device run")
    table = _table(args, problem)
    with _session(args, problem, _progress(args)) as session:
        trace = play_on_device(problem, session, table, args.cycles)
        doc = {"action": "play", "table": args.table or f"{args.feedforward} feedforward",
               "rms_m": trace.rms_m}
        path = write_run(args.out, problem, session, [trace], doc, force=args.force)
    if args.json:
        emit_json({"out": str(path), **doc, "rms_per_cycle_m": trace.rms_per_cycle_m})
    else:
        per = ", ".join(f"{r * 1e9:.3f}" for r in trace.rms_per_cycle_m)
        print(f"played {args.cycles} cycle(s) on {session.identity}: RMS {trace.rms_m * 1e9:.3f} "
              f"nm (r - y; per cycle {per} nm) -> {path}")
    return 0


def _design(args):
    if args.design is None:
        return None
    import json
    from pathlib import Path

    from studio.errors import StudioError
    from studio.learning.ilc import ILCDesign

    path = Path(args.design) / "scenarios.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        return ILCDesign.from_dict(doc["design"])
    except FileNotFoundError:
        raise StudioError("no scenarios.json here; give a 'studio tune ilc --out DIR' "
                          "directory", where=str(args.design)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StudioError(f"cannot read it ({exc})", where=str(path)) from None
    except (KeyError, TypeError, AttributeError):
        raise StudioError("no learning law ('design') in it; give a 'studio tune ilc --out "
                          "DIR' directory", where=str(path)) from None
    except ValueError as exc:
        raise StudioError(str(exc), where=str(path)) from None


def run_learn(args) -> int:
    from studio.cli import emit_json
    from studio.device.deploy import learn_on_device, write_run
    from studio.outputs import check_target

    problem = load(args)
    check_target(args.out, args.force, what="a device run")
    design = _design(args)
    say = _progress(args)
    with _session(args, problem, say) as session:
        try:
            res = learn_on_device(problem, session, trials=args.trials, start=args.start,
                                  design=design, progress=say,
                                  target_rms_m=None if args.target_rms_nm is None
                                  else args.target_rms_nm * 1e-9)
        except BaseException as exc:   # write the trials played before the error, then stop
            partial = getattr(exc, "partial_learning", None)
            if partial is not None:
                write_run(args.out, problem, session, partial.traces,
                          {"action": "learn", **partial.to_dict()},
                          table_V=partial.tables_V[partial.best], force=args.force)
                print(f"studio device learn: {len(partial.traces)} trial(s) written to "
                      f"{args.out} before the stop", file=sys.stderr)
            raise
        doc = {"action": "learn", **res.to_dict()}
        path = write_run(args.out, problem, session, res.traces, doc,
                         table_V=res.tables_V[res.best], force=args.force)
    if args.json:
        emit_json({"out": str(path), **doc})
    else:
        per = ", ".join(f"{r * 1e9:.3f}" for r in res.rms_m)
        print(f"learned on {session.identity}: RMS per trial {per} nm (r - y); best trial "
              f"{res.best} ({res.rms_m[res.best] * 1e9:.3f} nm); stopped: {res.stopped} -> {path}")
    return 0
