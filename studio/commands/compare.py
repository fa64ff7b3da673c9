"""``studio compare``: every controller tuned (or loaded) and tabulated beside the thesis."""

from __future__ import annotations

import sys

from studio.commands._common import add_json, add_problem, load


def add_parser(sub):
    p = sub.add_parser("compare", help="tune every controller and print Table 2 and Table 3",
                       description="Tune (or load from --params-dir) every controller and print "
                                   "the thesis' Table 2 (nominal) and Table 3 (variation) for the "
                                   "studio's controllers beside the thesis' own numbers.")
    add_problem(p)
    p.add_argument("--params-dir", default=None, metavar="DIR",
                   help="load <controller>.json parameter files from DIR instead of tuning")
    p.add_argument("--any-problem", action="store_true",
                   help="use --params-dir files tuned for another problem (or for an edited "
                        "problem file): refused by default")
    p.add_argument("--controllers", default=None,
                   help="comma-separated subset (default ff,ff-pid,imc,imc2dof,mimc,fuzzy); also "
                        "pid, damped-pi, rc, and the voltage tables ilc (learned over "
                        "[flow] ilc_trials trials on [flow] ilc_base) and optimal-ff (the "
                        "nominal optimum played open loop)")
    p.add_argument("--optimizer", choices=["gradient", "pso"], default="gradient")
    add_json(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.controllers.registry import DESIGNABLE
    from studio.tune.compare import compare, format_tables
    from studio.tune.compare_tables import TABLE_ROWS

    problem = load(args)
    names = None
    if args.controllers:
        names = [n.strip() for n in args.controllers.split(",") if n.strip()]
        known = list(DESIGNABLE) + list(TABLE_ROWS)
        bad = [n for n in names if n not in known]
        if bad:
            raise StudioError(f"--controllers: unknown {bad}; choose from {known}")
        if "ilc" in names and problem.reference_period_s() is None:
            raise StudioError("--controllers: ilc learns a periodic scan; this problem's "
                              "reference is not periodic", where="--controllers")

    def progress(name, i, n):
        if not args.json:
            print(f"[{i + 1}/{n}] {name} ...", file=sys.stderr, flush=True)

    comp = compare(problem, names, params_dir=args.params_dir, optimizer=args.optimizer,
                   progress=progress, any_problem=args.any_problem)
    if args.json:
        d = comp.to_dict()
        emit_json({"problem": problem.name, "amplitude_m": d["amplitude_m"], "rows": d["rows"]})
    else:
        print(format_tables(comp))
    return 0
