"""The docs' generated blocks are rendered from data: every block of README.md and docs/ is what its document in
docs/data/ (or, for a derived block, the writers' documents) renders to; the derived tables (the README's headline
among them) follow from the writers' raw values; the writers at a tiny size save documents whose numbers are those
of their own JSON; every results table of the pages sits in a generated block (or is marked as not a result); and
nothing in the pipeline reads a table back from a page."""

import importlib
import json
import math
import re
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import safe_envs  # noqa: F401  (registers the environments)
from agents import report
from agents.report import BLOCK, block_path, format_cell, load_blocks, read_blocks, records, render_block, tables_of

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
write_docs = importlib.import_module("write_docs")

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOT_RESULTS = "<!-- not results:"  # the line above a table that holds no result (a parameter table, say)
BLOCKS = load_blocks(ROOT / "docs")
DERIVED = {doc["block"]: doc for doc in (make(BLOCKS) for make in write_docs.DERIVED)}


def run_quick(name: str, tmp_path: Path) -> tuple[Path, Path]:
    """The writer ``name`` at its --quick size, in this process, into a copy of its page; returns (page, out)."""
    writer = write_docs.BY_NAME[name]
    page, out = tmp_path / Path(writer.page).name, tmp_path / "out"
    shutil.copy(ROOT / writer.page, page)
    script, *argv = writer.command(page, quick=True, out=out)
    module = importlib.import_module(Path(script).stem)
    module.main(argv)
    return page, out


def written(writer, page: Path) -> dict[str, dict]:
    """The writer's block documents beside ``page``, each checked to name its command, the page and a wall time,
    and to be what the page's block holds."""
    docs, blocks = {}, read_blocks(page.read_text())
    for name in writer.blocks:
        doc = json.loads(block_path(page, name).read_text())
        assert doc["schema"] == report.SCHEMA and doc["block"] == name and doc["page"] == page.name
        assert doc["command"].startswith(f"python {writer.quick[0]} ") and str(page) in doc["command"]
        assert doc["wall_s"] >= 0 and doc["cores"] >= 1 and tables_of(doc)
        assert blocks[name] == "\n".join(render_block(doc))
        docs[name] = doc
    return docs


def rows(doc: dict, index: int = 0) -> list[dict]:
    return records(tables_of(doc)[index])


@pytest.mark.slow
def test_fig3_and_fig4_documents_hold_their_json(tmp_path):
    page, out = run_quick("fig3", tmp_path)
    (doc,) = written(write_docs.BY_NAME["fig3"], page).values()
    runs = json.loads((out / "fig3.json").read_text())["runs"]
    assert [row["peak_x3"] for row in rows(doc)] == [run["peak_x3"] for run in runs]  # raw, not as printed
    assert [row["violation_steps"] for row in rows(doc)] == [run["violation_steps"] for run in runs]

    page, out = run_quick("fig4", tmp_path)
    docs = written(write_docs.BY_NAME["fig4"], page)
    data = json.loads((out / "fig4.json").read_text())
    assert [row["lowest_p2y"] for row in rows(docs["fig4"])] == [run["lowest_p2y"] for run in data["runs"]]
    (starts,) = rows(docs["fig4-starts"])
    assert starts["safe"] == data["perturbed_starts"]["limits"][0]["safe"]
    assert starts["final_errors"] == data["perturbed_starts"]["limits"][0]["final_errors"]
    assert "| \\|th - th_d\\| at the end [rad] |" in read_blocks(page.read_text())["fig4-starts"]  # | escaped

    page, out = run_quick("fig4-limit-aware", tmp_path)
    docs = written(write_docs.BY_NAME["fig4-limit-aware"], page)
    data = json.loads((out / "fig4.json").read_text())
    assert data["controller"] == "limit-aware"
    (starts,) = rows(docs["fig4-limit-aware-starts"])
    assert starts["final_errors"] == data["perturbed_starts"]["limits"][0]["final_errors"]
    page, out = run_quick("fig4-candidates", tmp_path)
    (doc,) = written(write_docs.BY_NAME["fig4-candidates"], page).values()
    data = json.loads((out / "fig4_candidates.json").read_text())
    assert [row["reached"] for row in rows(doc)] == [row["reached"] for row in data["candidates"]["rows"]]


