"""Tuned-parameter files: what ``studio tune --out`` writes and ``simulate``/``compare``/``codegen``
read.  JSON: ``{"format", "controller", "options", "params", "problem", "problem_sha256",
"result"}``.

Every reader goes through :func:`load_params`, which refuses (one-line
:class:`~studio.errors.StudioError` naming the file and the key) anything but such a file for the
loaded problem:

- the file: UTF-8 JSON, an object of the format :data:`FORMAT`, no duplicate and no unknown keys;
- ``controller``: a registered name (:mod:`studio.controllers.registry`), the one asked for;
- ``options``: only the structural options the controller class records
  (``option_domains``), each of the right type and value; a repetitive controller (``rc``)
  records its period ``period_s`` (s, which must be the problem's reference period: a file for
  an aperiodic reference is refused), ``lead_samples``, ``q_sections`` and its base controller
  by name (``base``, with ``base_options``; :mod:`studio.controllers.rc_options`), so every
  reader rebuilds exactly the tuned controller;
- ``params``: exactly the controller's parameter names for the problem and options (a missing
  one is not silently replaced by its default), every value a finite number (not a bool or a
  string) inside its domain (:meth:`studio.controllers.base.Controller.param_problems`);
- ``problem`` and ``problem_sha256``: the loaded problem's name and file hash.  A file tuned for
  another problem (or for an edited problem file) is refused unless ``any_problem`` is given
  (the command-line flag ``--any-problem``; ``--force``, the user's override of every refusal
  that protects a result, implies it in ``simulate`` and ``codegen``);
- ``result.feedforward``: absent (or ``"inverse"``) for parameters tuned with the controller's
  inverse-model feedforward; ``"optimal"`` for feedback parameters tuned with the nominal
  optimal-feedforward table as the set-point path (``studio tune X --feedforward optimal``).
  Such a file is read only by a caller that plays that table (``studio simulate --params F
  --feedforward optimal``); every other reader (``simulate`` without it, ``compare``,
  ``codegen``) refuses it, since the parameters were not tuned for the inverse model.  Its
  ``ff_*`` parameters are the defaults (the table replaces that model).
"""

from __future__ import annotations

import json
from pathlib import Path

from studio.controllers.domains import (DuplicateKey, check_made_for, no_duplicate_keys,
                                       option_problem, short_repr, shown_key)
from studio.errors import StudioError

FORMAT = "piezo-studio/controller-params/1"
#: keys every file holds, with their JSON types
REQUIRED_KEYS = {"format": str, "controller": str, "options": dict, "params": dict}
#: keys naming the problem the file was tuned for (required unless ``any_problem``)
PROBLEM_KEYS = {"problem": str, "problem_sha256": str}
#: informational keys (the tuning summary)
OPTIONAL_KEYS = {"result": dict}
#: how to use a file for another problem, quoted in the refusals
ANY_PROBLEM_HINT = "pass --any-problem (or --force) to use it anyway"
#: the set-point paths a file can be tuned with (``result.feedforward``)
FEEDFORWARDS = ("inverse", "optimal")
#: how to get a valid file, quoted in the refusals
RETUNE_HINT = "write one with 'studio tune ... --out FILE'"


def params_document(result, problem) -> dict:
    """The parameters file of a tuning ``result`` for ``problem`` (see the module docstring)."""
    return {"format": FORMAT, "controller": result.controller, "options": result.options,
            "params": result.params, "problem": problem.name, "problem_sha256": problem.sha256,
            "result": result.summary()}


