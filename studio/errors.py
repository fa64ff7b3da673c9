"""User-facing errors: one line, naming where the problem is and how to fix it.

The CLI catches :class:`StudioError` and prints ``str(err)`` (no traceback) with exit code 2.
"""

from __future__ import annotations

import re

#: ``np.float64(0.1995)`` -> ``0.1995``: a message shows values, not numpy's type wrappers
_NUMPY_REPR = re.compile(r"\bnp\.(?:float|int|uint|bool|complex|str)_?\d*\((.*?)\)")


class StudioError(Exception):
    """A user mistake or an infeasible request, reported as a single line.

    Parameters
    ----------
    message : str
        What is wrong and how to fix it.
    where : str, optional
        The file (and key, row or field) the problem is in, e.g. ``"problems/x.toml: plant.mass_kg"``.
    """

    exit_code = 2

    def __init__(self, message: str, where: str | None = None):
        message = _NUMPY_REPR.sub(r"\1", str(message))
        self.message = message
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)


class ProblemError(StudioError):
    """Malformed or non-physical problem file."""


class DataError(StudioError):
    """Malformed measured record (CSV)."""


class DesignError(StudioError):
    """Infeasible, unstable or refused controller design."""


class SolverError(StudioError):
    """An optimiser or integrator failed."""