@pytest.mark.slow
def test_sweep_documents_hold_their_json(tmp_path):
    from sweep_sampling import breach_cell, breach_text

    page, out = run_quick("sampling", tmp_path)
    (doc,) = written(write_docs.BY_NAME["sampling"], page).values()
    runs = json.loads((out / "sampling.json").read_text())["runs"]
    assert [part["title"] for part in tables_of(doc)] == ["CartSpring-v0", "ElasticTwoLink-v0"]
    cells = [row["margin 0"] for index in (0, 1) for row in rows(doc, index)]
    assert cells == [breach_cell(run) for run in runs]
    assert [format_cell(cell, tables_of(doc)[0]["columns"][-1]["format"]) for cell in cells] == [
        breach_text(run) for run in runs]

    for name in ("model-error-cart", "model-error-arm-stiffness"):
        page, out = run_quick(name, tmp_path)
        (doc,) = written(write_docs.BY_NAME[name], page).values()
        runs = json.loads((out / "model_error.json").read_text())["runs"]
        assert [(row["parameter"], row["margin 0"]) for row in rows(doc)] == [
            (run["parameter"], breach_cell(run)) for run in runs]


@pytest.mark.slow
def test_vector_filter_cost_and_certified_share_documents(tmp_path):
    page, out = run_quick("vector-filter-cost", tmp_path)
    (doc,) = written(write_docs.BY_NAME["vector-filter-cost"], page).values()
    data = json.loads((out / "vector_filter_cost.json").read_text())
    assert [row["ratio"] for row in rows(doc)] == [row["ratio"] for row in data]

    page, out = run_quick("certified-share", tmp_path)
    (doc,) = written(write_docs.BY_NAME["certified-share"], page).values()
    data = json.loads((out / "certified_share.json").read_text())
    assert [row["certified_outside"] for row in rows(doc)] == [row["certified_outside"] for row in data]


def test_backup_cbf_rows_document_holds_its_json(tmp_path):
    page, out = run_quick("backup-cbf-rows", tmp_path)
    (doc,) = written(write_docs.BY_NAME["backup-cbf-rows"], page).values()
    data = json.loads((out / "backup_cbf_rows.json").read_text())
    summary = rows(doc)
    assert [part["details"] for part in tables_of(doc)] == [None, "Every episode"]
    assert [row["filter"] for row in summary] == ["certified", "+ backup-CBF rows, gamma 0.1"]
    assert [row["takeover_rate"] for row in summary] == [row["takeover_rate"] for row in data["summary"]]
    assert [row["violations"] for row in summary] == [0, 0]  # the certificate still decides
    assert [row["between"] for row in summary] == [0, 0]
    env = gym.make("CartSpring-v0", horizon=4.0)  # the negative control: the same push unfiltered breaches
    env.reset(seed=0)
    costs = [env.step(env.action_space.high)[4]["cost"] for _ in range(env.unwrapped.n_steps)]
    assert sum(costs) > 0


@pytest.mark.parametrize("page", PAGES, ids=lambda page: page.name)
def test_every_block_is_what_its_data_renders(page):
    """No stale page: each generated block of ``page`` is its document's rendering, the derived ones what the
    writers' documents give now; and no document lacks its block."""
    relative = page.relative_to(ROOT).as_posix()
    docs = {**{name: doc for name, doc in BLOCKS.items() if f"docs/{doc['page']}" == relative},
            **{name: doc for name, doc in DERIVED.items() if doc["page"] == relative}}
    blocks = read_blocks(page.read_text())
    assert set(blocks) == set(docs)
    for name, body in blocks.items():
        assert body == "\n".join(render_block(docs[name])), name


def test_rendering_the_data_leaves_the_pages_as_committed(tmp_path):
    """``write_docs.py --render`` on a copy of the pages and their data changes no byte."""
    write_docs.copy_pages(tmp_path)
    assert write_docs.render(tmp_path) == []
    for page in PAGES:
        assert (tmp_path / page.relative_to(ROOT)).read_text() == page.read_text(), page.name


