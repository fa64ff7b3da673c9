"""Admissible values of controller parameters and structural options, declared beside each class.

A parameters file (``studio tune --out``) is checked against these before a controller is built
from it (:func:`studio.tune.params_file.load_params`), so a NaN gain, a negative time constant or
an unknown option is refused with a one-line message instead of simulating to nonsense.

- :class:`Domain`: a parameter's values (always finite; optionally above a lower bound).
  :meth:`studio.controllers.base.Controller.param_domains` gives one per parameter.
- :class:`Flag`, :class:`Choice`, :class:`Integer`: a structural option's values; a controller
  class lists the options a file may record in its ``option_domains``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def short_repr(value, width: int = 40) -> str:
    """``repr(value)`` cut to ``width`` characters (a hostile file's value may be huge)."""
    text = repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."


class DuplicateKey(Exception):
    """A JSON object repeats a key (raised by :func:`no_duplicate_keys`)."""


def no_duplicate_keys(pairs: list) -> dict:
    """``object_pairs_hook`` refusing an object that repeats a key (JSON keeps the last one):
    the parameters and wave-table files' readers."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise DuplicateKey(k)
        out[k] = v
    return out


def shown_key(name) -> str:
    """A key as shown in an error's ``where``: itself if plain, else its (short) repr."""
    plain = isinstance(name, str) and name.isprintable() and 0 < len(name) <= 64
    return name if plain else short_repr(name)


#: hex digits of a sha256 shown in a message
HASH_SHOWN = 16


def short_hash(value: str) -> str:
    """The first hex digits of a sha256 (a value that is no hex string: its short repr)."""
    if not value:
        return "none"
    if not all(c in "0123456789abcdef" for c in value):
        return short_repr(value)
    return value[:HASH_SHOWN] + ("..." if len(value) > HASH_SHOWN else "")


def check_made_for(doc: dict, problem, where: str, *, made: str, missing_hint: str,
                   redo_name: str, redo_sha: str, any_hint: str) -> None:
    """Refuse a file (parameters, wave table) made for another problem, in one line.

    Parameters
    ----------
    doc : dict
        The file's document, with ``problem`` and ``problem_sha256``.
    problem : studio.problem.Problem
        The problem it is used with (compared by name, and by hash when it was read from a file).
    where : str
        The file, for the message.
    made : str
        What the file's problem is to it ("tuned for", "made for").
    missing_hint, redo_name, redo_sha, any_hint : str
        What to do: when the file names no problem, another problem, a changed problem file;
        and how to use it anyway.

    Raises
    ------
    studio.errors.StudioError
    """
    from studio.errors import StudioError

    for key in ("problem", "problem_sha256"):
        if not doc.get(key):
            raise StudioError(f"the file does not say which problem it was {made}; "
                              f"{missing_hint}, or {any_hint}", where=f"{where}: {key}")
    name, sha = doc["problem"], doc["problem_sha256"]
    ours = f"problem {problem.name!r} (sha256 {short_hash(problem.sha256)}) of {problem.path}"
    if name != problem.name:
        raise StudioError(f"{made} problem {short_repr(name)} (sha256 {short_hash(sha)}), "
                          f"not for {ours}; {redo_name}, or {any_hint}", where=f"{where}: problem")
    if problem.sha256 and sha != problem.sha256:
        raise StudioError(f"{made} problem {name!r} with sha256 {short_hash(sha)}, not for "
                          f"{ours} (the problem file was changed since); {redo_sha}, or "
                          f"{any_hint}", where=f"{where}: problem_sha256")


@dataclass(frozen=True)
class Domain:
    """Finite numbers, above ``lower`` (strictly unless ``inclusive``).

    Parameters
    ----------
    lower : float
        Lower bound in the parameter's unit (``-inf``: any finite number).
    inclusive : bool
        Whether ``lower`` itself is admissible.
    reason : str
        Why the bound is there (appended to refusals).
    """

    lower: float = -math.inf
    inclusive: bool = False
    reason: str = ""

    def contains(self, value: float) -> bool:
        """Whether ``value`` is finite and within the bound."""
        if not math.isfinite(value):
            return False
        return value >= self.lower if self.inclusive else value > self.lower

    def describe(self) -> str:
        """The domain in words, e.g. ``"a finite number > 0"``."""
        if self.lower == -math.inf:
            return "a finite number"
        return f"a finite number {'>=' if self.inclusive else '>'} {self.lower:g}"

    @classmethod
    def from_bounds(cls, bounds: tuple[float, float] | None) -> "Domain":
        """The sign the tuner assumes from its search bounds ``(lower, upper)``.

        A positive lower bound means the tuner optimises the parameter's ``log10``
        (:class:`studio.tune.objective.Scaling`): the parameter is positive.  A lower bound of 0
        means non-negative.  The bounds themselves are a search range, not a validity range, so
        only their sign is kept.  No bounds (not tuned): any finite number.
        """
        if bounds is None:
            return FINITE
        lower = float(bounds[0])
        if lower > 0:
            return POSITIVE
        if lower == 0:
            return NONNEGATIVE
        return FINITE


#: any finite number
FINITE = Domain()
#: finite and > 0 (gains, time constants, masses, ...)
POSITIVE = Domain(0.0)
#: finite and >= 0
NONNEGATIVE = Domain(0.0, inclusive=True)


@dataclass(frozen=True)
class Flag:
    """A boolean option (JSON ``true``/``false``)."""

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (None: admissible)."""
        if isinstance(value, bool):
            return None
        return f"expected true or false, got {short_repr(value)}"


@dataclass(frozen=True)
class Choice:
    """One of a few strings.

    Parameters
    ----------
    choices : tuple of str
        The admissible values.
    casefold : bool
        Compare case-insensitively (the constructor lower-cases the value itself).
    """

    choices: tuple
    casefold: bool = False

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (None: admissible)."""
        if isinstance(value, str):
            v = value.lower() if self.casefold else value
            if v in self.choices:
                return None
        return f"expected one of {list(self.choices)}, got {short_repr(value)}"


@dataclass(frozen=True)
class Integer:
    """An integer (not a float, not a bool) in ``[lower, upper]``, or null if ``allow_none``."""

    lower: int
    upper: int
    allow_none: bool = False

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (None: admissible)."""
        if value is None and self.allow_none:
            return None
        if isinstance(value, int) and not isinstance(value, bool) \
                and self.lower <= value <= self.upper:
            return None
        null = " or null" if self.allow_none else ""
        return (f"expected an integer from {self.lower} to {self.upper}{null}, "
                f"got {short_repr(value)}")


class PlainOptions:
    """A JSON object of plain values (str, bool, int, float, null): the structural options of
    a controller nested in another (the base of a repetitive controller), each checked against
    that controller's own ``option_domains`` when it is built."""

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (None: admissible)."""
        if not isinstance(value, dict):
            return f"expected a JSON object of options, got {short_repr(value)}"
        for k, v in value.items():
            if not (v is None or isinstance(v, (str, bool, int, float))):
                return f"option {short_repr(k)}: expected a plain value, got {short_repr(v)}"
        return None


def option_problem(domain, value) -> str | None:
    """What is wrong with the option value ``value`` for ``domain`` (None: admissible).

    ``domain`` is a :class:`Flag`, :class:`Choice` or :class:`Integer` (their own
    ``problem``), or a :class:`Domain` for a numeric option (a period in s, say): a JSON number,
    not a bool, inside it.
    """
    if not isinstance(domain, Domain):
        return domain.problem(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"expected a number, got {short_repr(value)}"
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    if not domain.contains(v):
        return f"must be {domain.describe()}, got {short_repr(value)}"
    return None
