"""Tables for the scripts' results: plain text for the terminal, and the generated blocks of the docs pages.

A generated block is data first. A writer run with ``--write-docs PAGE`` hands its block to :func:`write_block`,
which saves it as a JSON document, ``data/<block>.json`` in PAGE's folder (``docs/data/`` for the docs), and fills
the block between ``<!-- name:begin -->`` and ``<!-- name:end -->`` of PAGE from that document alone
(:func:`render_block`). ``scripts/write_docs.py --render`` renders every block of every page the same way, and the
tables derived from the writers' data (the README's headline among them). Nothing reads a table back from a page.

A block document (``SCHEMA``)::

    {"schema": 1, "block": NAME, "page": "results.md",      # the page's file name, in the folder above data/
     "command": "python ...", "wall_s": 27.0, "cores": 2,    # null for a block that names no command
     "parts": [PART, ...]}                                   # rendered in order, a blank line between them

    {"kind": "table", "title": "", "details": null, "style": "markdown",      # or "text": an aligned code block
     "columns": [{"key": "peak_x3", "header": "peak x3", "unit": "m", "format": ".4f"}, ...],
     "rows": [["CLF-QP", 3.15, 3.2706, ...], ...]}                            # raw values, in the columns' order
    {"kind": "text", "lines": ["..."], "wrap": 120}                           # each line wrapped (0: as it is)

A column's ``format`` renders its values (:func:`format_cell`): a format spec (``".4f"``, ``"d"``, ``"s"``), a
template for a list or a dict value (``"{median:.2f} / {p99:.2f}"``, ``"[{0:.2f}, {1:.2f}]"``), ``{"join": SEP,
"format": F}`` for a list of any length, or ``{"parts": [[KEY, TEMPLATE], ...]}`` for a dict whose null entries are
left out. null (a NaN or an infinity, which JSON cannot hold) prints as ``-``; a string prints as it is.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["BLOCK", "DATA", "SCHEMA", "block_path", "column", "command_line", "format_cell", "format_duration",
           "format_markdown", "format_table", "load_blocks", "read_blocks", "records", "render_block",
           "render_pages", "report_rows", "table", "tables_of", "text", "write_block", "written_by"]

SCHEMA = 1
DATA = "data"  # the folder, beside the pages, of their blocks' documents
WRAP = 120  # characters per line of a note
BLOCK = re.compile(r"<!-- (?P<name>[^\n]+?):begin -->\n(?P<body>.*?)\n?<!-- (?P=name):end -->", re.DOTALL)
UNIT = re.compile(r"(?P<header>.*\S) \[(?P<unit>[^\[\]]+)\]")  # "peak x3 [m]": the header and its unit


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and not math.isfinite(value))


def format_cell(value, fmt) -> str:
    """One table cell: ``value`` rendered by the column format ``fmt`` (see the module's docstring)."""
    if isinstance(value, str):
        return value  # a label, or a note such as "not measured" in a column of numbers
    if isinstance(fmt, dict) and "join" in fmt:
        return fmt["join"].join(format_cell(item, fmt["format"]) for item in value)
    if isinstance(fmt, dict):
        return "".join(template.format(value[key]) for key, template in fmt["parts"] if not _missing(value.get(key)))
    if "{" not in fmt:
        return "-" if _missing(value) else format(value, fmt)
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else [value]
    if any(_missing(item) for item in items):
        return "-"  # an interval of one seed, say: nothing to print
    return fmt.format(**value) if isinstance(value, dict) else fmt.format(*value) if isinstance(value, list) \
        else fmt.format(value)


def _header(column: dict) -> str:
    return f"{column['header']} [{column['unit']}]" if column.get("unit") else column["header"]


def _columns(columns: Sequence[tuple]) -> list[dict]:
    """(key, header, format) tuples as the document's columns, the unit split off the header."""
    out = []
    for key, header, fmt in columns:
        match = UNIT.fullmatch(header)
        out.append({"key": key, "header": match["header"], "unit": match["unit"], "format": fmt} if match
                   else {"key": key, "header": header, "format": fmt})
    return out


def _lines(rows: Sequence[Sequence[str]], markdown: bool) -> list[str]:
    """A header row and cell rows, as markdown (``|`` escaped, which would split a cell) or aligned text."""
    if markdown:
        def line(cells) -> str:
            return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"

        return [line(rows[0]), "|" + "---|" * len(rows[0]), *map(line, rows[1:])]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.rjust(width) for cell, width in zip(row, widths)) for row in rows]
    return [lines[0], "-" * len(lines[0]), *lines[1:]]


