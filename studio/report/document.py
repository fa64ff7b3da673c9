"""A small document model shared by the Markdown and HTML renderers.

The report is built once as a list of blocks (:class:`Heading`, :class:`Paragraph`,
:class:`Table`, :class:`Figure`, :class:`Code`, :class:`Bullets`); :mod:`studio.report.markdown`
and :mod:`studio.report.html` render the same blocks, so ``REPORT.md`` and ``report.html`` cannot
drift apart.  Inline text may contain ``code`` spans in backquotes; nothing else is markup.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Heading:
    """Section heading; ``level`` 1 is the title."""

    level: int
    text: str


@dataclass(frozen=True)
class Paragraph:
    """A paragraph of inline text."""

    text: str


@dataclass(frozen=True)
class Bullets:
    """An unordered list of inline texts."""

    items: tuple


@dataclass(frozen=True)
class Table:
    """A table of already formatted cells; ``align`` per column: ``"l"`` or ``"r"``."""

    columns: tuple
    rows: tuple
    caption: str = ""
    align: tuple = ()


@dataclass(frozen=True)
class Figure:
    """A PNG figure: ``name`` is its file name under ``figures/`` (without extension)."""

    name: str
    png: bytes = field(repr=False)
    caption: str = ""


@dataclass(frozen=True)
class Code:
    """Preformatted text (commands, C snippets)."""

    text: str
    language: str = ""


@dataclass
class Document:
    """Ordered blocks of a report and its title."""

    title: str
    blocks: list = field(default_factory=list)

    def add(self, *blocks) -> "Document":
        self.blocks.extend(blocks)
        return self

    @property
    def figures(self) -> list[Figure]:
        return [b for b in self.blocks if isinstance(b, Figure)]


def fmt(value, digits: int = 4, unit: str = "") -> str:
    """A number for a table cell: ``digits`` significant digits, ``-`` for None or NaN."""
    import math

    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value}{(' ' + unit) if unit else ''}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isnan(v):
        return "-"
    s = f"{v:.{digits}g}"
    return f"{s} {unit}" if unit else s
