"""``studio tune CONTROLLER``: robust tuning over the problem's scenario set."""

from __future__ import annotations

import json
import sys

from studio.commands._common import (
    add_force, add_json, add_problem, count_type, duration_type, filter_order_type,
    iterations_type, load, seed_type)
from studio.limits import MAX_WORKERS
from studio.outputs import write_text

from studio.controllers.registry import DESIGNABLE as CONTROLLER_NAMES
from studio.controllers.registry import FILTER_ORDER


def add_parser(sub):
    p = sub.add_parser("tune", help="tune a controller robustly over parameter variation",
                       description="Tune CONTROLLER's parameters to minimise the worst-case (or "
                                   "mean) RMS tracking error over the nominal plant and its "
                                   "parameter-variation scenarios, full I/O chain in the loop.")
    p.add_argument("controller", choices=CONTROLLER_NAMES, metavar="CONTROLLER",
                   help=f"one of {', '.join(CONTROLLER_NAMES)}")
    add_problem(p)
    p.add_argument("--filter-order", type=filter_order_type(), default=None, metavar="N",
                   help="IMC filter order (imc, imc2dof, mimc); default: enumerate 2, 3, 4")
    p.add_argument("--filter", dest="filter_type", choices=["lowpass", "slow-pole"], default=None,
                   help="IMC filter shape (imc, imc2dof): lowpass 1/(lambda s+1)^n (default) or "
                        "slow-pole (beta s+1)/(lambda s+1)^n, n >= 3")
    p.add_argument("--objective", choices=["worst", "mean"], default="worst",
                   help="aggregate over scenarios (default worst)")
    p.add_argument("--optimizer", choices=["gradient", "pso"], default="gradient",
                   help="gradient (exact CasADi derivatives, default) or pso")
    p.add_argument("--seed", type=seed_type(), default=None, help="seed (default: the problem's)")
    p.add_argument("--max-iter", type=iterations_type(), default=None, help="optimiser iterations")
    p.add_argument("--horizon-s", type=duration_type(), default=None,
                   help="simulated time of the objective in s (default: three periods)")
    p.add_argument("--workers", type=count_type(MAX_WORKERS, "MAX_WORKERS"),
                   default=None,
                   help="evaluate scenarios on a local Dask cluster with N workers")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="evaluate scenarios on an existing Dask scheduler")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="write the tuned parameters (JSON) for simulate/compare/codegen")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.tune.executor import make_executor
    from studio.tune.params_file import params_document
    from studio.tune.tuner import tune

    problem = load(args)
    if args.filter_order is not None and args.filter_order < 2 and args.controller in FILTER_ORDER:
        raise StudioError(f"--filter-order {args.filter_order} is below the plant's relative degree "
                          "(2): the IMC controller would be improper; use 2 or more")
    if args.out:
        from studio.outputs import check_out_file

        check_out_file(args.out, args.force)
    executor = make_executor(args.workers, args.scheduler)
    try:
        result = tune(problem, args.controller, filter_order=args.filter_order,
                      filter_type=args.filter_type,
                      objective=args.objective, optimizer=args.optimizer, seed=args.seed,
                      horizon_s=args.horizon_s, max_iter=args.max_iter, executor=executor,
                      progress=sys.stderr.isatty() and not args.json)
    finally:
        if hasattr(executor, "close"):
            executor.close()
    if args.out:
        write_text(args.out, json.dumps(params_document(result, problem), indent=2) + "\n",
                          force=args.force)
    if args.json:
        emit_json(result.summary())
    else:
        print(f"{result.controller} {result.options or ''} tuned ({result.optimizer}, "
              f"{result.objective} case, {result.evaluations} evaluations, {result.wall_s:.1f} s)")
        for k, v in result.params.items():
            print(f"  {k:24s} {v:.6g}")
        print(f"  nominal RMS {result.rms_m * 1e9:.2f} nm, p-p {result.pp_m * 1e9:.2f} nm; "
              f"worst RMS {result.worst_rms_m * 1e9:.2f} nm; u in [{result.u_min_V:.2f}, "
              f"{result.u_max_V:.2f}] V")
    return 0