def _cells(rows: Sequence[dict], columns: Sequence[tuple]) -> list[list[str]]:
    return [[header for _, header, _ in columns],
            *([format_cell(_plain(row[key]), fmt) for key, _, fmt in columns] for row in rows)]


def format_table(rows: Sequence[dict], columns: Sequence[tuple]) -> str:
    """Rows of dicts as an aligned table for the terminal.

    Parameters
    ----------
    rows : sequence of dict
    columns : sequence of (key, header, format)
        For example ``("peak_x3", "peak x3 [m]", ".4f")``; the formats of :func:`format_cell`. NaN prints as ``-``.
    """
    return "\n".join(_lines(_cells(rows, columns), markdown=False))


def format_markdown(rows: Sequence[dict], columns: Sequence[tuple]) -> str:
    """The same rows and columns as :func:`format_table`, as a GitHub-flavoured markdown table (for the terminal:
    a page's tables are rendered from their documents)."""
    return "\n".join(_lines(_cells(rows, columns), markdown=True))


def _plain(value):
    """``value`` as JSON holds it: numpy scalars as Python numbers, tuples as lists, NaN and infinities as None."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()  # a numpy scalar
    return None if isinstance(value, float) and not math.isfinite(value) else value


def table(title: str, rows: Sequence[dict], columns: Sequence[tuple], details: str | None = None,
          style: str = "markdown") -> dict:
    """A table part of a block: ``rows`` (dicts) reduced to the raw values of ``columns`` ((key, header, format)
    tuples, as for :func:`format_table`), under ``title`` (empty: none); ``details``: the summary line of a
    ``<details>`` that folds it; ``style`` ``"text"``: an aligned table in a code block."""
    return {"kind": "table", "title": title, "details": details, "style": style, "columns": _columns(columns),
            "rows": [[_plain(row[key]) for key, _, _ in columns] for row in rows]}


def text(lines: Sequence[str], wrap: int = WRAP) -> dict:
    """A text part of a block: ``lines`` of markdown, each wrapped at ``wrap`` characters (0: kept as it is)."""
    return {"kind": "text", "lines": list(lines), "wrap": wrap}


def tables_of(doc: dict) -> list[dict]:
    """The table parts of a block document, in order."""
    return [part for part in doc["parts"] if part["kind"] == "table"]


def records(part: dict) -> list[dict]:
    """A table part's rows as dicts, key -> raw value."""
    keys = [column["key"] for column in part["columns"]]
    return [dict(zip(keys, row)) for row in part["rows"]]


def column(part: dict, key: str) -> dict:
    """The column ``key`` of a table part (its header, unit and format)."""
    return next(c for c in part["columns"] if c["key"] == key)


def report_rows(rows: Sequence[dict], columns: Sequence[tuple], out: Path, json_name: str, page: Path | None,
                block: str, program: str, argv: Sequence[str] | None, began: float) -> None:
    """What a results script does with its rows: print them as a table, save them as JSON (``out/json_name``) and,
    with a ``page``, write them as its block ``block``, under the command (``program`` and ``argv``, default the
    process's) and its wall time since ``began`` (a ``time.perf_counter()``)."""
    print()
    print(format_table(rows, columns))
    out.mkdir(parents=True, exist_ok=True)
    (out / json_name).write_text(json.dumps(rows, indent=2))
    if page:
        command = command_line(program, sys.argv[1:] if argv is None else argv)
        write_block(page, block, [table("", rows, columns)], command, time.perf_counter() - began)


def command_line(program: str, argv: Sequence[str]) -> str:
    """The command that was run, as a shell would take it: ``program`` and the quoted arguments."""
    return " ".join([program, *map(shlex.quote, map(str, argv))])


def format_duration(seconds: float) -> str:
    """A duration [s] for a reader: ``"12 s"``, ``"3 min 5 s"``, ``"2 h 4 min"``."""
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {seconds} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min"


def written_by(command: str, wall_s: float, cores: int) -> str:
    """The line that opens a writer's block: ``Written by `COMMAND` (DURATION on N cores).``"""
    return f"Written by `{command}` ({format_duration(wall_s)} on {cores} cores)."