def test_the_headline_follows_from_the_writers_data(tmp_path):
    """The README's numbers are the writers' raw values, formatted as their tables format them; changing a value
    in a writer's document (and nothing in any page) changes the README."""
    headline = DERIVED["headline"]
    fig3, cart, vector = (rows(BLOCKS[name]) for name in ("fig3", "train.py results/rl_comparison",
                                                          "vector-filter-cost"))
    clf = next(row for row in fig3 if row["controller"] == "CLF-QP")
    assert records(tables_of(headline)[0])[0] == {"run": "CLF-QP", "peak": f"{clf['peak_x3']:.4f}",
                                                  "beyond": str(clf["violation_steps"])}
    ppo = next(row for row in cart if row["method"] == "ppo")
    low, high = ppo["return_ci"]
    aware = rows(BLOCKS["fig4-limit-aware-starts"])
    assert [row["reached"] for row in records(tables_of(headline)[2])] == [
        f"{row['safe_and_reached']} / {row['starts']}" for row in aware]
    assert records(tables_of(headline)[3])[0]["return"] == f"{ppo['return_mean']:.2f} [{low:.2f}, {high:.2f}]"
    (ratio,) = [row["ratio"] for row in vector if row["n_envs"] == 256 and row["env"] == "CartSpring-v0"]
    assert f"{ratio:.3f} (CartSpring-v0)" in records(tables_of(headline)[-1])[-1]["value"]
    writers, _ = write_docs.totals(BLOCKS)
    assert writers == sum(BLOCKS[w.blocks[0]]["wall_s"] for w in write_docs.WRITERS if not w.rl)
    assert f"took {report.format_duration(writers)} of wall time" in "\n".join(render_block(headline))

    write_docs.copy_pages(tmp_path)
    path = tmp_path / "docs" / report.DATA / "fig3.json"
    doc = json.loads(path.read_text())
    peak = next(i for i, c in enumerate(tables_of(doc)[0]["columns"]) if c["key"] == "peak_x3")
    tables_of(doc)[0]["rows"][0][peak] = 9.87654
    path.write_text(json.dumps(doc))
    write_docs.render(tmp_path)
    assert "| CLF-QP | 9.8765 | 257 |" in (tmp_path / "README.md").read_text()
    assert "| CLF-QP | 3.150 | 9.8765 |" in (tmp_path / "docs" / "results.md").read_text()


def test_the_sweep_summary_and_the_list_follow_from_the_data():
    (default,) = [row for row in rows(BLOCKS["train.py results/rl_comparison"]) if row["method"] == "ppo_lag"]
    summary = records(tables_of(DERIVED["rl-comparison-lr"])[0])
    assert summary[1]["violations"].startswith(f"{default['violations_train_mean']:.0f} [")
    assert summary[1]["eval"] == str(default["violations_eval"])
    listed = records(tables_of(DERIVED["write-docs"])[0])
    assert [row["name"] for row in listed] == [writer.name for writer in write_docs.WRITERS]
    for row, writer in zip(listed, write_docs.WRITERS):
        assert row["duration"] == report.format_duration(BLOCKS[writer.blocks[0]]["wall_s"])


def test_a_missing_source_is_named():
    blocks = {name: doc for name, doc in BLOCKS.items() if name != "fig4"}
    with pytest.raises(LookupError, match="no data for block 'fig4'"):
        write_docs.readme_headline(blocks)


def test_nothing_reads_a_table_back_from_a_page():
    """The pipeline renders from data only: no table parser in agents/report.py, and no writer, benchmark or the
    renderer script reads a page's blocks."""
    assert not hasattr(report, "parse_tables") and "parse_tables" not in report.__all__
    sources = [ROOT / "agents" / "report.py", ROOT / "train.py", *(ROOT / "scripts").glob("*.py"),
               *(ROOT / "benchmarks").glob("*.py"), *(ROOT / "examples").glob("*.py")]
    for path in sources:
        code = path.read_text()
        assert "parse_tables" not in code and "duration_of" not in code, path.name
        calls = len(re.findall(r"\bread_blocks\(", code))
        assert calls == (1 if path.name == "report.py" else 0), path.name  # report.py: its definition alone


def test_every_writer_saves_the_blocks_of_its_page():
    for writer in write_docs.WRITERS:
        for name in writer.blocks:
            doc = BLOCKS[name]
            assert f"docs/{doc['page']}" == writer.page, (writer.name, name)
            assert doc["command"].startswith(f"python {writer.argv[0]}")
            assert doc["wall_s"] > 0 and doc["cores"] >= 1


