"""``studio run [PROBLEM]``: the whole design flow into one report (see :mod:`studio.flow`);
``studio run --check DIR``: run a report's flow again and compare its hashes
(:mod:`studio.flow.check`)."""

from __future__ import annotations

from studio.commands._common import DEFAULT_PROBLEM, filter_order_type, iterations_type


def add_parser(sub):
    p = sub.add_parser(
        "run", help="run the whole design flow and write the report",
        description="Make (or read) the identification record, identify the model by least "
                    "squares and by PSO, tune every controller robustly, compare them nominally "
                    "and under parameter variation, export and verify the C of the best one and "
                    "of the thesis' DSP feedforward, and write REPORT.md, report.html, "
                    "results.json, manifest.json and the time series to results/<problem>/.  "
                    "Stages whose inputs did not change are read from the cache.  With --check "
                    "DIR, run the flow of the report in DIR again (its problem file and settings "
                    "from its manifest) into a temporary directory and name every result whose "
                    "hash differs from DIR's manifest: exit 0 when all agree, 1 when some differ.")
    p.add_argument("problem", nargs="?", default=None, metavar="PROBLEM",
                   help=f"problem file (TOML); default {DEFAULT_PROBLEM}")
    p.add_argument("--check", default=None, metavar="DIR",
                   help="verify the report in DIR instead of writing one: re-run its flow and "
                        "compare every hash of its manifest")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report directory (default results/<problem name>)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing report (the studio's files; others are kept)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress display")
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="stage cache (default $STUDIO_CACHE_DIR/flow, else ~/.cache/piezo-studio/flow)")
    p.add_argument("--no-cache", action="store_true", help="run every stage, store nothing")
    p.add_argument("--controllers", default=None,
                   help="comma-separated subset (default ff,ff-pid,imc,imc2dof,mimc,fuzzy); "
                        "ilc adds iterative learning of a voltage table ([flow] ilc_trials, "
                        "ilc_base)")
    p.add_argument("--filter-order", type=filter_order_type(), default=None, metavar="N",
                   help="IMC-family filter order (default: the comparison designs, or the problem's)")
    p.add_argument("--tune-max-iter", type=iterations_type(), default=None, metavar="N",
                   help="tuning iterations per controller (default: the problem's or the tuner's)")
    p.add_argument("--pso-max-iter", type=iterations_type(), default=None, metavar="N",
                   help="identification PSO iterations (default: the problem's or 2000)")
    p.add_argument("--precision", choices=["float", "double"], default=None,
                   help="arithmetic of the exported C (default float)")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from studio.cli import emit_json
    from studio.flow.options import FlowOptions
    from studio.flow.run import run_flow
    from studio.problem import load_problem

    if args.check is not None:
        return check(args)
    problem = load_problem(args.problem or DEFAULT_PROBLEM)
    controllers = None
    if args.controllers:
        controllers = tuple(n.strip() for n in args.controllers.split(",") if n.strip())
    options = FlowOptions.from_problem(problem, controllers=controllers,
                                       filter_order=args.filter_order,
                                       tune_max_iter=args.tune_max_iter,
                                       pso_max_iter=args.pso_max_iter,
                                       codegen_precision=args.precision)
    progress = False if (args.quiet or args.json) else None
    res = run_flow(problem, args.out, options, force=args.force,
                   cache_dir=False if args.no_cache else args.cache_dir, progress=progress)
    if args.json:
        emit_json(res.summary())
    elif not args.quiet:
        cached = sum(1 for s in res.stages if s["cached"])
        print(f"report written to {res.out_dir} (best: {res.results['best']}; "
              f"{len(res.stages)} stages, {cached} from the cache; "
              f"{res.manifest['total_wall_s']:.1f} s)", file=sys.stderr)
        print(res.out_dir / "report.html")
    return 0


#: options of a run that a check takes from the report's manifest instead
_NOT_WITH_CHECK = ("problem", "out", "force", "controllers", "filter_order", "tune_max_iter",
                   "pso_max_iter", "precision")


def check(args) -> int:
    """``studio run --check DIR``: 0 when every hash agrees, 1 (one line naming them) when some
    differ."""
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.flow.check import check_report

    given = [n for n in _NOT_WITH_CHECK if getattr(args, n) not in (None, False)]
    if given:
        flags = ", ".join("PROBLEM" if n == "problem" else "--" + n.replace("_", "-")
                          for n in given)
        raise StudioError(f"--check takes the problem and the settings from the report's "
                          f"manifest; drop {flags}")
    progress = False if (args.quiet or args.json) else None
    res = check_report(args.check, cache_dir=False if args.no_cache else args.cache_dir,
                       progress=progress)
    if args.json:
        emit_json(res.to_dict())
    else:
        print(f"studio run --check: {res.summary()}")
    return 0 if res.ok else 1
