"""One progress bar for the studio's long steps (rich, on stderr), quiet where nobody watches.

A bar is shown only when it was asked for, stderr is a terminal and ``$CI`` is not set: a
``--json`` run, a pipe, a log file or a CI job get no control sequences.  It shows what runs,
how far it is (``n/total`` when the total is known), the time elapsed and an estimate of the
time left, and is removed when the step ends (the command prints its own summary).  Inside
``studio run`` the flow's display (:mod:`studio.flow.display`) owns the terminal and the
stages pass ``enabled=False``.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

__all__ = ["bar", "wanted"]


def wanted(requested: bool = True, stream=None) -> bool:
    """True if a bar asked for (``requested``) should be drawn on ``stream`` (stderr)."""
    stream = sys.stderr if stream is None else stream
    if not requested or os.environ.get("CI"):
        return False
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or replaced stream
        return False


class _Bar:
    """The handle a step updates: :meth:`advance` and :meth:`note`."""

    def __init__(self, progress=None, task=None):
        self._progress = progress
        self._task = task

    def advance(self, steps: float = 1.0, note: str | None = None) -> None:
        """Count ``steps`` more done (and show ``note`` beside the label)."""
        if self._progress is not None:
            extra = {"description": note} if note else {}
            self._progress.update(self._task, advance=steps, **extra)

    def note(self, text: str) -> None:
        """Show ``text`` as the bar's label."""
        if self._progress is not None:
            self._progress.update(self._task, description=text)


@contextmanager
def bar(label: str, total: float | None = None, enabled: bool = True):
    """A progress bar for a step of ``total`` units (None: unknown, a spinner and a count).

    Parameters
    ----------
    label : str
        What runs ("PSO", "tuning imc", ...).
    total : float, optional
        Units of work (iterations, trials, evaluations) when known.
    enabled : bool
        Asked for by the caller (False under ``--json`` or inside ``studio run``); drawn only
        if :func:`wanted` agrees.

    Yields
    ------
    object
        With ``advance(steps=1, note=None)`` and ``note(text)``; a no-op when not drawn.
    """
    if not wanted(enabled):
        yield _Bar()
        return
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn,
                               TextColumn, TimeElapsedColumn, TimeRemainingColumn)

    columns = [SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
               MofNCompleteColumn(), TimeElapsedColumn()]
    if total is not None:
        columns.append(TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as progress:
        yield _Bar(progress, progress.add_task(label, total=total))
