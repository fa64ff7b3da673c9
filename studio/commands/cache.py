"""``studio cache info|clear``: the compiled-function and stage caches (:mod:`studio.cache`)."""

from __future__ import annotations

from studio.commands._common import add_json


def add_parser(sub):
    p = sub.add_parser("cache", help="show or clear the studio's caches",
                       description="The compiled CasADi functions (jit) and the design flow's "
                                   "stage results (flow), under $STUDIO_CACHE_DIR (default "
                                   "~/.cache/piezo-studio).  Clearing is always safe: what is "
                                   "missing is recomputed.")
    verbs = p.add_subparsers(dest="verb", metavar="ACTION")
    q = verbs.add_parser("info", help="where the caches are and what they hold")
    add_json(q)
    q.set_defaults(func=run_info)
    q = verbs.add_parser("clear", help="remove the caches' entries")
    q.add_argument("--jit", action="store_true", help="only the compiled functions")
    q.add_argument("--flow", action="store_true", help="only the stage results")
    add_json(q)
    q.set_defaults(func=run_clear)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _mb(n: int) -> str:
    return f"{n / 2 ** 20:.1f} MB"


def run_info(args) -> int:
    from studio.cache import cache_parts
    from studio.cli import emit_json

    parts = cache_parts()
    if args.json:
        emit_json({"parts": [p.to_dict() for p in parts]})
        return 0
    for p in parts:
        print(f"{p.name:5s} {p.path}: {p.entries} entries, {_mb(p.size_bytes)}")
        for stage, n in p.by_stage.items():
            print(f"        {stage}: {n}")
    return 0


def run_clear(args) -> int:
    from studio.cache import PARTS, clear_cache
    from studio.cli import emit_json

    chosen = tuple(n for n in PARTS if getattr(args, n)) or PARTS
    parts = clear_cache(chosen)
    if args.json:
        emit_json({"cleared": [p.to_dict() for p in parts]})
        return 0
    for p in parts:
        print(f"cleared {p.name} ({p.path}): {p.entries} entries, {_mb(p.size_bytes)}")
    return 0
