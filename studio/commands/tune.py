"""``studio tune CONTROLLER``: robust tuning over the problem's scenario set.

``studio tune ilc`` learns a voltage table (:func:`run_ilc_command`); ``studio tune rc`` runs the
repetitive controller's own grid search (:func:`run_rc_command`,
:func:`studio.tune.repetitive.tune_repetitive`); every other controller goes through the generic
tuner (:func:`studio.tune.tuner.tune`).  ``--out`` writes the same parameters file for all of
them (:mod:`studio.tune.params_file`).
"""

from __future__ import annotations

import json
import sys

from studio.commands._common import (
    add_force, add_json, add_problem, count_type, duration_type, filter_order_type,
    iterations_type, load, seed_type)
from studio.limits import MAX_TRIALS, MAX_WORKERS
from studio.outputs import write_text

from studio.controllers.registry import DESIGNABLE as CONTROLLER_NAMES
from studio.controllers.registry import FILTER_ORDER, RC_BASES, TABLE_HOSTS

#: the base of ``studio tune ilc`` when ``--base`` is not given
ILC_DEFAULT_BASE = "ff"


def add_parser(sub):
    p = sub.add_parser("tune", help="tune a controller robustly over parameter variation",
                       description="Tune CONTROLLER's parameters to minimise the worst-case (or "
                                   "mean) RMS tracking error over the nominal plant and its "
                                   "parameter-variation scenarios, full I/O chain in the loop.")
    p.add_argument("controller", choices=CONTROLLER_NAMES + ("ilc",), metavar="CONTROLLER",
                   help=f"one of {', '.join(CONTROLLER_NAMES)}, or ilc (iterative learning of "
                        "a voltage table over trials of the reference); rc (repetitive control, "
                        "a periodic reference) is tuned by its own grid of learning gain, phase "
                        "lead and Q filter")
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
    p.add_argument("--base", default=None, metavar="NAME",
                   choices=tuple(dict.fromkeys((*TABLE_HOSTS, *RC_BASES))),
                   help="ilc: the feedback under the table: ff (none, default), ff-pid, pid, "
                        "imc, imc2dof, fuzzy (their default parameters); rc: the tracking "
                        f"controller it plugs into, one of {', '.join(RC_BASES)} (its default "
                        "parameters; default: feedforward + a PI sized by the stage's "
                        "resonance)")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


