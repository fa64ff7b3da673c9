"""Running stages through the cache: timing, progress, signals, and what to say on a stop."""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from studio.flow.display import Display
# the command line's policy, re-exported for the flow (see studio.interrupts)
from studio.interrupts import Interrupted, raise_if_stop_pending, signals_as_exceptions
from studio.outputs import json_safe

__all__ = ["Interrupted", "StageContext", "Runner", "signals_as_exceptions", "say_unfinished"]


@dataclass
class StageContext:
    """What a stage function gets: a directory for its files and a progress callback."""

    files_dir: Path | None
    progress: object

    def report(self, completed, total=None, note=""):
        self.progress(completed, total, note)


class Runner:
    """Runs stages through the cache, timing them and remembering which ones finished."""

    def __init__(self, cache, display: Display, staging: Path):
        self.cache = cache
        self.display = display
        self.staging = staging
        self.records: list[dict] = []
        self.current: str | None = None

    def run(self, name: str, inputs, fn, *, files_to: str | None = None,
            total: int | None = None):
        """Result of stage ``name`` (a JSON tree) and its key; its files land in
        ``staging/files_to``."""
        from studio.flow.cache import stage_key

        key = stage_key(name, inputs)
        self.current = name
        self.display.start(name, total)
        t0 = time.perf_counter()
        hit = self.cache.get(name, key) if self.cache is not None else None
        if hit is not None and files_to is not None and hit[1] is None:
            hit = None  # an entry whose files were lost is no entry
        tmp = None
        try:
            if hit is not None:
                result, files = hit
                cached = True
            else:
                cached = False
                if files_to is not None:
                    tmp = Path(tempfile.mkdtemp(prefix="studio-stage-"))
                    # mkdtemp's 0700 would be copied into the report: make it an ordinary dir
                    mask = os.umask(0)
                    os.umask(mask)
                    os.chmod(tmp, 0o777 & ~mask)
                files = tmp
                result = json_safe(fn(StageContext(tmp, self.display.update)), nonfinite="keep")
                raise_if_stop_pending()  # a stop a library swallowed: not a result to cache
                # The same JSON round trip as a cache hit: a fresh run and a cached one hand
                # identical values to the later stages.
                result = json.loads(json.dumps(result))
                if self.cache is not None:
                    self.cache.put(name, key, result, tmp)
            if files_to is not None and files is not None:
                dest = self.staging / files_to
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copytree(files, dest, dirs_exist_ok=True)
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
        wall = time.perf_counter() - t0
        self.records.append({"name": name, "key": key, "cached": cached, "wall_s": wall})
        self.display.finish(name, cached, wall)
        self.current = None
        return result, key


    def run_design(self, name: str, inputs, fn, **kwargs):
        """:meth:`run` for a stage that designs one controller: a design or solver refusal
        (:class:`~studio.errors.DesignError`, :class:`~studio.errors.SolverError`) does not end
        the flow.  Returns ``(result, key, None)``, or ``(None, key, refusal)`` with the refusal
        ``{"stage", "reason"}`` recorded among the stages (``refused``)."""
        from studio.errors import DesignError, SolverError
        from studio.flow.cache import stage_key

        t0 = time.perf_counter()
        try:
            result, key = self.run(name, inputs, fn, **kwargs)
        except (DesignError, SolverError) as exc:
            wall = time.perf_counter() - t0
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            key = stage_key(name, inputs)
            self.records.append({"name": name, "key": key, "cached": False, "wall_s": wall,
                                 "refused": reason})
            self.display.finish(name, False, wall)
            self.current = None
            return None, key, {"stage": name, "reason": reason}
        return result, key, None


def isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def say_unfinished(exc, plan, runner, target):
    done = [r["name"] for r in runner.records] if runner is not None else []
    current = runner.current if runner is not None else None
    pending = [s for s in plan if s not in done and s != current]
    if isinstance(exc, KeyboardInterrupt):
        why = str(exc) if isinstance(exc, Interrupted) else "interrupted"
    else:
        why = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
    parts = [f"studio run: stopped ({why})"]
    if current:
        parts.append(f"during stage {current}")
    msg = " ".join(parts) + "; not finished: " + (", ".join(
        ([current] if current else []) + pending) or "nothing")
    done_cached = "; finished stages are cached" if done else ""
    print(f"{msg}{done_cached}; the previous report in {target} (if any) is unchanged",
          file=sys.stderr, flush=True)
