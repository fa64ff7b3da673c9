"""``studio codegen CONTROLLER``: export a controller to C for the TMS320C6713, optionally verified.

Writes ``<prefix>.h``/``<prefix>.c`` (the module), ``main.c`` (host harness),
``dsk6713_main.c`` (DSK skeleton) and ``codegen.json`` into the output directory; see
:func:`studio.codegen.flow.codegen`.
"""

from __future__ import annotations

import sys

from studio.commands._common import (
    add_force, add_json, add_problem, duration_type, filter_order_type, load)

from studio.controllers.registry import CODEGEN as CONTROLLER_NAMES
from studio.controllers.registry import TABLE_HOSTS


def add_parser(sub):
    p = sub.add_parser(
        "codegen", help="export a controller to C (TMS320C6713) and verify it",
        description="Export CONTROLLER, designed for the problem (default parameters, or those "
                    "of --params), as a self-contained C89 module for the TMS320C6713 DSP.  "
                    "--verify compiles it strictly with every host compiler, compares it with "
                    "its model, runs it under ASan+UBSan, cross-compiles it for a "
                    "single-precision FPU, runs it in the loop with the Python plant over the "
                    "problem's benchmark against the Python controller, and counts its "
                    "instructions per step with callgrind.  'studio codegen table --table "
                    "FILE' exports a wave table (DIR/table.json of 'studio tune ilc --out DIR') "
                    "as a C array played sample by sample; with --learning DIR the ILC's "
                    "learning law too, as a C update run between trials.")
    p.add_argument("controller", metavar="CONTROLLER",
                   help=f"one of {', '.join(CONTROLLER_NAMES)}")
    add_problem(p)
    p.add_argument("--params", default=None, metavar="FILE",
                   help="tuned parameters (JSON from 'studio tune --out'); default: the "
                        "controller's defaults for the problem (table: the base's; ff takes "
                        "none)")
    p.add_argument("--table", default=None, metavar="FILE",
                   help="table: the wave-table file to export (JSON, e.g. DIR/table.json of "
                        "'studio tune ilc --out DIR')")
    p.add_argument("--learning", default=None, metavar="DIR",
                   help="table: also export the learning law of 'studio tune ilc --out DIR' "
                        "(the table becomes mutable; <prefix>_learn(e) updates it between "
                        "trials as the studio's ILC does); --table defaults to DIR/table.json")
    p.add_argument("--base", default=None, metavar="NAME", choices=tuple(TABLE_HOSTS),
                   help="table: the feedback under the table (default the file's); only ff, "
                        "the table alone, is exported")
    p.add_argument("--any-problem", action="store_true",
                   help="use a --params file tuned for another problem (or for an edited problem "
                        "file): refused by default; --force implies it")
    p.add_argument("--filter-order", type=filter_order_type(), default=None, metavar="N",
                   help="IMC filter order (imc, imc2dof, mimc); default 2 or the parameters "
                        "file's")
    p.add_argument("--precision", choices=["float", "double"], default="float",
                   help="arithmetic of the module (default float, the C6713's fast FPU path)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default build/codegen/<problem>/"
                        "<controller>_<precision>); an existing non-empty one needs --force, "
                        "which replaces only the studio's files in it")
    p.add_argument("--prefix", default=None,
                   help="C symbol prefix (default the controller name, '-' as '_')")
    p.add_argument("--verify", action="store_true",
                   help="compile, compare, sanitize, cross-compile, run in the loop, count "
                        "instructions")
    p.add_argument("--sil-horizon-s", type=duration_type(), default=None, metavar="S",
                   help="simulated time of the software-in-the-loop runs in s (default the "
                        "whole benchmark)")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


def _fmt(v, unit: str, scale: float = 1.0, digits: int = 3) -> str:
    return "-" if v is None else f"{v * scale:.{digits}g} {unit}".rstrip()


def _verdict(ok) -> str:
    return "skipped" if ok is None else ("ok" if ok else "FAILED")


