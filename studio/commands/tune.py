"""``studio tune CONTROLLER``: robust tuning over the problem's scenario set."""

from __future__ import annotations

import json
import sys

from studio.commands._common import (
    add_force, add_json, add_problem, count_type, duration_type, filter_order_type,
    iterations_type, load, seed_type)
from studio.limits import MAX_TRIALS, MAX_WORKERS
from studio.outputs import write_text

from studio.controllers.registry import DESIGNABLE as CONTROLLER_NAMES
from studio.controllers.registry import FILTER_ORDER, TABLE_HOSTS


def add_parser(sub):
    p = sub.add_parser("tune", help="tune a controller robustly over parameter variation",
                       description="Tune CONTROLLER's parameters to minimise the worst-case (or "
                                   "mean) RMS tracking error over the nominal plant and its "
                                   "parameter-variation scenarios, full I/O chain in the loop.")
    p.add_argument("controller", choices=CONTROLLER_NAMES + ("ilc",), metavar="CONTROLLER",
                   help=f"one of {', '.join(CONTROLLER_NAMES)}, or ilc (iterative learning of "
                        "a voltage table over trials of the reference)")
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
                   help="write the tuned parameters (JSON) for simulate/compare/codegen; "
                        "ilc: a directory of the trials, with table.json (the nominal "
                        "scenario's learned table) for 'studio codegen table --table'")
    p.add_argument("--feedforward", choices=["inverse", "optimal"], default="inverse",
                   help="the set-point path: the inverse-model feedforward (default) or the "
                        "optimal voltage of the nominal design model, computed once and "
                        "played as a table by every scenario (ff-pid, pid, imc, imc2dof, "
                        "fuzzy; --out then records feedforward = optimal, for 'studio "
                        "simulate --params FILE --feedforward optimal'); ilc: the first table")
    p.add_argument("--trials", type=count_type(MAX_TRIALS, "MAX_TRIALS"), default=10, metavar="N",
                   help="ilc: learning trials after the first (default 10)")
    p.add_argument("--base", default="ff", metavar="NAME", choices=tuple(TABLE_HOSTS),
                   help="ilc: the feedback under the table: ff (none, default), ff-pid, pid, "
                        "imc, imc2dof, fuzzy (their default parameters)")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


def run_ilc_command(args, problem) -> int:
    """``studio tune ilc``: learn each scenario's table; ``--out DIR`` writes the trials."""
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.learning.ilc import run_ilc, write_trials
    from studio.outputs import check_target

    if args.out:
        check_target(args.out, args.force, "ILC trials")
    opts = {}
    if args.filter_order is not None:
        opts["filter_order"] = args.filter_order
    if args.optimizer != "gradient" or args.workers or args.scheduler or args.horizon_s:
        raise StudioError("ilc learns over whole trials of the reference; --optimizer, "
                          "--workers, --scheduler and --horizon-s do not apply")
    show = sys.stderr.isatty() and not args.json
    start, table = "inverse", None
    if args.feedforward == "optimal":
        from studio.tune.optimal_ff import optimal_feedforward

        start, table = "optimal", optimal_feedforward(problem, scenarios=[{}]).u_cmd_V
    result = run_ilc(problem, args.base, trials=args.trials, seed=args.seed, start=start,
                     start_table_V=table,
                     progress=(lambda line: print(line, file=sys.stderr)) if show else None,
                     **opts)
    if args.out:
        write_trials(args.out, result, problem, force=args.force)
    if args.json:
        emit_json(result.to_dict())
        return 0
    d = result.design
    q = "none" if d.q_cutoff_Hz is None else f"{d.q_cutoff_Hz:.0f} Hz"
    print(f"ilc on {result.controller} ({args.trials} trials, {len(result.scenarios)} scenarios, "
          f"{result.wall_s:.1f} s): gain {d.gain}, Q cutoff {q}, rho {d.rho_rel:g}, "
          f"contraction {max(d.contraction):.4f}")
    for j, row in enumerate(result.rms_m):
        print(f"  trial {j:3d}: worst RMS {row.max() * 1e9:9.3f} nm, nominal "
              f"{row[0] * 1e9:9.3f} nm")
    if args.out:
        print(f"  wrote {args.out}")
    return 0


def run(args) -> int:
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.tune.executor import make_executor
    from studio.tune.params_file import params_document
    from studio.tune.tuner import tune

    problem = load(args)
    if args.controller == "ilc":
        return run_ilc_command(args, problem)
    if args.feedforward != "inverse" and (args.controller not in TABLE_HOSTS
                                          or args.controller == "ff"):
        hosts = [n for n in TABLE_HOSTS if n != "ff"]
        raise StudioError(f"{args.controller} has no feedback to tune on a voltage table; "
                          f"--feedforward optimal tunes one of {', '.join(hosts)} (or ilc)",
                          where="--feedforward")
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
                      progress=sys.stderr.isatty() and not args.json,
                      feedforward=args.feedforward)
    finally:
        if hasattr(executor, "close"):
            executor.close()
    if args.out:
        write_text(args.out, json.dumps(params_document(result, problem), indent=2) + "\n",
                          force=args.force)
    if args.json:
        emit_json(result.summary())
    else:
        on = " on the optimal feedforward table" if result.feedforward == "optimal" else ""
        print(f"{result.controller} {result.options or ''} tuned{on} ({result.optimizer}, "
              f"{result.objective} case, {result.evaluations} evaluations, {result.wall_s:.1f} s)")
        for k, v in result.params.items():
            print(f"  {k:24s} {v:.6g}")
        print(f"  nominal RMS {result.rms_m * 1e9:.2f} nm, p-p {result.pp_m * 1e9:.2f} nm; "
              f"worst RMS {result.worst_rms_m * 1e9:.2f} nm; u in [{result.u_min_V:.2f}, "
              f"{result.u_max_V:.2f}] V")
    return 0
