"""The studio's on-disk caches: what they hold, and clearing them (``studio cache info|clear``).

Both live under :func:`studio.numerics.compile.cache_root` (``$STUDIO_CACHE_DIR``, else
``$XDG_CACHE_HOME/piezo-studio``, else ``~/.cache/piezo-studio``):

- ``jit/``: compiled CasADi functions (shared libraries named by the hash of their C source,
  compiler and flags; :mod:`studio.numerics.compile`);
- ``flow/``: the design flow's stage results, keyed by the hash of each stage's inputs and the
  studio's code (:mod:`studio.flow.cache`).

Deleting either is always safe: what is missing is recomputed.  Clearing removes the entries and
keeps the two directories, so a process compiling or writing a stage meanwhile still renames its
finished entry into place (every entry is written under a temporary name first); an entry being
loaded by another process stays readable until that process closes it (POSIX unlink).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["CachePart", "cache_parts", "clear_cache", "PARTS"]

#: the caches by name, in the order they are listed
PARTS = ("jit", "flow")


@dataclass
class CachePart:
    """One cache directory and what it holds.

    Attributes
    ----------
    name : str
        ``"jit"`` or ``"flow"``.
    path : pathlib.Path
    entries : int
        Compiled libraries (``jit``) or stage results (``flow``).
    size_bytes : int
        Bytes of every file below ``path``.
    by_stage : dict
        ``flow`` only: entries per stage (``tune:imc`` ...).
    """

    name: str
    path: Path
    entries: int = 0
    size_bytes: int = 0
    by_stage: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"name": self.name, "path": str(self.path), "entries": self.entries,
                "size_bytes": self.size_bytes, "by_stage": dict(self.by_stage)}


def _paths() -> dict:
    from studio.flow.cache import default_cache_dir
    from studio.numerics.compile import cache_root

    return {"jit": cache_root() / "jit", "flow": default_cache_dir()}


def _size(path: Path) -> int:
    total = 0
    for f in path.rglob("*"):
        try:
            if f.is_file() and not f.is_symlink():
                total += f.stat().st_size
        except OSError:  # removed meanwhile
            pass
    return total


def _entries(name: str, path: Path) -> tuple[list[Path], dict]:
    """The entries of one cache: libraries of ``jit``, ``<stage>/<key>`` directories of
    ``flow`` (with the count per stage)."""
    if not path.is_dir():
        return [], {}
    if name == "jit":
        return sorted(p for p in path.iterdir() if p.is_file()), {}
    out, by_stage = [], {}
    for stage in sorted(p for p in path.iterdir() if p.is_dir()):
        keys = sorted(p for p in stage.iterdir() if p.is_dir())
        if keys:
            by_stage[stage.name] = len(keys)
        out.extend(keys)
    return out, by_stage


def cache_parts(parts=PARTS) -> list[CachePart]:
    """What each cache of ``parts`` holds (a missing directory holds nothing)."""
    out = []
    for name, path in _paths().items():
        if name not in parts:
            continue
        entries, by_stage = _entries(name, path)
        out.append(CachePart(name, path, len(entries), _size(path) if path.is_dir() else 0,
                             by_stage))
    return out


def clear_cache(parts=PARTS) -> list[CachePart]:
    """Remove every entry of the caches in ``parts``; returns what was removed (entries,
    bytes).  The directories themselves stay (see the module docstring)."""
    removed = []
    for part in cache_parts(parts):
        entries, _ = _entries(part.name, part.path)
        for e in entries:
            if e.is_dir():
                shutil.rmtree(e, ignore_errors=True)
            else:
                try:
                    e.unlink()
                except FileNotFoundError:
                    pass
        removed.append(part)
    return removed