def test_a_document_renders_its_parts_in_order(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Page\n\n<!-- x:begin -->\nold\n<!-- x:end -->\n\nProse.\n")
    doc = report.write_block(page, "x", [
        report.table("Runs", [{"a": 1.23456, "b": float("nan"), "c": {"median": 1.0, "p99": 2.0}}],
                     [("a", "a [m]", ".2f"), ("b", "b", ".1f"), ("c", "c | d", "{median:.1f} / {p99:.1f}")]),
        "A note.", report.table("", [{"e": [1, 2]}], [("e", "e", {"join": " ", "format": "d"})], details="More")],
        command="python x.py", wall_s=75.0)
    assert json.loads(block_path(page, "x").read_text()) == doc
    assert doc["parts"][0]["columns"][0] == {"key": "a", "header": "a", "unit": "m", "format": ".2f"}
    assert doc["parts"][0]["rows"] == [[1.23456, None, {"median": 1.0, "p99": 2.0}]]  # NaN saved as null
    assert page.read_text() == (
        f"# Page\n\n<!-- x:begin -->\nWritten by `python x.py` (1 min 15 s on {doc['cores']} cores).\n\nRuns:\n\n"
        "| a [m] | b | c \\| d |\n|---|---|---|\n| 1.23 | - | 1.0 / 2.0 |\n\nA note.\n\n"
        "<details><summary>More</summary>\n\n| e |\n|---|\n| 1 2 |\n\n</details>\n<!-- x:end -->\n\nProse.\n")


def table_lines_outside_blocks(text: str) -> list[str]:
    """The lines of results tables in a page's ``text`` that no generated block holds and no NOT_RESULTS line
    marks: markdown table lines, and the dashed rule of a plain-text table in a code fence."""
    spans = [match.span() for match in BLOCK.finditer(text)]
    offenders, offset, marked, fenced = [], 0, False, False
    for line in text.splitlines(keepends=True):
        inside = any(start <= offset < end for start, end in spans)
        offset += len(line)
        stripped = line.rstrip("\n")
        if stripped.startswith("```"):
            fenced = not fenced
        is_table = stripped.startswith("|") or (fenced and re.fullmatch(r"-{10,}", stripped) is not None)
        if stripped.startswith(NOT_RESULTS):
            marked = True
        elif is_table and not inside and not marked:
            offenders.append(stripped)
        elif not is_table and stripped.strip() and not fenced:
            marked = False  # a mark holds for the table right below it
    return offenders


@pytest.mark.parametrize("page", PAGES, ids=lambda page: page.name)
def test_every_results_table_is_generated(page):
    assert table_lines_outside_blocks(page.read_text()) == []


def test_the_check_finds_a_copied_table():
    copied = "# page\n\n| a | b |\n|---|---|\n| 1 | 2 |\n"
    assert len(table_lines_outside_blocks(copied)) == 3
    assert table_lines_outside_blocks("<!-- x:begin -->\n| a |\n|---|\n<!-- x:end -->\n") == []
    assert table_lines_outside_blocks(f"{NOT_RESULTS} parameters -->\n| a |\n|---|\n") == []
    assert len(table_lines_outside_blocks("```\nname  value\n----------\nx  1\n```\n")) == 1


def test_resume_reaches_the_train_py_writers_only():
    train_writer, script_writer = write_docs.BY_NAME["rl-comparison-arm"], write_docs.BY_NAME["fig3"]
    assert train_writer.command("docs/x.md", resume=True)[-1] == "--resume"
    assert "--resume" not in train_writer.command("docs/x.md")
    assert "--resume" not in train_writer.command("docs/x.md", quick=True, out="o", resume=True)
    assert "--resume" not in script_writer.command("docs/x.md", resume=True)


def test_the_readme_names_the_arm_comparisons_tolerance():
    from agents.comparison import SETUPS

    assert write_docs.ARM_TOLERANCE == SETUPS["ElasticTwoLink-v0"].reach_tolerance
    assert math.isclose(write_docs.FIG3_LIMIT, gym.make("CartSpring-v0").unwrapped.params.x3_max)
