"""Render a :class:`studio.report.document.Document` as Markdown (``REPORT.md``).

Figures are referenced as ``figures/<name>.png``: the report directory holds the PNG files next
to ``REPORT.md``, so the Markdown reads on any forge or viewer.
"""

from __future__ import annotations

from studio.report.document import Bullets, Code, Document, Figure, Heading, Paragraph, Table


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render_markdown(doc: Document, figure_dir: str = "figures") -> str:
    """The document as Markdown text.

    Parameters
    ----------
    doc : Document
        The report.
    figure_dir : str
        Directory of the PNG files, relative to the Markdown file.

    Returns
    -------
    str
        Markdown (CommonMark with pipe tables), ending with a newline.
    """
    out = [f"# {doc.title}", ""]
    for b in doc.blocks:
        if isinstance(b, Heading):
            out += ["#" * max(1, min(6, b.level)) + " " + b.text, ""]
        elif isinstance(b, Paragraph):
            out += [b.text, ""]
        elif isinstance(b, Bullets):
            out += [f"- {item}" for item in b.items] + [""]
        elif isinstance(b, Table):
            if b.caption:
                out += [f"*{b.caption}*", ""]
            align = list(b.align) + ["l"] * (len(b.columns) - len(b.align))
            out.append("| " + " | ".join(_cell(c) for c in b.columns) + " |")
            out.append("|" + "|".join("---:" if a == "r" else ":---" for a in align) + "|")
            for row in b.rows:
                out.append("| " + " | ".join(_cell(c) for c in row) + " |")
            out.append("")
        elif isinstance(b, Figure):
            out += [f"![{b.caption or b.name}]({figure_dir}/{b.name}.png)", ""]
            if b.caption:
                out += [f"*{b.caption}*", ""]
        elif isinstance(b, Code):
            out += [f"```{b.language}", b.text.rstrip("\n"), "```", ""]
    return "\n".join(out).rstrip("\n") + "\n"
