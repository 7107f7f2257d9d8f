"""Tables for the scripts' results: plain text for the terminal, markdown for the docs, and the generated blocks
of the docs pages (written between ``<!-- name:begin -->`` and ``<!-- name:end -->``, read back by
``scripts/write_docs.py`` and the tests)."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shlex
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import sympy

from wrappers.filter_options import BarrierOptions, CertificateOptions, FilterOptions
from wrappers.symbolic_barrier import SymbolicBarrier

__all__ = ["ENVIRONMENTS_OWN", "command_line", "describe_filter", "format_duration", "format_markdown",
           "format_table", "parse_tables", "read_blocks", "write_block", "write_tables", "written_by"]

ENVIRONMENTS_OWN = "environment's own"  # describe_filter's name for a barrier of None: the plant's own

BLOCK = re.compile(r"<!-- (?P<name>[^\n]+?):begin -->\n(?P<body>.*?)\n?<!-- (?P=name):end -->", re.DOTALL)


def _cell(value, spec) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "-"
    return format(value, spec)


def describe_filter(options: FilterOptions, plant=None) -> dict:
    """A :class:`wrappers.FilterOptions` as JSON-able data for a report, field for field (every field, so that a
    report cannot leave out an option the filter had): each :class:`wrappers.BarrierOptions` and the
    :class:`wrappers.CertificateOptions` (None: the paper's bare ECBF) as a dict of its fields, a barrier as the
    text of its sympy expression B(x) (:data:`ENVIRONMENTS_OWN` for None), sequences as lists, numbers and strings
    as they are (``backup: "auto"`` is the environment's own) and other objects (a backup or sampled model given
    as one) by their type's name.

    Parameters
    ----------
    options : wrappers.FilterOptions
    plant : safe_envs.plant.ControlAffinePlant, optional
        The model a barrier given as a callable is a function of (its ``state_vector`` is what the filters call it
        with); not needed for the environment's own barriers or :class:`wrappers.symbolic_barrier.SymbolicBarrier`.

    Raises
    ------
    ValueError
        If a barrier is a callable other than a SymbolicBarrier and no ``plant`` is given.
    """
    if not isinstance(options, FilterOptions):
        raise TypeError(f"options must be a wrappers.FilterOptions; got {type(options).__name__}")

    def barrier_text(barrier) -> str:
        if barrier is None:
            return ENVIRONMENTS_OWN
        if isinstance(barrier, SymbolicBarrier):
            return str(barrier.expression)
        if plant is None:
            raise ValueError("a barrier given as a callable is written out as its expression in the plant's state: "
                             "describe_filter needs plant=")
        return str(sympy.sympify(barrier(plant.state_vector)))

    def data(value, name: str = ""):
        if isinstance(value, (FilterOptions, BarrierOptions, CertificateOptions)):
            return {field.name: data(getattr(value, field.name), field.name) for field in dataclasses.fields(value)}
        if name == "barrier":
            return barrier_text(value)
        if isinstance(value, np.generic):
            return value.item()
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        if isinstance(value, (list, tuple, np.ndarray)):
            return [data(entry) for entry in value]
        return type(value).__name__

    return data(options)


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
    def line(cells) -> str:
        return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"  # a bare | would split a cell

    lines = [line(header for _, header, _ in columns), "|" + "---|" * len(columns)]
    lines += [line(_cell(row[key], spec) for key, _, spec in columns) for row in rows]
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


def command_line(program: str, argv: Sequence[str]) -> str:
    """The command that was run, as a shell would take it: ``program`` and the quoted arguments."""
    return " ".join([program, *map(shlex.quote, map(str, argv))])


def format_duration(seconds: float) -> str:
    """A duration for a reader: ``"12 s"``, ``"3 min 5 s"``, ``"2 h 4 min"``."""
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {seconds} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min"


def written_by(command: str, wall_s: float) -> str:
    """The line that opens a generated block: ``Written by `COMMAND` (DURATION on N cores).``"""
    return f"Written by `{command}` ({format_duration(wall_s)} on {os.cpu_count()} cores)."


def write_tables(page: Path, name: str, command: str, wall_s: float, tables: Sequence[tuple[str, str]],
                 notes: Sequence[str] = ()) -> None:
    """Write markdown ``tables`` (pairs of title, table; an empty title for none) into the block ``name`` of
    ``page``, under the line naming the ``command`` that wrote them and its wall time ``wall_s`` [s].

    The line reads ``Written by `COMMAND` (DURATION on N cores).``; ``scripts/write_docs.py`` reads the durations
    back from it. ``notes`` are lines put after the tables.
    """
    lines = [written_by(command, wall_s), ""]
    for title, table in tables:
        lines += ([f"{title}:", ""] if title else []) + [table, ""]
    for note in notes:
        lines += textwrap.wrap(note, 120, break_on_hyphens=False) or [""]
    while lines and not lines[-1]:
        lines.pop()
    write_block(page, name, lines)


def read_blocks(text: str) -> dict[str, str]:
    """The generated blocks of a markdown page's ``text``: name -> the text between its markers."""
    return {match["name"]: match["body"] for match in BLOCK.finditer(text)}


def _split_markdown_row(line: str) -> list[str]:
    return [cell.strip().replace("\\|", "|") for cell in re.split(r"(?<!\\)\|", line.strip().strip("|"))]


def _split_text_row(line: str) -> list[str]:
    return re.split(r"\s{2,}", line.strip())


def parse_tables(text: str) -> list[list[dict[str, str]]]:
    """Every table in ``text`` as a list of rows (header -> cell text): markdown tables (lines starting with
    ``|``) and the plain-text tables of :func:`format_table` (a header, a line of dashes, then the rows, columns
    two spaces or more apart)."""
    lines, tables, index = text.splitlines(), [], 0
    while index < len(lines):
        line = lines[index]
        if line.startswith("|") and index + 1 < len(lines) and set(lines[index + 1]) <= set("|-: "):
            header = _split_markdown_row(line)
            index += 2
            rows = []
            while index < len(lines) and lines[index].startswith("|"):
                rows.append(dict(zip(header, _split_markdown_row(lines[index]))))
                index += 1
            tables.append(rows)
        elif index + 1 < len(lines) and re.fullmatch(r"-{10,}", lines[index + 1]) and line.strip():
            header = _split_text_row(line)
            index += 2
            rows = []
            while index < len(lines) and lines[index].strip() and not lines[index].startswith("```"):
                rows.append(dict(zip(header, _split_text_row(lines[index]))))
                index += 1
            tables.append(rows)
        else:
            index += 1
    return tables
