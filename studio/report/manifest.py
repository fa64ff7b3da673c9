"""Provenance of a report: versions, platform, commit, seeds, wall times and result hashes.

Numeric-result hash
-------------------
Two runs of the same problem with the same code must be recognisable as giving the same numbers,
while wall times, temporary paths and the last bits of floating point may differ.  The hash is
therefore taken over a canonical form of the results:

- keys sorted, no whitespace (``json.dumps(..., sort_keys=True, separators=(",", ":"))``);
- every float written with 12 significant digits (``format(v, ".12g")``, ``-0`` as ``0``): the
  results' own accuracy is far coarser (an RMS error of a few nm is known to 1e-6 at best),
  and 12 digits absorb the 1e-15 relative differences that a changed summation order or a
  vectorised library call may cause, while any real change of a result shows;
- NaN and infinities as the strings ``"nan"``, ``"inf"``, ``"-inf"``; integers as integers,
  booleans as booleans; strings are kept (they name things) except those dropped below;
- timing keys (:data:`TIMING_KEYS` and keys ending in ``_<timing key>``: wall times, compile and
  solve times) are dropped, and so are
  the keys of :data:`VOLATILE_KEYS` (file paths, compiler command lines and their messages),
  which depend on where and when a run happened, not on what it computed.

The hash is ``sha256`` of the UTF-8 bytes of that JSON text, hex-encoded.

Paths
-----
A report is meant to be committed, so the manifest names files as :func:`portable_path` does:
relative to the repository (the git work tree holding the studio), ``~/...`` under the home
directory, absolute only elsewhere; :func:`resolve_portable` reads such a name back.  The
interpreter is named that way too.  None of this enters a hash: the hashes cover the results and
the series, not the manifest, and ``path`` and ``cache_dir`` are volatile keys anyway.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from studio.outputs import json_safe

#: significant digits of floats in the canonical form (see the module docstring)
SIGNIFICANT_DIGITS = 12

#: keys whose values are durations of the run, not results (dropped before hashing), and the
#: endings that mark such keys (``swarm_wall_s``, ``sil_compile_s``)
TIMING_KEYS = frozenset({"wall_s", "compile_s", "solve_s", "elapsed_s", "build_s", "verify_s"})
TIMING_SUFFIXES = tuple(f"_{k}" for k in sorted(TIMING_KEYS))

#: keys whose values depend on the machine or the moment, not on the computation
VOLATILE_KEYS = frozenset({"out_dir", "files", "library", "command", "stderr", "stdout",
                           "path", "paths", "build_dir", "cache_dir", "finished_utc",
                           "started_utc", "tool", "compiler_version"})

#: packages whose versions a manifest lists
PACKAGES = ("casadi", "numpy", "scipy", "control", "cvxpy", "matplotlib", "rich", "pyarrow")


def canonical(obj):
    """The canonical form of a JSON-like tree (see the module docstring).

    Parameters
    ----------
    obj : dict, list, tuple, numpy array, float, int, bool, str or None
        The tree (floats in any unit).

    Returns
    -------
    object
        The same tree with floats replaced by 12-significant-digit strings, numpy types by Python
        ones, and timing and volatile keys removed.
    """
    return json_safe(obj, nonfinite="string", float_format=_twelve_digits, drop_key=_dropped)


def _twelve_digits(v: float) -> str:
    if v == 0.0:
        return "0"  # -0.0 and 0.0 are the same result
    return format(v, f".{SIGNIFICANT_DIGITS}g")


def _dropped(key: str) -> bool:
    return key in TIMING_KEYS or key.endswith(TIMING_SUFFIXES) or key in VOLATILE_KEYS


def canonical_json(obj) -> str:
    """``json.dumps`` of :func:`canonical` with sorted keys and no whitespace."""
    return json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def numeric_hash(obj) -> str:
    """sha256 (hex) of :func:`canonical_json` of ``obj``: equal for runs with equal results."""
    return hashlib.sha256(canonical_json(obj).encode("utf-8")).hexdigest()


def columns_hash(columns: dict) -> str:
    """:func:`numeric_hash` of named columns (name -> 1-D array), e.g. a time series; the file
    format does not enter it.

    The same text as :func:`canonical_json` of ``{name: array}``, built column by column: the
    general walk over half a million floats of a report's series took seconds, this a fraction
    (``format(v, ".12g")`` already writes ``nan``, ``inf`` and ``-inf`` as the canonical form
    does; only zeros, ``-0`` among them, are rewritten as ``0``).
    """
    parts = []
    for key in sorted(str(k) for k in columns):
        if _dropped(key):
            continue
        a = np.asarray(columns[key] if key in columns else columns[_original_key(columns, key)],
                       float).ravel()
        text = list(map(_TWELVE.format, a.tolist()))
        for i in np.flatnonzero(a == 0.0):
            text[int(i)] = "0"
        body = '"' + '","'.join(text) + '"' if text else ""
        parts.append(json.dumps(key, ensure_ascii=True) + ":[" + body + "]")
    return hashlib.sha256(("{" + ",".join(parts) + "}").encode("utf-8")).hexdigest()


_TWELVE = f"{{:.{SIGNIFICANT_DIGITS}g}}"


def _original_key(columns: dict, key: str):
    """The key of ``columns`` whose string form is ``key``."""
    return next(k for k in columns if str(k) == key)


def file_sha256(path) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def package_versions(packages=PACKAGES) -> dict:
    """Installed versions of ``packages`` (None when one is not installed) and of Python."""
    out = {}
    for name in packages:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    return out


def platform_info() -> dict:
    """Operating system, machine and Python implementation of this run; the interpreter as
    :func:`portable_path` names it."""
    return {"system": platform.system(), "release": platform.release(),
            "machine": platform.machine(), "platform": platform.platform(),
            "python_implementation": platform.python_implementation(),
            "executable": portable_path(sys.executable)}


def work_tree(start: str | Path | None = None) -> Path | None:
    """The root of the git work tree holding ``start`` (default: this package), or None.

    The first directory, from ``start`` upwards, that holds a ``.git`` directory or file.
    """
    here = Path(start) if start is not None else Path(__file__).resolve().parent
    here = here.resolve()
    for d in [here, *here.parents]:
        if (d / ".git").exists():
            return d
    return None


def repository_root() -> Path | None:
    """The repository a report's file names are relative to: the work tree of this studio,
    else the one holding the working directory (None outside any)."""
    return work_tree() or work_tree(Path.cwd())


def portable_path(path, root: str | Path | None = None) -> str:
    """A path as a committed report names it.

    Parameters
    ----------
    path : str or os.PathLike
        The file (relative to the working directory, or absolute).
    root : str or os.PathLike, optional
        The repository (default :func:`repository_root`).

    Returns
    -------
    str
        POSIX text: relative to ``root`` when inside it (``problems/thesis.toml``), else
        ``~/...`` under the home directory, else absolute.
    """
    p = Path(os.path.abspath(Path(path).expanduser()))
    root = Path(root) if root is not None else repository_root()
    bases = [(Path(os.path.abspath(root)), None)] if root is not None else []
    bases.append((Path.home(), "~"))
    for base, prefix in bases:
        try:
            rel = p.relative_to(base)
        except ValueError:
            continue
        text = rel.as_posix()
        return text if prefix is None else (f"~/{text}" if text != "." else "~")
    return p.as_posix()


def resolve_portable(text: str, roots=()) -> Path:
    """The file a :func:`portable_path` name means here.

    Parameters
    ----------
    text : str
        The name from a manifest.
    roots : sequence of str or os.PathLike
        Directories a relative name may be relative to, tried in order after
        :func:`repository_root`; the first that holds the file wins.

    Returns
    -------
    pathlib.Path
        The path (which may not exist, when no candidate does: then relative to the first root).
    """
    p = Path(text).expanduser()
    if p.is_absolute():
        return p
    candidates = [r for r in (repository_root(), *roots) if r is not None]
    for base in candidates:
        if (Path(base) / p).exists():
            return Path(base) / p
    return (Path(candidates[0]) if candidates else Path.cwd()) / p


def git_commit(start: str | Path | None = None) -> str | None:
    """The commit checked out in the git work tree holding ``start`` (default: this package).

    Reads ``.git/HEAD`` and the ref it names (loose or packed) directly, so no ``git``
    executable is needed.

    Returns
    -------
    str or None
        The 40-hex-digit commit, or None outside a git checkout (e.g. an installed wheel).
    """
    here = Path(start) if start is not None else Path(__file__).resolve().parent
    here = here.resolve()
    for d in [here, *here.parents]:
        git = d / ".git"
        if git.is_file():  # a worktree or submodule: "gitdir: <path>"
            text = git.read_text().strip()
            if text.startswith("gitdir:"):
                git = (d / text.split(":", 1)[1].strip()).resolve()
        if not git.is_dir():
            continue
        try:
            head = (git / "HEAD").read_text().strip()
        except OSError:
            return None
        if not head.startswith("ref:"):
            return head if _is_sha(head) else None
        ref = head.split(":", 1)[1].strip()
        common = git
        if (git / "commondir").is_file():
            common = (git / (git / "commondir").read_text().strip()).resolve()
        for base in (git, common):
            loose = base / ref
            if loose.is_file():
                sha = loose.read_text().strip()
                return sha if _is_sha(sha) else None
        packed = common / "packed-refs"
        if packed.is_file():
            for line in packed.read_text().splitlines():
                parts = line.split()
                if len(parts) == 2 and parts[1] == ref and _is_sha(parts[0]):
                    return parts[0]
        return None  # a branch without commits yet
    return None


def _is_sha(text: str) -> bool:
    return len(text) == 40 and all(c in "0123456789abcdef" for c in text.lower())


def build_manifest(*, problem, stages: list[dict], total_wall_s: float, results: dict,
                   timeseries: dict, seeds: dict, options: dict, cache_dir: str | None,
                   finished_utc: str) -> dict:
    """The ``manifest.json`` document of a report.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem the report is about.
    stages : list of dict
        One entry per stage: ``name``, ``key`` (cache key), ``cached`` (bool), ``wall_s`` (s).
    total_wall_s : float
        Wall time of the whole run, s.
    results : dict
        The numeric results (``results.json``); hashed as a whole and per top-level section.
    timeseries : dict
        File name (relative to the report) -> column dict (name -> array) of each series written
        (Parquet files); hashed per file with :func:`columns_hash`.
    seeds : dict
        Every seed used, by purpose.
    options : dict
        The flow options of the run.
    cache_dir : str, os.PathLike or None
        Where stage results are cached (None: caching off); written as :func:`portable_path`.
    finished_utc : str
        ISO 8601 time the run finished (UTC).

    Returns
    -------
    dict
        JSON-ready manifest.
    """
    from studio import __version__

    return {
        "format": "piezo-studio/report-manifest/1",
        "studio_version": __version__,
        "versions": package_versions(),
        "platform": platform_info(),
        "git_commit": git_commit(),
        "problem": {"name": problem.name, "path": portable_path(problem.path),
                    "sha256": problem.sha256, "seed": problem.seed},
        "seeds": seeds,
        "options": options,
        "cache_dir": portable_path(cache_dir) if cache_dir is not None else None,
        "stages": stages,
        "total_wall_s": total_wall_s,
        "finished_utc": finished_utc,
        "hash": {
            "method": (f"sha256 of canonical JSON: sorted keys, no whitespace, floats to "
                       f"{SIGNIFICANT_DIGITS} significant digits, NaN/inf as strings, timing keys "
                       f"{sorted(TIMING_KEYS)} (and keys ending in _<timing key>) and volatile "
                       f"keys {sorted(VOLATILE_KEYS)} removed "
                       "(studio.report.manifest.numeric_hash)"),
            "results": numeric_hash(results),
            "sections": {k: numeric_hash(v) for k, v in sorted(results.items())},
            "timeseries": {k: columns_hash(v) for k, v in sorted(timeseries.items())},
        },
    }