def _render_part(part: dict) -> list[str]:
    if part["kind"] == "text":
        return [wrapped for line in part["lines"]
                for wrapped in (textwrap.wrap(line, part["wrap"], break_on_hyphens=False) if part["wrap"] else [line])
                or [""]]
    rows = [[_header(c) for c in part["columns"]],
            *([format_cell(value, c["format"]) for value, c in zip(row, part["columns"])] for row in part["rows"])]
    lines = _lines(rows, markdown=part["style"] == "markdown")
    if part["style"] == "text":
        lines = ["```", *lines, "```"]
    if part["title"]:
        lines = [f"{part['title']}:", "", *lines]
    if part["details"]:
        lines = [f"<details><summary>{part['details']}</summary>", "", *lines, "", "</details>"]
    return lines


def render_block(doc: dict) -> list[str]:
    """The markdown lines of a block document: the line naming its command, wall time and cores (when it names a
    command), then its parts, a blank line between them."""
    parts = ([[written_by(doc["command"], doc["wall_s"], doc["cores"])]] if doc.get("command") else [])
    parts += [_render_part(part) for part in doc["parts"]]
    return [line for index, lines in enumerate(parts) for line in ([""] if index else []) + lines]


def _fill(page: Path, name: str, lines: Sequence[str]) -> None:
    """Put ``lines`` between ``<!-- name:begin -->`` and ``<!-- name:end -->`` in the markdown ``page``, replacing
    what was there (the markers are appended to a page that lacks them; a missing page is created)."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    page = Path(page)
    before = page.read_text() if page.exists() else ""
    body = before if begin in before else before + f"\n{begin}\n{end}\n"
    head, _, rest = body.partition(begin)
    _, _, tail = rest.partition(end)
    after = head + "\n".join([begin, *lines, end]) + tail
    if after != before:  # an unchanged page keeps its modification time
        page.write_text(after)


def block_path(page: Path, name: str) -> Path:
    """Where the document of block ``name`` of ``page`` lives: ``data/<name>.json`` beside the page, the name's
    spaces and slashes as ``_``."""
    return Path(page).parent / DATA / (re.sub(r"[^A-Za-z0-9.+-]+", "_", name) + ".json")


def _dumps(value, depth: int = 0) -> str:
    """JSON with a line per part, column and row (a row's values on its line), for readable diffs."""
    if depth >= 4 or not isinstance(value, (dict, list)) or not value:
        return json.dumps(value, ensure_ascii=False, allow_nan=False)
    pad, inner = " " * depth, " " * (depth + 1)
    if isinstance(value, dict):
        items = [f"{inner}{json.dumps(key)}: {_dumps(item, depth + 1)}" for key, item in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    return "[\n" + ",\n".join(f"{inner}{_dumps(item, depth + 1)}" for item in value) + f"\n{pad}]"


def write_block(page: Path, name: str, parts: Sequence[dict | str], command: str | None = None,
                wall_s: float | None = None) -> dict:
    """The one way a writer puts a block on a page: save the block ``name`` of ``page`` as its document
    (:func:`block_path`) and render the block into the page from it; returns the document.

    ``parts``: :func:`table` and :func:`text` parts, a string standing for a note wrapped at 120 characters;
    ``command`` and its wall time ``wall_s`` [s] open the block (with this machine's core count) when given.
    """
    page = Path(page)
    doc = {"schema": SCHEMA, "block": name, "page": page.name, "command": command,
           "wall_s": None if command is None else float(wall_s), "cores": None if command is None else os.cpu_count(),
           "parts": [text([part]) if isinstance(part, str) else part for part in parts]}
    path = block_path(page, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_dumps(doc) + "\n", encoding="utf-8")
    _fill(page, name, render_block(doc))
    return doc


def load_blocks(folder: Path) -> dict[str, dict]:
    """The block documents of the pages in ``folder`` (its ``data/*.json``), by block name."""
    docs = [json.loads(path.read_text(encoding="utf-8")) for path in sorted((Path(folder) / DATA).glob("*.json"))]
    return {doc["block"]: doc for doc in docs}


def render_pages(folder: Path, docs: Sequence[dict] = ()) -> list[tuple[str, str]]:
    """Render every block document of ``folder``'s pages (:func:`load_blocks`) and ``docs`` (documents made in
    memory, such as derived tables; their ``page`` relative to ``folder``) into their pages; returns the (page,
    block) pairs rendered."""
    done = []
    for doc in [*load_blocks(folder).values(), *docs]:
        _fill(Path(folder) / doc["page"], doc["block"], render_block(doc))
        done.append((doc["page"], doc["block"]))
    return done


def read_blocks(text: str) -> dict[str, str]:
    """The generated blocks of a markdown page's ``text``: name -> the text between its markers (for checking that
    a page holds what its documents render; the pipeline never reads a page)."""
    return {match["name"]: match["body"] for match in BLOCK.finditer(text)}