def memory_line(mem: dict) -> str:
    """The text line of a module's memory (:func:`studio.codegen.memory.module_memory`)."""
    return (f"  memory: a period of {mem['period_samples']} samples; {mem['c_state_bytes']} "
            f"bytes of state in <prefix>_state, {mem['c_initial_state_bytes']} bytes of const "
            f"initial state, {mem['c_step_stack_bytes']} bytes of stack per step: "
            f"{100 * mem['c_c6713_l2_fraction']:.2f} % of the C6713's L2, "
            f"{100 * mem['c_stm32f407_sram_fraction']:.2f} % of an STM32F407's SRAM")


def run(args) -> int:
    from studio.cli import emit_json
    from studio.codegen.flow import codegen
    from studio.errors import StudioError

    if args.controller not in CONTROLLER_NAMES:
        raise StudioError(f"unknown controller '{args.controller}'; choose one of: "
                          f"{', '.join(CONTROLLER_NAMES)}")
    if args.sil_horizon_s is not None and not args.sil_horizon_s > 0:
        raise StudioError(f"--sil-horizon-s {args.sil_horizon_s} must be positive")
    problem = load(args)

    def progress(msg: str) -> None:
        if not args.json and sys.stderr.isatty():
            print(f"  {msg} ...", file=sys.stderr, flush=True)

    res = codegen(problem, args.controller, params=args.params, precision=args.precision,
                  out_dir=args.out, verify=args.verify, force=args.force, prefix=args.prefix,
                  filter_order=args.filter_order, sil_horizon_s=args.sil_horizon_s,
                  progress=progress, any_problem=args.any_problem or args.force,
                  table=args.table, base=args.base, learning=args.learning)
    d = res.to_dict()  # paths relative to the output directory
    if args.json:
        emit_json({"out_dir": str(res.out_dir), **d})
    else:
        opts = "".join(f" {k}={v}" for k, v in res.options.items())
        size = (f"{res.options['n_points']} samples" if res.controller == "table"
                else f"{d['n_state']} states, {d['n_param']} parameters")
        print(f"{res.controller}{opts} exported in {res.precision} to {res.out_dir} ({size})")
        for f in d["files"]:
            print(f"  {res.out_dir / f}")
        if res.learning is not None:
            lr = res.learning
            print(f"  learning: gain {lr['gain']:g}, shift {lr['shift']}, Q "
                  f"{'none' if lr['q_cutoff'] is None else lr['q_cutoff']}, {lr['n_learn']} "
                  f"samples: {lr['memory_bytes']['total']} bytes "
                  f"({'internal RAM' if lr['fits_internal_ram'] else 'SDRAM'}), "
                  f"{lr['macs_per_update']} multiply-adds per update"
                  + ("" if "max_abs_dtable_V" not in lr else
                     f"; C update vs law {lr['max_abs_dtable_V']:.3g} V"))
        if res.memory is not None:
            print(memory_line(res.memory))
        for w in d["warnings"]:
            print(f"  warning: {w}")
        if res.verify_result is not None:
            print(f"  compilers: {', '.join(d['compilers']) or '-'}; sanitizers "
                  f"{_verdict(d['sanitizer_ok'])}; cross build {_verdict(d['cross_ok'])}")
            print(f"  C vs model: max |du| {_fmt(d['max_abs_du_V'], 'V')}"
                  + ("" if d["sil_max_ulp"] is None else f" ({d['sil_max_ulp']:.3g} ulp)"))
            if res.sil is not None:
                print(f"  in the loop ({d['sil_samples']} samples): RMS "
                      f"{_fmt(d['sil_rms_m'], 'nm', 1e9, 5)} with C, "
                      f"{_fmt(d['python_rms_m'], 'nm', 1e9, 5)} in Python "
                      f"({100 * d['rms_rel_diff']:.3g} % apart)")
            if d["instructions_per_step"] is not None:
                print(f"  {d['instructions_per_step']} host instructions per step (budget "
                      f"{d['budget_cycles']} C6713 cycles at 25 kHz)")
            for s in d["skipped"]:
                print(f"  skipped: {s}")
    if not res.ok:
        raise StudioError(f"verification failed ({len(res.problems)} problem(s), files kept for "
                          f"inspection): {res.problems[0]}", where=str(res.out_dir))
    return 0
