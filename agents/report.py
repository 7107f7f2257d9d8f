"""Plain-text tables for the scripts' results."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

__all__ = ["format_markdown", "format_table", "write_block"]


def _cell(value, spec) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "-"
    return format(value, spec)


def format_table(rows: Sequence[dict], columns: Sequence[tuple[str, str, str]]) -> str:
    """Rows of dicts as an aligned table.

    Parameters
    ----------
    rows : sequence of dict
    columns : sequence of (key, header, format spec)
        For example ``("peak_x3", "peak x3 [m]", ".4f")``. NaN prints as ``-``.
    """
    table = [[header for _, header, _ in columns]]
    table += [[_cell(row[key], spec) for key, _, spec in columns] for row in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(columns))]
    lines = ["  ".join(text.rjust(width) for text, width in zip(line, widths)) for line in table]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def format_markdown(rows: Sequence[dict], columns: Sequence[tuple[str, str, str]]) -> str:
    """The same rows and columns as :func:`format_table`, as a GitHub-flavoured markdown table."""
    lines = ["| " + " | ".join(header for _, header, _ in columns) + " |",
             "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row[key], spec) for key, _, spec in columns) + " |" for row in rows]
    return "\n".join(lines)


def write_block(page: Path, name: str, lines: Sequence[str]) -> None:
    """Put ``lines`` between ``<!-- name:begin -->`` and ``<!-- name:end -->`` in the markdown ``page``, replacing
    what was there (the markers are appended to a page that lacks them; a missing page is created)."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    page = Path(page)
    text = page.read_text() if page.exists() else ""
    if begin not in text:
        text += f"\n{begin}\n{end}\n"
    head, _, rest = text.partition(begin)
    _, _, tail = rest.partition(end)
    page.write_text(head + "\n".join([begin, *lines, end]) + tail)
