"""Command-line interface: ``studio <command> ...``.

Each command lives in ``studio/commands/<name>.py`` and provides ``add_parser(subparsers)`` (which
registers the command and sets ``func`` to a ``run(args) -> int``).  Commands are thin: load the
problem, call one flow function, write the result.  User mistakes raise
:class:`studio.errors.StudioError`, printed here as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import warnings

from studio import __version__
from studio import outputs
from studio.errors import StudioError
from studio.interrupts import exit_code, raise_if_stop_pending, signals_as_exceptions
from studio.outputs import json_safe

#: order in which commands are listed in ``studio --help`` (the design flow); others follow
ORDER = ["run", "simulate", "datagen", "identify", "tune", "compare", "codegen", "bench"]


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``studio tune: error: argument --seed: ...`` and exit 2
    (the standard parser prints its usage block first; ``--help`` still shows it)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see '{self.prog} --help'\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="studio",
        description="piezo-studio: identify, tune, compare and export hysteresis compensators "
                    "for piezoelectric nanopositioners.",
    )
    parser.add_argument("--version", action="version", version=f"piezo-studio {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    import studio.commands as pkg

    names = [m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_")]
    names.sort(key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))
    for name in names:
        mod = importlib.import_module(f"studio.commands.{name}")
        if hasattr(mod, "add_parser"):
            mod.add_parser(sub)
    return parser


def emit_json(obj) -> None:
    """Print one JSON object on stdout (NaN/inf written as null)."""
    print(json.dumps(json_safe(obj), indent=None, sort_keys=False))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a refused option (exit 2, one line), or --help/--version (0)
        return int(exc.code or 0)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    first_write = len(outputs.WRITTEN)
    # warnings (numpy's RuntimeWarnings, say) are held: a refused command prints its one line
    # only, a finished one prints each distinct warning once, as one line, after its output
    with warnings.catch_warnings(record=True) as caught:
        try:
            with signals_as_exceptions():
                code = int(args.func(args) or 0)
                raise_if_stop_pending()  # a stop a library swallowed still ends in 128 + N
        except StudioError as err:
            print(f"studio {args.command}: error: {err}", file=sys.stderr)
            return err.exit_code
        except KeyboardInterrupt as exc:
            print(f"studio {args.command}: "
                  f"{interrupted_message(outputs.WRITTEN[first_write:])}", file=sys.stderr)
            return exit_code(exc)
    seen = set()
    for w in caught:
        text = " ".join(str(w.message).split())
        if (w.category, text) not in seen:
            seen.add((w.category, text))
            print(f"studio {args.command}: warning: {w.category.__name__}: {text}",
                  file=sys.stderr)
    return code


def interrupted_message(written) -> str:
    """What a stopped command says: nothing written (the previous outputs are intact), or
    which outputs were already complete when the stop came."""
    # files written into a temporary directory (a stage's, a staged report's) were removed
    # with it on the way out: only what still exists was an output
    written = [p for p in written if p.exists()]
    if not written:
        return "interrupted; nothing was written"
    return "interrupted after writing " + ", ".join(str(p) for p in written)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