def load_params(path: str | Path, controller: str | None = None, problem=None,
                any_problem: bool = False, feedforward: str = "inverse") -> dict:
    """Read and validate a parameters file (see the module docstring for the rules).

    Parameters
    ----------
    path : str or Path
        The file.
    controller : str, optional
        The controller it must be for.
    problem : studio.problem.Problem, optional
        The problem it will be used with.  Without it only what needs no problem is checked (the
        file's layout, controller, options, and that every parameter value is a finite number);
        with it also the parameter names and domains, and the problem's name and hash.
    any_problem : bool
        Accept a file tuned for another problem (the names and domains are still checked).
        A problem read from no file (empty ``sha256``) is matched by name only.
    feedforward : {"inverse", "optimal"}
        The set-point path the caller plays: a file tuned on the optimal table
        (``result.feedforward = "optimal"``) is refused unless it is ``"optimal"``.

    Returns
    -------
    dict
        The document as read: ``{"controller", "options", "params", ...}``.

    Raises
    ------
    StudioError
        Anything wrong, as one line ``"<path>: <key>: what is wrong; how to fix it"``.
    """
    path = Path(path)
    doc = _read_json(path)
    _check_layout(doc, path)
    cls = _check_controller(doc["controller"], controller, path)
    _check_options(doc["options"], cls, path, doc["controller"])
    values = _numbers(doc["params"], path)
    _check_feedforward(doc, feedforward, path)
    if problem is not None:
        if not any_problem:
            _check_problem(doc, problem, path)
        _check_params(doc, values, problem, path)
    return doc


# -- the file ---------------------------------------------------------------------------------
def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise StudioError(f"no such parameters file; {RETUNE_HINT}", where=str(path))
    try:
        return path.read_bytes()
    except OSError as exc:
        raise StudioError(f"cannot read the parameters file ({exc.strerror})", where=str(path)) \
            from None


