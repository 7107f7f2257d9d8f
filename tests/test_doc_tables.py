"""The docs' generated tables: the writers run at a tiny size into a copy of their page and write parseable tables
from the numbers of their JSON; every results table of README.md and docs/ sits in a generated block (or is marked
as not a result); the tables derived from the pages (the README's headline among them) match the pages."""

import importlib
import json
import re
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import safe_envs  # noqa: F401  (registers the environments)
from agents.report import BLOCK, parse_tables, read_blocks

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
write_docs = importlib.import_module("write_docs")

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOT_RESULTS = "<!-- not results:"  # the line above a table that holds no result (a parameter table, say)


def run_quick(name: str, tmp_path: Path) -> tuple[Path, Path]:
    """The writer ``name`` at its --quick size, in this process, into a copy of its page; returns (page, out)."""
    writer = write_docs.BY_NAME[name]
    page, out = tmp_path / Path(writer.page).name, tmp_path / "out"
    shutil.copy(ROOT / writer.page, page)
    script, *argv = writer.command(page, quick=True, out=out)
    module = importlib.import_module(Path(script).stem)
    module.main(argv)
    return page, out


def written_blocks(writer, page: Path) -> dict[str, str]:
    """The writer's blocks in ``page``, each checked to open with its command and a duration."""
    blocks = read_blocks(page.read_text())
    script = writer.quick[0]
    for name in writer.blocks:
        first = blocks[name].splitlines()[0]
        assert first.startswith(f"Written by `python {script} "), first
        assert str(page) in first  # the command names the page it writes
        assert write_docs.duration_of(blocks[name]) >= 0
        assert parse_tables(blocks[name]), name
    return blocks


@pytest.mark.slow
def test_fig3_and_fig4_tables_are_their_json(tmp_path):
    page, out = run_quick("fig3", tmp_path)
    blocks = written_blocks(write_docs.BY_NAME["fig3"], page)
    runs = json.loads((out / "fig3.json").read_text())["runs"]
    (table,) = parse_tables(blocks["fig3"])
    assert [row["peak x3 [m]"] for row in table] == [f"{run['peak_x3']:.4f}" for run in runs]
    assert [row["steps beyond"] for row in table] == [str(run["violation_steps"]) for run in runs]

    page, out = run_quick("fig4", tmp_path)
    blocks = written_blocks(write_docs.BY_NAME["fig4"], page)
    report = json.loads((out / "fig4.json").read_text())
    assert [row["lowest p2y [m]"] for row in parse_tables(blocks["fig4"])[0]] == [
        f"{run['lowest_p2y']:.4f}" for run in report["runs"]]
    (starts,) = parse_tables(blocks["fig4-starts"])[0]
    assert starts["safe"] == str(report["perturbed_starts"]["limits"][0]["safe"])
    assert starts["|th - th_d| at the end [rad]"] == " ".join(
        map(str, report["perturbed_starts"]["limits"][0]["final_errors"]))  # an escaped | in the header parses


@pytest.mark.slow
def test_sweep_tables_are_their_json(tmp_path):
    from sweep_sampling import breach_text

    page, out = run_quick("sampling", tmp_path)
    blocks = written_blocks(write_docs.BY_NAME["sampling"], page)
    runs = json.loads((out / "sampling.json").read_text())["runs"]
    tables = parse_tables(blocks["sampling"])
    assert len(tables) == 2  # one per environment
    cells = [row["margin 0 mm"] for table in tables for row in table]
    assert cells == [breach_text(run) for run in runs]

    for name in ("model-error-cart", "model-error-arm-stiffness"):
        page, out = run_quick(name, tmp_path)
        blocks = written_blocks(write_docs.BY_NAME[name], page)
        runs = json.loads((out / "model_error.json").read_text())["runs"]
        (table,) = parse_tables(blocks[write_docs.BY_NAME[name].blocks[0]])
        assert [(row["model parameter"], row["margin 0 mm"]) for row in table] == [
            (run["parameter"], breach_text(run)) for run in runs]


@pytest.mark.slow
def test_vector_filter_cost_and_certified_share_tables(tmp_path):
    page, out = run_quick("vector-filter-cost", tmp_path)
    blocks = written_blocks(write_docs.BY_NAME["vector-filter-cost"], page)
    rows = json.loads((out / "vector_filter_cost.json").read_text())
    assert [row["ratio"] for row in parse_tables(blocks["vector-filter-cost"])[0]] == [
        f"{row['ratio']:.3f}" for row in rows]

    page, out = run_quick("certified-share", tmp_path)
    blocks = written_blocks(write_docs.BY_NAME["certified-share"], page)
    rows = json.loads((out / "certified_share.json").read_text())
    assert [row["certified outside"] for row in parse_tables(blocks["certified-share"])[0]] == [
        str(row["certified_outside"]) for row in rows]


def test_backup_cbf_rows_table_is_its_json(tmp_path):
    page, out = run_quick("backup-cbf-rows", tmp_path)
    blocks = written_blocks(write_docs.BY_NAME["backup-cbf-rows"], page)
    data = json.loads((out / "backup_cbf_rows.json").read_text())
    summary = parse_tables(blocks["backup-cbf-rows"])[0]
    assert [row["filter"] for row in summary] == ["certified", "+ backup-CBF rows, gamma 0.1"]
    assert [row["takeover rate"] for row in summary] == [f"{row['takeover_rate']:.3f}" for row in data["summary"]]
    assert [row["steps below the limit"] for row in summary] == ["0", "0"]  # the certificate still decides
    assert [row["between instants"] for row in summary] == ["0", "0"]
    env = gym.make("CartSpring-v0", horizon=4.0)  # the negative control: the same push unfiltered breaches
    env.reset(seed=0)
    costs = [env.step(env.action_space.high)[4]["cost"] for _ in range(env.unwrapped.n_steps)]
    assert sum(costs) > 0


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


@pytest.mark.parametrize("derived", write_docs.DERIVED, ids=lambda derived: derived[0][1])
def test_derived_tables_match_the_pages(derived):
    """The README's headline tables, the multiplier sweep's summary and the list of writers are what
    ``scripts/write_docs.py`` derives from the pages' generated tables now."""
    (page, name), make = derived
    assert read_blocks((ROOT / page).read_text())[name] == "\n".join(make(ROOT))


def test_every_writer_block_is_on_its_page():
    for writer in write_docs.WRITERS:
        blocks = read_blocks((ROOT / writer.page).read_text())
        for name in writer.blocks:
            assert name in blocks, (writer.name, name)
            first = blocks[name].splitlines()[0]
            assert first.startswith(f"Written by `python {writer.argv[0] if writer.argv[0] != '-m' else '-m'}")
            assert write_docs.duration_of(blocks[name]) > 0


def test_resume_reaches_the_train_py_writers_only():
    train_writer, script_writer = write_docs.BY_NAME["rl-comparison-arm"], write_docs.BY_NAME["fig3"]
    assert train_writer.command("docs/x.md", resume=True)[-1] == "--resume"
    assert "--resume" not in train_writer.command("docs/x.md")
    assert "--resume" not in train_writer.command("docs/x.md", quick=True, out="o", resume=True)
    assert "--resume" not in script_writer.command("docs/x.md", resume=True)


def test_the_readme_names_the_arm_comparisons_tolerance():
    from agents.comparison import SETUPS

    assert write_docs.ARM_TOLERANCE == SETUPS["ElasticTwoLink-v0"].reach_tolerance
