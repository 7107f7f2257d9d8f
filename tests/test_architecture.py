"""The code's shape, checked: imports point one way (no module imports one that imports it back) and no block of
code is written twice within ``wrappers/`` (issue 27's redesign keeps one filter core).

Both read the source as text (``ast`` for the imports, ``tokenize`` for the blocks), so they cost well under a
second; each has its negative control on a small tree written here with the fault in it.
"""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("safe_envs", "wrappers", "agents")
BLOCK_LINES = 6  # as the issue counts them: six or more lines


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path, packages=PACKAGES) -> dict[str, set[str]]:
    """Module -> the project's modules it imports anywhere in its file (lazy imports inside functions included,
    as a circle dodged by a lazy import is still a circle)."""
    files = {module_name(path, root): path for package in packages for path in (root / package).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        targets = set()
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the package
                    base = ".".join([*package.split(".")[: len(package.split(".")) - node.level + 1], base]).strip(".")
                # A name that is a submodule imports that module; any other name, the module (or package) itself.
                candidates = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in files else base
                              for alias in node.names]
            else:
                continue
            targets |= {candidate for candidate in candidates if candidate in files and candidate != name}
        graph[name] = targets
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm): each is a set of modules
    that import each other, directly or through others."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph.get(node, ()):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return cycles


def test_no_module_imports_one_that_imports_it_back():
    graph = import_graph(ROOT)
    assert {"wrappers.filter_core", "wrappers.safety_filter", "safe_envs.backup", "agents.clf_qp"} <= set(graph)
    assert "wrappers.filter_core" in graph["wrappers.safety_filter"]  # the graph sees the imports
    # A package's __init__ imports its modules, and its modules import each other through it only when they
    # import the package itself: that is a circle too, and none does.
    assert import_cycles(graph) == []


def test_the_import_check_finds_a_circle_through_a_lazy_import(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from pkg.b import thing\n")
    (package / "b.py").write_text("def thing():\n    from pkg import c\n")
    (package / "c.py").write_text("import pkg.a\n")
    (package / "d.py").write_text("from pkg.a import thing\n")  # imports into the circle, not part of it
    assert import_cycles(import_graph(tmp_path, ("pkg",))) == [["pkg.a", "pkg.b", "pkg.c"]]


def shape_lines(source: str) -> list[tuple[int, str]]:
    """(line number, shape) of each line of code: names, strings and numbers replaced by their kind, keywords and
    operators kept; comments, blank lines and imports (boilerplate, whatever their order) left out."""
    lines: dict[int, list[str]] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        kind = token.type
        if kind in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
                    tokenize.ENDMARKER):
            continue
        if kind == tokenize.NAME:
            text = token.string if token.string in KEYWORDS else "N"
        elif kind == tokenize.STRING or (hasattr(tokenize, "FSTRING_START") and kind == tokenize.FSTRING_START):
            text = "S"
        elif kind == tokenize.NUMBER:
            text = "0"
        else:
            text = token.string
        lines.setdefault(token.start[0], []).append(text)
    shapes = [(number, " ".join(parts)) for number, parts in sorted(lines.items())]
    return [(number, shape) for number, shape in shapes if not thin(shape)]


def thin(shape: str) -> bool:
    """Lines that carry no logic of their own: imports, docstrings, decorators, and the headers of classes and
    functions (what follows them is the block)."""
    return shape.startswith(("import ", "from ", "@ ", "class ", "def ")) or shape == "S"


KEYWORDS = set(__import__("keyword").kwlist) | {"self"}


def repeated_blocks(files: dict[str, str], size: int = BLOCK_LINES) -> list[tuple[str, int, str, int]]:
    """Pairs of places (file, first line) where ``size`` consecutive lines of code have the same shape, in one file
    or two. A run of one repeated shape (a table of entries, a sequence of similar calls) is data, not a block:
    a block must hold at least three different shapes, and three lines of five tokens or more."""
    seen: dict[tuple[str, ...], tuple[str, int]] = {}
    pairs = []
    for name, source in sorted(files.items()):
        lines = shape_lines(source)
        last_reported = {}
        for start in range(len(lines) - size + 1):
            window = tuple(shape for _, shape in lines[start:start + size])
            if len(set(window)) < 3 or sum(len(shape.split()) >= 5 for shape in window) < 3:
                continue
            here = (name, lines[start][0])
            if window in seen and seen[window] != here:
                other = seen[window]
                # One pair per overlapping run, not one per window of it.
                if last_reported.get(other[0], -2 * size) < start - size:
                    pairs.append((*other, *here))
                last_reported[other[0]] = start
            else:
                seen.setdefault(window, here)
    return pairs


def test_no_block_of_six_lines_is_written_twice_in_wrappers():
    files = {str(path.relative_to(ROOT)): path.read_text() for path in sorted((ROOT / "wrappers").glob("*.py"))}
    assert "wrappers/filter_core.py" in files
    assert repeated_blocks(files) == []


def test_the_block_check_finds_a_block_written_again_with_other_names():
    block = ("def first(a, b):\n    x = a + 1\n    if x > b:\n        return x\n    y = [b] * 3\n"
             "    z = y.copy()\n    return z\n")
    renamed = block.replace("first", "second").replace("a", "p").replace("1", "2")
    table = "T = {\n" + "".join(f"    'k{i}': ('a', {i}),\n" for i in range(10)) + "}\n"
    # The body's first line of code in each (the headers and the docstring carry no logic of their own).
    assert repeated_blocks({"one.py": block, "two.py": '"""A module."""\n' + renamed}) == [("one.py", 2, "two.py", 3)]
    assert repeated_blocks({"one.py": table, "two.py": table.replace("T", "U")}) == []  # data, not code
    assert repeated_blocks({"one.py": block}) == []