def run_ilc_command(args, problem) -> int:
    """``studio tune ilc``: learn each scenario's table; ``--out DIR`` writes the trials."""
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.learning.ilc import run_ilc
    from studio.learning.trial_files import write_trials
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
    base = ILC_DEFAULT_BASE if args.base is None else args.base
    if base not in TABLE_HOSTS:
        raise StudioError(f"ilc learns a table under one of {', '.join(TABLE_HOSTS)}, not "
                          f"'{base}'", where="--base")
    result = run_ilc(problem, base, trials=args.trials, seed=args.seed, start=start,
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
    reach = result.reachable_rms_m
    for j, row in enumerate(result.rms_m):
        print(f"  trial {j:3d}: worst RMS {row.max() * 1e9:9.3f} nm, nominal "
              f"{row[0] * 1e9:9.3f} nm; from sample {d.shift} (reachable) worst "
              f"{reach[j].max() * 1e9:9.3f} nm")
    if result.bounded_steps:
        lo, hi = result.voltage_range_V
        print(f"  {len(result.bounded_steps)} updates kept within [{lo:g}, {hi:g}] V (the "
              "norm-optimal step within the range)")
    if args.out:
        print(f"  wrote {args.out}")
    return 0


#: options of ``studio tune`` that the repetitive controller's grid search has no use for:
#: attribute -> (the option, the value it has when not given)
RC_UNUSED = {"optimizer": ("--optimizer", "gradient"), "objective": ("--objective", "worst"),
             "max_iter": ("--max-iter", None), "horizon_s": ("--horizon-s", None),
             "seed": ("--seed", None), "filter_order": ("--filter-order", None),
             "filter_type": ("--filter", None), "feedforward": ("--feedforward", "inverse"),
             "workers": ("--workers", None), "scheduler": ("--scheduler", None)}


def run_rc_command(args, problem) -> int:
    """``studio tune rc``: the repetitive controller's grid search
    (:func:`studio.tune.repetitive.tune_repetitive`); ``--out FILE`` writes its parameters file
    with the options that rebuild it (period, lead, Q sections, base)."""
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.tune.params_file import params_document
    from studio.tune.repetitive import require_periodic, tune_repetitive

    for attr, (flag, unset) in RC_UNUSED.items():
        if getattr(args, attr) != unset:
            raise StudioError(f"rc is tuned by a grid of learning gain, phase lead and Q filter "
                              f"on the worst scenario's last period; {flag} does not apply: "
                              "drop it", where=flag)
    if args.trials != 10:
        raise StudioError("--trials belongs to ilc; drop it", where="--trials")
    try:
        require_periodic(problem)
    except StudioError as exc:
        raise StudioError(exc.message, where=f"{problem.path}: reference.signal") from None
    if args.out:
        from studio.outputs import check_out_file

        check_out_file(args.out, args.force)
    result = tune_repetitive(problem, base=args.base,
                             progress=sys.stderr.isatty() and not args.json)
    if args.out:
        write_text(args.out, json.dumps(params_document(result, problem), indent=2) + "\n",
                   force=args.force)
    if args.json:
        emit_json(result.summary())
        return 0
    print_rc(result, args.out)
    return 0


def print_rc(result, out: str | None) -> None:
    """The text output of ``studio tune rc``: options, parameters, errors, memory."""
    rc = result.extra["rc"]
    opts = ", ".join(f"{k} {v}" for k, v in result.options.items())
    print(f"rc tuned (grid, {result.evaluations} candidates simulated, {result.wall_s:.1f} s): "
          f"{opts}")
    for k, v in result.params.items():
        print(f"  {k:24s} {v:.6g}")
    st = rc["stability"]
    print(f"  small-gain factor {st.get('max_factor', float('nan')):.4f} (< 1: stable on every "
          f"scenario); Q cutoff {rc.get('q_cutoff_Hz', float('nan')):.4g} Hz")
    print(f"  last period: worst RMS {rc['worst_last_period_rms_m'] * 1e9:.3f} nm, nominal "
          f"{rc['nominal_last_period_rms_m'] * 1e9:.3f} nm; whole horizon: worst RMS "
          f"{result.worst_rms_m * 1e9:.3f} nm, nominal {result.rms_m * 1e9:.3f} nm")
    mem = rc["memory"]
    print(f"  memory: {mem['state_floats']} floats of state ({mem['state_bytes']} bytes: "
          f"{100 * mem['c6713_l2_fraction']:.2f} % of the C6713's L2, "
          f"{100 * mem['stm32f407_sram_fraction']:.2f} % of an STM32F407's SRAM)")
    if out:
        print(f"  wrote {out}")


def run(args) -> int:
    from studio.cli import emit_json
    from studio.errors import StudioError
    from studio.tune.executor import make_executor
    from studio.tune.params_file import params_document
    from studio.tune.tuner import tune

    problem = load(args)
    if args.controller == "ilc":
        return run_ilc_command(args, problem)
    if args.controller == "rc":
        return run_rc_command(args, problem)
    if args.base is not None:
        raise StudioError(f"--base belongs to ilc and rc, not to {args.controller}; drop it",
                          where="--base")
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
        d = result.design
        if d:
            print(f"  designed on the design model ({d['model']}) over {d['n_scenarios']} design "
                  "scenarios" + (f": worst RMS there {d['worst_rms_m'] * 1e9:.2f} nm"
                                 if d.get("worst_rms_m") is not None else ""))
        where = " on the truth" if problem.has_truth else ""
        print(f"  nominal RMS{where} {result.rms_m * 1e9:.2f} nm, p-p {result.pp_m * 1e9:.2f} nm; "
              f"worst RMS {result.worst_rms_m * 1e9:.2f} nm; u in [{result.u_min_V:.2f}, "
              f"{result.u_max_V:.2f}] V")
    return 0
