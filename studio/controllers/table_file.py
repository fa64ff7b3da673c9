"""Wave-table files: a learned or optimised voltage table, stored to be played back or exported.

What ``studio tune ilc --out DIR`` writes as ``DIR/table.json`` and ``studio codegen table
--table FILE`` reads.  UTF-8 JSON, one object:

``format``
    :data:`FORMAT`.
``source``
    Where the table came from: one of :data:`SOURCES` (``"ilc"``, ``"optimal-ff"``,
    ``"device-learn"``, ``"feedforward"``).
``base``
    The feedback controller under the table (a key of
    :data:`studio.controllers.registry.TABLE_HOSTS`; ``"ff"``: none, the table alone).
``period_s``
    The control period the table is played at, s (the problem's ``Ts_s``).
``n_points``
    The number of samples of ``table_V``.
``table_V``
    The command of every sample, V, as in :mod:`studio.controllers.table`: ``v_k`` is commanded
    at sample k; a loop with d samples of computation delay applies it at k + d
    (:func:`studio.controllers.table.table_samples`).
``problem``, ``problem_sha256``
    The problem the table was made for: its name and file hash.
``result``
    Free summary of how it was made (RMS values, trials...), optional.
``start_V``, ``dv_V``
    Optional, written by ``studio tune ilc``: the first table ``v_0`` the learning started from
    (``n_points`` samples, V) and the learned correction ``dv`` (``n_points - shift`` samples, V),
    so that ``table_V[:len(dv_V)] = start_V[:len(dv_V)] + dv_V`` and the rest holds the sample
    before; ``studio codegen table --learning`` continues the learning from them.  Files
    without them stay valid.

Every reader goes through :func:`load_table_file`, which refuses anything else with a one-line
:class:`~studio.errors.StudioError` ``"<path>: <key>: what is wrong; how to fix it"``, as
:func:`studio.tune.params_file.load_params` does for parameter files.  :func:`write_table_file`
writes atomically (:func:`studio.outputs.write_text`) and refuses to replace a file without
``force``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from studio.controllers.domains import (DuplicateKey, check_made_for, no_duplicate_keys,
                                       short_repr, shown_key)
from studio.errors import StudioError

__all__ = ["FORMAT", "SOURCES", "load_table_file", "table_document", "table_text",
           "write_table_file"]

FORMAT = "piezo-studio/wave-table/1"
#: what made a table
SOURCES = ("ilc", "optimal-ff", "device-learn", "feedforward")
#: keys every file holds, with their JSON types (``float`` accepts JSON integers too)
REQUIRED_KEYS = {"format": str, "source": str, "base": str, "period_s": float, "n_points": int,
                 "table_V": list}
#: keys naming the problem the table was made for (required unless ``any_problem``)
PROBLEM_KEYS = {"problem": str, "problem_sha256": str}
#: informational keys
OPTIONAL_KEYS = {"result": dict, "start_V": list, "dv_V": list}
#: the optional keys holding voltages (V), with what they are
LEARNING_KEYS = {"start_V": "the first table of the learning",
                 "dv_V": "the learned correction"}
#: how to get a valid file, quoted in the refusals
REWRITE_HINT = "write one with 'studio tune ilc ... --out DIR' (DIR/table.json)"
ANY_PROBLEM_HINT = "pass --any-problem (or --force) to use it anyway"
#: relative agreement of ``period_s`` with the problem's ``Ts_s``
PERIOD_REL_TOL = 1e-9


def _table_array(table_V) -> np.ndarray:
    v = np.asarray(table_V, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise StudioError(f"a voltage table is one non-empty row of samples (V), got shape "
                          f"{v.shape}")
    if not np.all(np.isfinite(v)):
        k = int(np.flatnonzero(~np.isfinite(v))[0])
        raise StudioError(f"table_V[{k}] = {v[k]} is not finite")
    return v


def table_document(table_V, problem, *, period_s: float, source: str, base: str = "ff",
                   result: dict | None = None, start_V=None, dv_V=None) -> dict:
    """The wave-table document of ``table_V`` for ``problem`` (see the module docstring).

    Parameters
    ----------
    table_V : array_like, shape (N,)
        The command of every sample, V (finite).
    problem : studio.problem.Problem
        The problem the table was made for (its name and hash are recorded).
    period_s : float
        The control period the table is played at, s.
    source : str
        One of :data:`SOURCES`.
    base : str
        The feedback under the table (a key of
        :data:`studio.controllers.registry.TABLE_HOSTS`; ``"ff"``: none).
    result : dict, optional
        Free summary (RMS in m, trials, ...), JSON-able after :func:`studio.outputs.json_safe`.
    start_V : array_like, shape (N,), optional
        The first table of a learning run, V (with ``dv_V``).
    dv_V : array_like, shape (N - shift,), optional
        The learned correction, V: 1 to N samples (with ``start_V``).

    Returns
    -------
    dict
        ``table_V`` (and ``start_V``, ``dv_V``) as lists of floats.

    Raises
    ------
    StudioError
        An empty or non-finite table, an unknown source or base, a non-positive period, only one
        of ``start_V`` and ``dv_V``, or either of the wrong length.
    """
    from studio.controllers.registry import TABLE_HOSTS

    v = _table_array(table_V)
    if source not in SOURCES:
        raise StudioError(f"unknown table source {source!r}; use one of {', '.join(SOURCES)}")
    if base not in TABLE_HOSTS:
        raise StudioError(f"unknown base {base!r}; use one of {', '.join(TABLE_HOSTS)}")
    period_s = float(period_s)
    if not (math.isfinite(period_s) and period_s > 0):
        raise StudioError(f"period_s = {period_s} must be a positive period in s")
    doc = {"format": FORMAT, "source": source, "base": base, "period_s": period_s,
           "n_points": int(v.size), "table_V": v.tolist(), "problem": problem.name,
           "problem_sha256": problem.sha256}
    if result is not None:
        doc["result"] = dict(result)
    if (start_V is None) != (dv_V is None):
        raise StudioError("start_V and dv_V go together: the first table and the learned "
                          "correction")
    if start_V is not None:
        start, dv = _table_array(start_V), _table_array(dv_V)
        if start.size != v.size or dv.size > v.size:
            raise StudioError(f"start_V holds {start.size} and dv_V {dv.size} samples for a "
                              f"table of {v.size}; start_V needs {v.size}, dv_V at most as many")
        doc["start_V"], doc["dv_V"] = start.tolist(), dv.tolist()
    return doc


def table_text(doc: dict) -> str:
    """The file text of a wave-table document: strict JSON (non-finite summary values as null),
    ``repr`` floats, so that ``table_V`` reads back bit-identically."""
    from studio.outputs import json_safe

    return json.dumps(json_safe(doc), indent=1, allow_nan=False) + "\n"


def write_table_file(path, table_V, problem, *, period_s: float, source: str, base: str = "ff",
                     result: dict | None = None, force: bool = False) -> Path:
    """Write a wave-table file atomically (see :func:`table_document` for the arguments).

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    force : bool
        Replace an existing file (default: refuse, naming it).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    StudioError
        A bad table (see :func:`table_document`), an existing file without ``force``, a missing
        or unwritable directory.
    """
    from studio.outputs import write_text

    doc = table_document(table_V, problem, period_s=period_s, source=source, base=base,
                         result=result)
    return write_text(path, table_text(doc), force=force)


# -- reading ----------------------------------------------------------------------------------
def load_table_file(path, problem=None, any_problem: bool = False) -> dict:
    """Read and validate a wave-table file.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    problem : studio.problem.Problem, optional
        The problem it will be played on: ``period_s`` must be its ``Ts_s`` and, unless
        ``any_problem``, ``problem`` and ``problem_sha256`` its name and file hash (a problem
        read from no file, with an empty hash, is matched by name only).
    any_problem : bool
        Accept a table made for another problem (the period is still checked).

    Returns
    -------
    dict
        The document, with ``table_V`` as a float64 :class:`numpy.ndarray` of ``n_points``
        samples (V) and ``period_s`` as a float (s); ``start_V`` and ``dv_V``, where present, as
        float64 arrays too (V).

    Raises
    ------
    StudioError
        Anything wrong, as one line ``"<path>: <key>: what is wrong; how to fix it"``.
    """
    path = Path(path)
    if not path.is_file():
        raise StudioError(f"no such wave-table file; {REWRITE_HINT}", where=str(path))
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise StudioError(f"cannot read the wave-table file ({exc.strerror})",
                          where=str(path)) from None
    try:
        doc = json.loads(raw.decode("utf-8"), object_pairs_hook=no_duplicate_keys,
                         parse_constant=_no_constant)
    except UnicodeDecodeError as exc:
        raise StudioError(f"not UTF-8 text (offset {exc.start}); a wave-table file is UTF-8 "
                          f"JSON: {REWRITE_HINT}", where=str(path)) from None
    except json.JSONDecodeError as exc:
        raise StudioError(f"not valid JSON ({exc.msg} at line {exc.lineno}); {REWRITE_HINT}",
                          where=str(path)) from None
    except RecursionError:
        raise StudioError("not valid JSON (nested too deeply)", where=str(path)) from None
    except DuplicateKey as exc:
        raise StudioError(f"not valid: the key {_key(exc.args[0])} appears twice in an object; "
                          "keep one", where=str(path)) from None
    except _NonFinite as exc:
        raise StudioError(f"not strict JSON: {exc.args[0]} is no JSON number; every value must "
                          "be finite", where=str(path)) from None
    _check_layout(doc, path, _key)
    v = _check_table(doc, path)
    if problem is not None:
        _check_period(doc, problem, path)
        if not any_problem:
            _check_problem(doc, problem, path)
    out = dict(doc)
    out["period_s"] = float(doc["period_s"])
    out["table_V"] = v
    out.update(_check_learning(doc, path))
    return out


class _NonFinite(Exception):
    pass


_key = shown_key


def _no_constant(name: str):
    """``parse_constant`` refusing ``NaN``, ``Infinity`` and ``-Infinity`` (Python's JSON reads
    them; strict JSON has none)."""
    raise _NonFinite(name)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_layout(doc, path: Path, key_repr) -> None:
    from studio.controllers.registry import TABLE_HOSTS

    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StudioError(f"not a wave-table file (expected format {FORMAT!r}); {REWRITE_HINT}",
                          where=f"{path}: format")
    known = {**REQUIRED_KEYS, **PROBLEM_KEYS, **OPTIONAL_KEYS}
    for key in doc:
        if key not in known:
            raise StudioError(f"unknown key; a wave-table file holds only {list(known)}",
                              where=f"{path}: {key_repr(key)}")
    for key, typ in REQUIRED_KEYS.items():
        if key not in doc:
            raise StudioError(f"missing key; {REWRITE_HINT}", where=f"{path}: {key}")
        value = doc[key]
        ok = (_is_number(value) if typ is float
              else isinstance(value, int) and not isinstance(value, bool) if typ is int
              else isinstance(value, typ))
        if not ok:
            raise StudioError(f"malformed (expected {_type_name(typ)}, got {_short(value)})",
                              where=f"{path}: {key}")
    for key, typ in {**PROBLEM_KEYS, **OPTIONAL_KEYS}.items():
        if key in doc and not isinstance(doc[key], typ):
            raise StudioError(f"malformed (expected {_type_name(typ)}, got {_short(doc[key])})",
                              where=f"{path}: {key}")
    if doc["source"] not in SOURCES:
        raise StudioError(f"unknown source {_short(doc['source'])}; use one of "
                          f"{', '.join(SOURCES)}", where=f"{path}: source")
    if doc["base"] not in TABLE_HOSTS:
        raise StudioError(f"unknown base controller {_short(doc['base'])}; use one of "
                          f"{', '.join(TABLE_HOSTS)}", where=f"{path}: base")
    period = _float(doc["period_s"])
    if not (math.isfinite(period) and period > 0):
        raise StudioError(f"must be a positive, finite period in s, got {_short(doc['period_s'])}",
                          where=f"{path}: period_s")


def _float(value) -> float:
    try:
        return float(value)
    except OverflowError:
        return math.inf


def _check_table(doc: dict, path: Path) -> np.ndarray:
    values = doc["table_V"]
    if not values:
        raise StudioError(f"the table is empty; a wave table holds at least one sample; "
                          f"{REWRITE_HINT}", where=f"{path}: table_V")
    for k, value in enumerate(values):
        if not _is_number(value):
            raise StudioError(f"table values must be numbers (V), got {_short(value)}",
                              where=f"{path}: table_V[{k}]")
        if not math.isfinite(_float(value)):
            raise StudioError(f"must be a finite voltage, got {_short(value)}; correct it or "
                              "write the table again", where=f"{path}: table_V[{k}]")
    if doc["n_points"] != len(values):
        raise StudioError(f"says {doc['n_points']} samples but table_V holds {len(values)}; "
                          "correct n_points or the table", where=f"{path}: n_points")
    return np.array([_float(v) for v in values], dtype=np.float64)


def _check_learning(doc: dict, path: Path) -> dict:
    """The optional ``start_V`` and ``dv_V`` as float64 arrays (both or neither, finite numbers,
    ``start_V`` of ``n_points`` samples, ``dv_V`` of 1 to ``n_points``)."""
    present = [k for k in LEARNING_KEYS if k in doc]
    if not present:
        return {}
    if len(present) == 1:
        other = next(k for k in LEARNING_KEYS if k not in doc)
        raise StudioError(f"holds {present[0]} but not {other}: {' and '.join(LEARNING_KEYS)} "
                          f"go together; {REWRITE_HINT}", where=f"{path}: {other}")
    out = {}
    for key, what in LEARNING_KEYS.items():
        values = doc[key]
        for k, value in enumerate(values):
            if not _is_number(value) or not math.isfinite(_float(value)):
                raise StudioError(f"{what} must hold finite voltages (V), got {_short(value)}",
                                  where=f"{path}: {key}[{k}]")
        out[key] = np.array([_float(v) for v in values], dtype=np.float64)
    n = doc["n_points"]
    if out["start_V"].size != n:
        raise StudioError(f"holds {out['start_V'].size} samples for a table of {n}; correct it "
                          f"or write the table again", where=f"{path}: start_V")
    if not 0 < out["dv_V"].size <= n:
        raise StudioError(f"holds {out['dv_V'].size} samples; the learned correction of a table "
                          f"of {n} holds 1 to {n}", where=f"{path}: dv_V")
    return out


def _check_period(doc: dict, problem, path: Path) -> None:
    period = _float(doc["period_s"])
    if not math.isclose(period, float(problem.Ts_s), rel_tol=PERIOD_REL_TOL, abs_tol=0.0):
        raise StudioError(f"the table is played at {period:g} s per sample but problem "
                          f"{problem.name!r} runs at Ts_s = {problem.Ts_s:g} s; make the table "
                          "for this problem's control period", where=f"{path}: period_s")


def _check_problem(doc: dict, problem, path: Path) -> None:
    """The file names ``problem`` and its hash (by name only for a problem read from no file)."""
    check_made_for(doc, problem, str(path), made="made for", missing_hint=REWRITE_HINT,
                   redo_name="make the table for this problem", redo_sha="make the table again",
                   any_hint=ANY_PROBLEM_HINT)


_short = short_repr


def _type_name(typ: type) -> str:
    return {str: "a string", float: "a number", int: "an integer", list: "a list",
            dict: "an object"}.get(typ, typ.__name__)
