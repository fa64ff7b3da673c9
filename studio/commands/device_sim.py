"""``studio device-sim``: a simulated PI controller with the problem's stage, on loopback TCP.

Serves :class:`studio.device.simulator.SimulatedController` (GCS 2.0, E-517-like) on
``127.0.0.1:PORT`` until Ctrl-C, so that ``studio device identify|play|learn`` or any PIPython
script (``GCSDevice(gateway=PISocket("127.0.0.1", PORT))``) runs against it as against a
controller.  Each run it plays is the studio's simulation of the problem's truth plant in the
chosen variation scenario; the noise of run ``j`` is that of ILC trial ``j`` (see the simulator's
docstring).  It prints one line ``serving <problem> (scenario i) on 127.0.0.1:PORT`` to stderr
once it listens.
"""

from __future__ import annotations

import sys

from studio.commands._common import add_problem, count_type, load, number_type, seed_type
from studio.errors import StudioError
from studio.limits import MAX_SAMPLES

__all__ = ["add_parser", "run"]

#: the address served (the simulator has no access control: loopback only)
HOST = "127.0.0.1"


def add_parser(sub):
    from studio.device.server import DEFAULT_PORT

    p = sub.add_parser(
        "device-sim", help="serve a simulated PI controller with the problem's stage",
        description="Serve a simulated PI piezo controller (GCS 2.0, E-517-like) on loopback "
                    "TCP until Ctrl-C: its wave generator plays voltage tables on the "
                    "problem's simulated stage and its data recorder records the response.")
    add_problem(p, required=True)
    p.add_argument("--port", type=number_type(integer=True, at_least=0, at_most=65535),
                   default=DEFAULT_PORT, help=f"TCP port (0: a free one); default {DEFAULT_PORT}")
    p.add_argument("--scenario", type=number_type(integer=True, at_least=0), default=0,
                   metavar="I", help="variation scenario of the simulated stage; default 0 "
                                     "(nominal)")
    p.add_argument("--seed", type=seed_type(), default=None,
                   help="base of the runs' noise seeds; default the problem's seed")
    p.add_argument("--max-table-points", type=count_type(MAX_SAMPLES, "MAX_SAMPLES"),
                   default=None, metavar="N",
                   help="longest wave table accepted; default the problem's [device] value")
    p.add_argument("--max-record-points", type=count_type(MAX_SAMPLES, "MAX_SAMPLES"),
                   default=None, metavar="N",
                   help="record table capacity; default the problem's [device] value")
    p.set_defaults(func=run)


def run(args) -> int:
    from studio.device.server import serve_forever

    problem = load(args)
    n = len(problem.scenarios())
    if args.scenario >= n:
        raise StudioError(f"the problem has {n} scenario(s), 0..{n - 1}; got {args.scenario}",
                          where="--scenario")

    def announce(server):
        host, port = server.address
        print(f"serving {problem.name} (scenario {args.scenario}) on {host}:{port}",
              file=sys.stderr, flush=True)

    try:
        serve_forever(problem, args.port, host=HOST, scenario=args.scenario, seed=args.seed,
                      max_table_points=args.max_table_points,
                      max_record_points=args.max_record_points, announce=announce)
    except OSError as exc:
        raise StudioError(f"cannot listen on {HOST}:{args.port}: {exc.strerror or exc}",
                          where="--port") from None
    return 0
