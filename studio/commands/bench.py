"""``studio bench``: benchmarks against peer tools, each writing one JSON result.

The benchmarks live in :mod:`studio.bench`; ``sim`` has its own options here, ``identify``,
``boucwen``, ``tune``, ``codegen``, ``scan``, ``device``, ``sweep``, ``run`` and ``clip`` are dispatched
to the modules that implement them (:data:`DELEGATES`), imported only when run.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path

from studio.commands._common import (
    add_force, add_json, add_problem, count_type, duration_type, iterations_type, load,
    seed_type)
from studio.limits import MAX_SAMPLES, MAX_SCENARIOS, MAX_WORKERS
from studio.outputs import write_text
from studio.errors import StudioError

__all__ = ["add_parser", "run", "DELEGATES"]

#: ``studio bench NAME`` -> (module, function) implementing it
DELEGATES = {
    "identify": ("studio.bench.identify", "run_bench_identify"),
    "boucwen": ("studio.bench.boucwen", "run_bench_boucwen"),
    "tune": ("studio.bench.tune", "run_bench_tune"),
    "codegen": ("studio.bench.codegen", "run_bench_codegen"),
    "scan": ("studio.bench.scan", "run_bench_scan"),
    "device": ("studio.bench.device", "run_bench_device"),
    "sweep": ("studio.bench.sweep", "run_bench_sweep"),
    "run": ("studio.bench.run", "run_bench_run"),
    "clip": ("studio.bench.clip", "run_bench_clip"),
}

DEFAULT_DIR = Path("results") / "bench"



def trials_type(text: str) -> int:
    """A count of learning trials, 0 to 100 (argparse type)."""
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of trials, got {text!r}")
    if not 0 <= n <= 100:
        raise argparse.ArgumentTypeError(f"expected 0 to 100 trials, got {n}")
    return n


def _add_delegate(sub, name, help_text):
    p = sub.add_parser(name, help=help_text, description=f"{help_text} (implemented by "
                       f"{DELEGATES[name][0]}.{DELEGATES[name][1]}).")
    p.add_argument("--problem", "-p", default=None, metavar="FILE",
                   help="problem file (default: the benchmark's own)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help=f"JSON result (default {DEFAULT_DIR / (name + '.json')})")
    p.add_argument("--seed", type=seed_type(), default=None, help="seed")
    p.add_argument("--max-iter", type=iterations_type(),
                   default=None, metavar="N", help="iterations")
    p.add_argument("--duration", type=duration_type(),
                   default=None, metavar="S", help="record length, s")
    p.add_argument("--data", default=None, metavar="FILE",
                   help="benchmark data file (identify: the measured record of the model "
                        "table, or none)")
    p.add_argument("--precision", choices=["float", "double"], default=None,
                   help="arithmetic of exported C")
    p.add_argument("--controllers", default=None, help="comma-separated subset")
    p.add_argument("--steps", type=count_type(MAX_SAMPLES, "MAX_SAMPLES"),
                   default=None, metavar="N", help="simulated steps")
    p.add_argument("--no-study", action="store_true", help="skip optional studies")
    p.add_argument("--ilc-trials", type=trials_type, default=None, metavar="N",
                   help="clip: trials of the learning loop on the optimal table (0: none)")
    p.add_argument("--verbose", "-v", action="store_true", help="print progress")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run, bench=name)


def add_parser(subparsers):
    p = subparsers.add_parser("bench", help="benchmarks against peer tools (JSON results)",
                              description="Benchmarks: sim (the studio's simulation against "
                                          "python-control), identify, boucwen, tune, codegen, "
                                          "scan, device, sweep, run, clip.")
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    s = sub.add_parser("sim", help="closed-loop benchmark simulation vs python-control",
                       description="The thesis benchmark simulated by the studio (one "
                                   "scenario and a batch) against python-control's "
                                   "input_output_response on the same plant and voltage.")
    add_problem(s)
    s.add_argument("--scenarios", type=count_type(MAX_SCENARIOS, "MAX_SCENARIOS"),
                   default=64, metavar="N",
                   help="scenarios of the batch run (default 64)")
    s.add_argument("--duration", type=duration_type(), default=None, metavar="S",
                   help="studio horizon, s (default: the problem's, 10 s for the thesis)")
    s.add_argument("--pc-duration", type=duration_type(), default=1.0, metavar="S",
                   help="python-control horizon with its default solver settings (default 1 s)")
    s.add_argument("--pc-tight-duration", type=duration_type(), default=0.1, metavar="S",
                   help="python-control horizon with tight tolerances (default 0.1 s)")
    s.add_argument("--threads", type=count_type(MAX_WORKERS, "MAX_WORKERS"),
                   default=None, metavar="N",
                   help="threads of the batch run (default: CPUs)")
    s.add_argument("--seed", type=seed_type(), default=None, help="seed (default: the problem's)")
    s.add_argument("--no-jit", action="store_true", help="interpreted loop only")
    s.add_argument("--no-vm", action="store_true", help="do not time the interpreted loop")
    s.add_argument("--out", default=str(DEFAULT_DIR / "sim.json"), metavar="FILE",
                   help=f"JSON result (default {DEFAULT_DIR / 'sim.json'})")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress messages")
    add_force(s)
    add_json(s)
    s.set_defaults(func=run)
    helps = {"identify": "least squares vs PSO and pyswarms on the same record",
             "boucwen": "the Bouc-Wen hysteretic benchmark (Noel and Schoukens)",
             "tune": "robust tuning benchmark",
             "codegen": "instructions per step of the exported C",
             "scan": "fast periodic scan: ilc and rc against fixed-structure loops "
                     "(--max-iter: ILC trials)",
             "device": "ILC on the GCS device simulator through PIPython against the "
                       "simulated trials (--max-iter: trials)",
             "sweep": "1000-scenario Monte-Carlo sweep: local Dask cluster against in-process "
                      "threads (--duration: horizon, default 1 s)",
             "run": "studio tune imc and studio run, cold and warm, each a fresh process "
                    "(the same result hashes)",
             "clip": "clip-limited triangle: the optimal feedforward against an independent "
                     "optimum, and the loop on its table against each scenario's own optimum "
                     "(--duration: horizon, default 0.6 s; --max-iter: IPOPT iterations per "
                     "solve, default 300; --ilc-trials: learning trials on the table, "
                     "default 10, 0: none)"}
    for name in DELEGATES:
        _add_delegate(sub, name, helps[name])
    p.set_defaults(func=_no_bench)


def _no_bench(args) -> int:
    raise StudioError(f"choose a benchmark: studio bench {{sim,{','.join(DELEGATES)}}}")


def _out_path(path, default: Path, force: bool) -> Path:
    from studio.outputs import check_out_file

    out = Path(path) if path else default
    if out == default and not out.parent.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
    return check_out_file(out, force)


def _run_sim(args) -> int:
    import sys

    from studio.cli import emit_json

    if args.scenarios < 1:
        raise StudioError(f"--scenarios must be >= 1, got {args.scenarios}")
    for opt in ("duration", "pc_duration", "pc_tight_duration"):
        v = getattr(args, opt)
        if v is not None and not v > 0:
            raise StudioError(f"--{opt.replace('_', '-')} must be > 0 s, got {v!r}")
    problem = load(args)
    out = _out_path(args.out, DEFAULT_DIR / "sim.json", args.force)
    quiet = args.quiet or args.json
    log = None if quiet else (lambda msg: print(f"bench sim: {msg}", file=sys.stderr))
    from studio.bench.sim import run_bench_sim

    result = run_bench_sim(problem, n_scenarios=args.scenarios, duration_s=args.duration,
                           pc_duration_s=args.pc_duration,
                           pc_tight_duration_s=args.pc_tight_duration, jit=not args.no_jit,
                           threads=args.threads, seed=args.seed, vm=not args.no_vm, log=log)
    from studio.outputs import json_safe as _finite

    write_text(out, json.dumps(_finite(result), indent=2) + "\n", force=args.force)
    if args.json:
        emit_json(result)
        return 0
    st, r, pc = result["studio"], result["ratios"], result["python_control"]
    print(f"bench sim {result['problem']} ({st['controller']}, {st['n_samples']} samples, "
          f"{'JIT' if st['jit'] else 'interpreted'}): one scenario {st['single_s']:.3f} s, "
          f"{st['n_scenarios']} scenarios {st['batch_s']:.2f} s "
          f"({r['batch_over_single']:.1f}x one)")
    print(f"  python-control {pc['default']['wall_per_simulated_s']:.2f} s per simulated s "
          f"(default RK45): studio {r['single_speedup_vs_pc_default']:.0f}x faster; agreement "
          f"{pc['default']['agreement_rms_m']:.2e} m RMS (tight: "
          f"{pc['tight']['agreement_rms_m']:.2e} m, {r['single_speedup_vs_pc_tight']:.0f}x)")
    if "speed_vs_hand_c_loop" in r:
        print(f"  hand-written C loop {result['hand_c_loop']['wall_s']:.3f} s: the studio runs at "
              f"{100 * r['speed_vs_hand_c_loop']:.0f} % of its speed (same outputs: "
              f"{result['hand_c_loop']['outputs_equal_studio']})")
    print(f"  targets met: {result['targets']['met']}; wrote {out}")
    return 0


def _call_delegate(name: str, args) -> dict:
    import importlib

    module, fname = DELEGATES[name]
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (module == exc.name or module.startswith(exc.name + ".")):
            raise StudioError(f"bench {name} is not available: {module} is not installed "
                              f"(it provides {fname})") from None
        raise StudioError(f"bench {name} is not available: {module} needs the missing package "
                          f"{exc.name!r} (pip install 'piezo-studio[bench]')") from None
    fn = getattr(mod, fname, None)
    if fn is None:
        raise StudioError(f"bench {name} is not available: {module} has no {fname}")
    out = _out_path(args.out, DEFAULT_DIR / f"{name}.json", args.force)
    opts = {"out_path": str(out), "force": args.force, "problem_path": args.problem,
            "seed": args.seed, "max_iter": args.max_iter, "duration_s": args.duration,
            "data_path": args.data, "precision": args.precision,
            "controllers": [c.strip() for c in args.controllers.split(",") if c.strip()]
            if args.controllers else None,
            "n_steps": args.steps, "verbose": args.verbose,
            "study": False if args.no_study else None,
            "ilc_trials": getattr(args, "ilc_trials", None),
            "progress": args.verbose or None}
    opts = {k: v for k, v in opts.items() if v is not None}
    params = list(inspect.signature(fn).parameters.values())
    if params and params[0].name in ("args_or_options", "args", "options"):
        return fn(opts)
    accepted = {p.name for p in params}
    kwargs = {k: v for k, v in opts.items() if k in accepted}
    missing = [p.name for p in params if p.default is inspect.Parameter.empty
               and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in kwargs]
    if missing:
        raise StudioError(f"bench {name}: {module}.{fname} needs {missing}, which this command "
                          "cannot supply")
    return fn(**kwargs)


def run(args) -> int:
    from studio.cli import emit_json

    if args.bench == "sim":
        return _run_sim(args)
    result = _call_delegate(args.bench, args)
    if args.json:
        emit_json(result if isinstance(result, dict) else {"result": result})
    else:
        keys = [k for k, v in (result or {}).items() if isinstance(v, (int, float, bool, str))]
        summary = ", ".join(f"{k}={result[k]}" for k in keys[:6])
        print(f"bench {args.bench}: done{'; ' + summary if summary else ''}")
    return 0
