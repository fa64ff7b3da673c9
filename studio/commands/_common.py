"""Options and helpers shared by the commands."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from studio.errors import StudioError

DEFAULT_PROBLEM = "problems/thesis.toml"


def add_problem(p, required: bool = False):
    p.add_argument("--problem", "-p", default=None if required else DEFAULT_PROBLEM,
                   required=required, metavar="FILE",
                   help=f"problem file (TOML){'' if required else f'; default {DEFAULT_PROBLEM}'}")


def add_json(p):
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def add_force(p):
    p.add_argument("--force", action="store_true", help="overwrite existing output")


def load(args):
    from studio.problem import load_problem

    return load_problem(args.problem)


def check_out_file(path: str | Path, force: bool) -> Path:
    path = Path(path)
    if path.exists() and not force:
        raise StudioError("output exists; pass --force to overwrite it", where=str(path))
    if not path.parent.exists():
        raise StudioError("output directory does not exist", where=str(path.parent))
    return path


def atomic_write_text(path: str | Path, text: str, force: bool = False) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same directory, then rename."""
    path = check_out_file(path, force)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