def _read_json(path: Path):
    """The parsed JSON of ``path`` (UTF-8, no duplicate keys)."""
    raw = _read_bytes(path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise StudioError(f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                          f"a parameters file is UTF-8 JSON: {RETUNE_HINT}", where=str(path)) \
            from None
    try:
        return json.loads(text, object_pairs_hook=no_duplicate_keys)
    except json.JSONDecodeError as exc:
        raise StudioError(f"not valid JSON ({exc.msg} at line {exc.lineno})", where=str(path)) \
            from None
    except RecursionError:
        raise StudioError("not valid JSON (nested too deeply)", where=str(path)) from None
    except DuplicateKey as exc:
        raise StudioError(f"not valid: the key {short_repr(exc.args[0])} appears twice in an "
                          "object; keep one", where=str(path)) from None


_key = shown_key


def _check_layout(doc, path: Path) -> None:
    """A JSON object of :data:`FORMAT` with the known keys, each of its JSON type."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StudioError(f"not a controller parameters file (expected format {FORMAT!r})",
                          where=f"{path}: format")
    known = {**REQUIRED_KEYS, **PROBLEM_KEYS, **OPTIONAL_KEYS}
    for key in doc:
        if key not in known:
            raise StudioError(f"unknown key; a parameters file holds only {list(known)}",
                              where=f"{path}: {_key(key)}")
    for key, typ in REQUIRED_KEYS.items():
        if not isinstance(doc.get(key), typ):
            raise StudioError(f"missing or malformed key (expected {_json_type(typ)})",
                              where=f"{path}: {key}")
    for key, typ in {**PROBLEM_KEYS, **OPTIONAL_KEYS}.items():
        if key in doc and not isinstance(doc[key], typ):
            raise StudioError(f"malformed key (expected {_json_type(typ)}, got "
                              f"{short_repr(doc[key])})", where=f"{path}: {key}")


def _json_type(typ: type) -> str:
    return {str: "str", dict: "dict (a JSON object)"}.get(typ, typ.__name__)


# -- controller and options -------------------------------------------------------------------
def _check_controller(name: str, expected: str | None, path: Path) -> type:
    """The registered class of ``name``, which must be ``expected`` (if given)."""
    from studio.controllers.registry import CONTROLLERS, controller_class

    if name not in CONTROLLERS:
        raise StudioError(f"unknown controller {short_repr(name)}; choose one of: "
                          f"{', '.join(CONTROLLERS)}", where=f"{path}: controller")
    if expected is not None and name != expected:
        raise StudioError(f"parameters are for controller {name!r}, not {expected!r}",
                          where=f"{path}: controller")
    try:
        return controller_class(name)
    except StudioError as exc:
        raise StudioError(exc.message, where=f"{path}: controller") from None


def _check_options(options: dict, cls: type, path: Path, name: str) -> None:
    """Only the options controller ``name`` (of class ``cls``) records, each admissible
    (:func:`studio.controllers.registry.option_domains`: the class's ``option_domains``; for
    ``rc`` also its base by name)."""
    from studio.controllers.registry import option_domains

    domains = option_domains(name)
    for key, value in options.items():
        if key not in domains:
            known = f"known: {list(domains)}" if domains else "it takes none"
            raise StudioError(f"unknown option for controller {cls.name!r} ({known})",
                              where=f"{path}: options.{_key(key)}")
        problem = option_problem(domains[key], value)
        if problem is not None:
            raise StudioError(problem, where=f"{path}: options.{key}")


def _check_feedforward(doc: dict, feedforward: str, path: Path) -> None:
    """A file tuned on the optimal table only for a caller that plays it."""
    tuned = doc.get("result", {}).get("feedforward", "inverse")
    if tuned not in FEEDFORWARDS:
        raise StudioError(f"unknown set-point path {short_repr(tuned)}; a file is tuned with one "
                          f"of {list(FEEDFORWARDS)}", where=f"{path}: result.feedforward")
    if tuned == "optimal" and feedforward != "optimal":
        raise StudioError("tuned with the optimal feedforward table as its set-point path, not "
                          "with the inverse model; use it with --feedforward optimal (studio "
                          "simulate), or re-tune without --feedforward optimal",
                          where=f"{path}: result.feedforward")


# -- parameters -------------------------------------------------------------------------------
def _finite_float(value) -> float:
    """``float(value)``, with an integer too large for a float as infinity."""
    try:
        return float(value)
    except OverflowError:
        return float("inf")


def _numbers(params: dict, path: Path) -> dict:
    """The parameter values as floats; each must be a finite JSON number (not a bool)."""
    out = {}
    for key, value in params.items():
        where = f"{path}: params.{_key(key)}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StudioError(f"parameter values must be numbers, got {short_repr(value)}",
                              where=where)
        v = _finite_float(value)
        if v != v or v in (float("inf"), float("-inf")):
            raise StudioError(f"must be a finite number, got {short_repr(value)}; correct it or "
                              "re-tune", where=where)
        out[key] = v
    return out


def _check_params(doc: dict, values: dict, problem, path: Path) -> None:
    """Exactly the controller's parameter names for ``problem``, each value in its domain."""
    from studio.controllers.registry import build_controller

    name, options = doc["controller"], doc["options"]
    try:
        template = build_controller(problem, name, None, **options)
    except StudioError as exc:
        raise StudioError(exc.message, where=f"{path}: options") from None
    names = template.param_names
    for key in values:
        if key not in names:
            raise StudioError(f"unknown parameter for controller {name!r} with options "
                              f"{options}; known: {names}", where=f"{path}: params.{_key(key)}")
    for key in names:
        if key not in values:
            raise StudioError(f"missing parameter: the file must hold all {len(names)} "
                              f"parameters of {name!r} ({', '.join(names)}); {RETUNE_HINT}",
                              where=f"{path}: params.{key}")
    for key, msg in template.param_problems(values):
        raise StudioError(f"{msg}; correct it or re-tune", where=f"{path}: params.{key}")


# -- the problem ------------------------------------------------------------------------------
def _check_problem(doc: dict, problem, path: Path) -> None:
    """The file names ``problem`` and its hash (by name only for a problem read from no file)."""
    check_made_for(doc, problem, str(path), made="tuned for", missing_hint=RETUNE_HINT,
                   redo_name="tune it for this problem", redo_sha="re-tune it",
                   any_hint=ANY_PROBLEM_HINT)
