"""Tuned-parameter files: what ``studio tune --out`` writes and ``simulate``/``compare``/``codegen``
read.  JSON: ``{"controller", "options", "params", "problem", "problem_sha256", "result"}``."""

from __future__ import annotations

import json
from pathlib import Path

from studio.errors import StudioError

FORMAT = "piezo-studio/controller-params/1"


def params_document(result, problem) -> dict:
    return {"format": FORMAT, "controller": result.controller, "options": result.options,
            "params": result.params, "problem": problem.name, "problem_sha256": problem.sha256,
            "result": result.summary()}


def load_params(path: str | Path, controller: str | None = None) -> dict:
    """Read a parameters file; checks its format and, if given, the controller name.

    Returns ``{"controller", "options", "params", ...}``.
    """
    path = Path(path)
    if not path.is_file():
        raise StudioError("no such parameters file; write one with 'studio tune ... --out FILE'",
                          where=str(path))
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StudioError(f"not valid JSON ({exc.msg} at line {exc.lineno})", where=str(path)) \
            from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StudioError(f"not a controller parameters file (expected format {FORMAT!r})",
                          where=f"{path}: format")
    for key, typ in (("controller", str), ("options", dict), ("params", dict)):
        if not isinstance(doc.get(key), typ):
            raise StudioError(f"missing or malformed key (expected {typ.__name__})",
                              where=f"{path}: {key}")
    for k, v in doc["params"].items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise StudioError("parameter values must be numbers", where=f"{path}: params.{k}")
    if controller is not None and doc["controller"] != controller:
        raise StudioError(f"parameters are for controller {doc['controller']!r}, not {controller!r}",
                          where=f"{path}: controller")
    return doc
