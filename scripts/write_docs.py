"""Regenerate the generated blocks of README.md and docs/: every writer's data, then every block rendered from data.

    python scripts/write_docs.py                      # every writer but the train.py runs, then render the pages
    python scripts/write_docs.py --only fig3 sampling # some writers (any of them, the train.py runs included)
    python scripts/write_docs.py --with-rl            # also the train.py runs (about 4 h on 2 cores)
    python scripts/write_docs.py --only rl-comparison-arm --resume   # load the jobs an interrupted run finished
    python scripts/write_docs.py --render             # run nothing: render every block from docs/data/
    python scripts/write_docs.py --list               # the writers, their commands and durations; runs nothing
    python scripts/write_docs.py --quick              # every writer at a tiny size into a copy of the pages: a check

Each writer is a script or benchmark run with ``--write-docs PAGE``. It hands each of its blocks to
``agents.report.write_block``, which saves the block as data, ``docs/data/<block>.json`` beside the pages (the
command, its wall time [s] and the machine's cores, the tables as columns and rows of raw values with the format
and unit of each column, the notes), and renders the block between the ``<!-- name:begin -->`` and
``<!-- name:end -->`` markers of PAGE from that document. After the writers, every block of every page is rendered
again from docs/data/ (``agents.report.render_pages``), and so are the blocks derived from the writers' data: the
README's headline tables, the summary of the PPO-Lagrangian sweep, and the list of writers with their durations
(``write-docs`` in docs/performance.md), each computed from the raw values of its sources, by field name. No page is
read back. The durations listed are the ones each writer measured and saved: for a train.py run its wall time, or,
when earlier calls ran its jobs (loaded with ``--resume``), the sum of its jobs' wall times, as its block says.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from agents.report import (
    DATA,
    command_line,
    format_cell,
    format_duration,
    load_blocks,
    records,
    render_block,
    render_pages,
    table,
    tables_of,
    text,
)

# SETUPS["ElasticTwoLink-v0"].reach_tolerance of agents.comparison [rad] (tests/test_doc_tables.py checks they agree;
# not imported, so that the derived tables need no plant)
ARM_TOLERANCE = 0.1
PAGE = "{page}"  # in a writer's arguments: the page it writes
OUT = "{out}"  # in a quick writer's arguments: a scratch folder for its JSON


@dataclass(frozen=True)
class Writer:
    """A command that writes generated blocks into one page."""

    name: str
    page: str  # relative to the repository root
    blocks: tuple[str, ...]  # the blocks it writes
    argv: tuple[str, ...]  # after ``python``; PAGE stands for the page
    quick: tuple[str, ...]  # the same at a tiny size, for --quick; OUT stands for a scratch folder
    rl: bool = False  # a train.py run: only with --with-rl or --only

    def command(self, page: str | Path, quick: bool = False, out: str | Path = "", resume: bool = False) -> list[str]:
        """The writer's arguments; ``resume``: a train.py run (not at the quick size) gains ``--resume``."""
        argv = [str(page) if arg == PAGE else str(out) if arg == OUT else arg
                for arg in (self.quick if quick else self.argv)]
        return argv + ["--resume"] if resume and self.rl and not quick else argv


def _train(name: str, page: str, out: str, *args: str, grid: tuple[str, ...] = ()) -> Writer:
    """A train.py run; ``grid``: its seeds and backend, which the quick version leaves out (seed 0, in process)."""
    argv = ("train.py", *args, *grid, "--no-progress", "--out", out, "--write-docs", PAGE)
    quick = ("train.py", *args, "--timesteps", "64", "--horizon", "1", "--no-progress", "--no-plot", "--out", OUT,
             "--write-docs", PAGE)
    return Writer(name, page, (f"train.py {out}",), argv, quick, rl=True)


FIVE_SEEDS = ("--seed", "0", "1", "2", "3", "4", "--backend", "ray", "--workers", "2")
FIG4_RANGE = ("-1.0", "-0.9", "-0.8", "-0.7", "-0.6", "-0.5", "-0.4", "-0.3")  # issue 29's range of limits [m]
WRITERS = (
    Writer("fig3", "docs/results.md", ("fig3",), ("scripts/reproduce_fig3.py", "--write-docs", PAGE),
           ("scripts/reproduce_fig3.py", "--limits", "3.15", "--horizon", "1", "--no-plot", "--out", OUT,
            "--write-docs", PAGE)),
    Writer("fig4", "docs/results.md", ("fig4", "fig4-starts"),
           ("scripts/reproduce_fig4.py", "--perturbed-starts", "10", "--workers", "2", "--write-docs", PAGE),
           ("scripts/reproduce_fig4.py", "--limits", "-0.8", "--horizon", "0.05", "--perturbed-starts", "2",
            "--no-plot", "--out", OUT, "--write-docs", PAGE)),
    Writer("fig4-limit-aware", "docs/results.md", ("fig4-limit-aware", "fig4-limit-aware-starts"),
           ("scripts/reproduce_fig4.py", "--controller", "limit-aware", "--limits", *FIG4_RANGE,
            "--perturbed-starts", "10", "--workers", "2", "--write-docs", PAGE),
           ("scripts/reproduce_fig4.py", "--controller", "limit-aware", "--limits", "-0.3", "--horizon", "0.05",
            "--perturbed-starts", "2", "--no-plot", "--out", OUT, "--write-docs", PAGE)),
    Writer("fig4-candidates", "docs/results.md", ("fig4-candidates",),
           ("scripts/reproduce_fig4.py", "--candidates", "3", "--limits", "-1.0", "-0.6", "-0.3", "--workers", "1",
            "--write-docs", PAGE),
           ("scripts/reproduce_fig4.py", "--candidates", "1", "--limits", "-0.3", "--horizon", "0.02", "--out", OUT,
            "--write-docs", PAGE)),
    Writer("sampling", "docs/reliability.md", ("sampling",),
           ("scripts/sweep_sampling.py", "--margins", "0", "0.001", "0.005", "0.01", "--write-docs", PAGE),
           ("scripts/sweep_sampling.py", "--dts", "0.005", "--margins", "0", "--horizon", "0.2", "--out", OUT,
            "--write-docs", PAGE)),
    Writer("model-error-cart", "docs/reliability.md", ("model-error CartSpring-v0",),
           ("scripts/sweep_model_error.py", "--env", "CartSpring-v0", "--margins", "0", "0.05", "0.1", "0.15",
            "--write-docs", PAGE),
           ("scripts/sweep_model_error.py", "--env", "CartSpring-v0", "--scales", "1.0", "1.2", "--margins", "0",
            "--horizon", "0.2", "--out", OUT, "--write-docs", PAGE)),
    *(Writer(f"model-error-arm-{parameter.replace('_', '-')}", "docs/reliability.md",
             (f"model-error ElasticTwoLink-v0 {parameter}",),
             ("scripts/sweep_model_error.py", "--env", "ElasticTwoLink-v0", "--parameters", parameter,
              *(() if parameter == "stiffness" else ("--scales", "0.8", "0.9", "1.1", "1.2")),
              "--out", f"results/model_error_{parameter}", "--write-docs", PAGE),
             ("scripts/sweep_model_error.py", "--env", "ElasticTwoLink-v0", "--parameters", parameter, "--scales",
              "1.2", "--margins", "0", "--horizon", "0.05", "--out", OUT, "--write-docs", PAGE))
      for parameter in ("stiffness", "motor_inertia", "link_masses")),  # one process each: they run side by side
    Writer("battery", "docs/safety.md", ("battery",),
           ("scripts/safety_battery.py", "--random-starts", "2", "--search", "6", "--blend-steps", "4",
            "--between-samples", "--cart-backup-horizon", "48", "--write-docs", PAGE),
           ("scripts/safety_battery.py", "--env", "CartSpring-v0", "--random-starts", "1", "--cart-horizon", "1",
            "--search", "1", "--blend-steps", "2", "--between-samples", "--cart-backup-horizon", "48", "--out", OUT,
            "--write-docs", PAGE)),
    Writer("backup-cbf-rows", "docs/safety.md", ("backup-cbf-rows",),
           ("scripts/backup_cbf_rows.py", "--write-docs", PAGE),
           ("scripts/backup_cbf_rows.py", "--env", "CartSpring-v0", "--policies", "constant max", "--cart-horizon",
            "4", "--gammas", "0.1", "--out", OUT, "--write-docs", PAGE)),
    Writer("certified-share", "docs/safety.md", ("certified-share",),
           ("scripts/certified_share.py", "--samples", "2000", "--model-error", "0.02", "0.05", "0.2", "--write-docs",
            PAGE),
           ("scripts/certified_share.py", "--samples", "20", "--model-error", "0.05", "--out", OUT, "--write-docs",
            PAGE)),
    Writer("model-error-battery", "docs/safety.md", ("model-error-battery",),
           ("scripts/model_error_battery.py", "--write-docs", PAGE),
           ("scripts/model_error_battery.py", "--declared", "0.02", "--truths", "worst", "--policies", "push",
            "--steps", "100", "--out", OUT, "--write-docs", PAGE)),
    Writer("certificate-cost", "docs/safety.md", ("certificate-cost",),
           ("-m", "benchmarks", "--sections", "certificate", "--write-docs", PAGE),
           ("-m", "benchmarks", "--quick", "--sections", "certificate", "--write-docs", PAGE)),
    Writer("rollout-compilers", "docs/safety.md", ("rollout-compilers",),
           ("-m", "benchmarks.rollout_compilers", "--out", "results", "--write-docs", PAGE),
           ("-m", "benchmarks.rollout_compilers", "--steps", "20", "--repeats", "1", "--numpy-steps", "5",
            "--out", OUT, "--write-docs", PAGE)),
    Writer("benchmarks", "docs/performance.md",
           tuple(f"benchmarks-{s}" for s in ("filter", "env", "growth", "ppo", "stability")),
           ("-m", "benchmarks", "--sections", "filter", "env", "growth", "ppo", "stability", "--write-docs", PAGE),
           ("-m", "benchmarks", "--quick", "--sections", "filter", "env", "growth", "ppo", "stability",
            "--write-docs", PAGE)),
    Writer("vector-filter-cost", "docs/performance.md", ("vector-filter-cost",),
           ("scripts/vector_filter_cost.py", "--write-docs", PAGE),
           ("scripts/vector_filter_cost.py", "--env-ids", "CartSpring-v0", "--n-envs", "2", "--repeats", "1",
            "--out", OUT, "--write-docs", PAGE)),
    Writer("portability", "docs/portability.md", ("benchmarks-portability",),
           ("-m", "benchmarks", "--sections", "portability", "--write-docs", PAGE),
           ("-m", "benchmarks", "--quick", "--sections", "portability", "--write-docs", PAGE)),
    _train("train", "docs/safety.md", "results/train"),
    _train("train-bare", "docs/safety.md", "results/train_bare", "--bare-ecbf"),
    _train("train-blend", "docs/safety.md", "results/train_blend", "--backup-blend-steps", "4"),
    _train("rl-comparison", "docs/rl_comparison.md", "results/rl_comparison",
           "--methods", "ppo", "ppo_lag", "ppo+ecbf", grid=FIVE_SEEDS),
    _train("rl-comparison-model-error", "docs/rl_comparison.md", "results/rl_comparison_model_error",
           "--methods", "ppo+ecbf", "--model-error", "0.2", grid=FIVE_SEEDS),
    _train("rl-comparison-arm", "docs/rl_comparison.md", "results/rl_comparison_arm", "--env", "ElasticTwoLink-v0",
           "--methods", "clf_qp", "clf_qp+ecbf", "ecbf_clf_qp", "ppo", "ppo+ecbf", "ppo@ecbf",
           "--timesteps", "150000", grid=FIVE_SEEDS),
    _train("rl-comparison-arm-reference", "docs/rl_comparison.md", "results/rl_comparison_arm_reference",
           "--env", "ElasticTwoLink-v0", "--methods", "clf_qp", "clf_qp+ecbf", "ecbf_clf_qp",
           "--controller-reference", "limit-aware", "--poles", "-10", "-11", "-12", "-20", grid=FIVE_SEEDS),
    _train("rl-comparison-arm-lag", "docs/rl_comparison.md", "results/rl_comparison_arm_lag",
           "--env", "ElasticTwoLink-v0", "--methods", "ppo_lag", "--timesteps", "150000", grid=FIVE_SEEDS),
    _train("rl-comparison-arm-bare", "docs/rl_comparison.md", "results/rl_comparison_arm_bare",
           "--env", "ElasticTwoLink-v0", "--methods", "ppo+ecbf", "--bare-ecbf", "--timesteps", "150000",
           grid=FIVE_SEEDS),
    _train("rl-comparison-lr0.0002", "docs/rl_comparison.md", "results/rl_comparison_lr0.0002",
           "--methods", "ppo_lag", "--multiplier-lr", "0.0002", grid=FIVE_SEEDS),
    _train("rl-comparison-lr0.005", "docs/rl_comparison.md", "results/rl_comparison_lr0.005",
           "--methods", "ppo_lag", "--multiplier-lr", "0.005", grid=FIVE_SEEDS),
)
BY_NAME = {writer.name: writer for writer in WRITERS}
BY_NAME = {writer.name: writer for writer in WRITERS}
LISTING = ("docs/performance.md", "write-docs")  # the page and block of the list of writers
README = "README.md"
LR_SUMMARY = ("docs/rl_comparison.md", "rl-comparison-lr")
FIG3_LIMIT = 3.15  # [m]: the ECBF-CLF-QP run of Fig. 3 that the README shows (the paper's limit)
RENDER = "python scripts/write_docs.py --render"


def source(blocks: dict, name: str) -> dict:
    """The document of block ``name``; a clear error when its writer has not saved it."""
    if name not in blocks:
        raise LookupError(f"no data for block {name!r} in docs/{DATA}/: run its writer (python scripts/write_docs.py "
                          f"--list names them)")
    return blocks[name]


def rows_of(blocks: dict, name: str, index: int = 0) -> tuple[list[dict], dict]:
    """The rows (key -> raw value) of table number ``index`` of a block, and that table (for its formats)."""
    parts = tables_of(source(blocks, name))
    if len(parts) <= index:
        raise LookupError(f"block {name!r} has no table {index}: run its writer")
    return records(parts[index]), parts[index]


def cell(row: dict, part: dict, key: str) -> str:
    """A value of a source table as that table prints it (its column's format)."""
    return format_cell(row[key], next(c["format"] for c in part["columns"] if c["key"] == key))


def derived(name: str, page: str, lines: list[str], *parts: dict) -> dict:
    """A derived block's document, made in memory (``page`` relative to the repository root): a first line saying
    where it comes from, then ``parts``."""
    return {"block": name, "page": page, "command": None, "parts": [text(lines, wrap=0), *parts]}


def with_ci(row: dict, part: dict, key: str) -> str:
    """A mean and its interval, as the train.py table prints them: ``-52.68 [-87.82, -26.22]``."""
    return f"{cell(row, part, key + '_mean')} {cell(row, part, key + '_ci')}"


def lr_summary(blocks: dict) -> dict:
    """The PPO-Lagrangian sweep over ``--multiplier-lr`` in one table, from the three train.py blocks' data."""
    rows = []
    for lr, key in (("0.0002", "results/rl_comparison_lr0.0002"), ("0.001 (default)", "results/rl_comparison"),
                    ("0.005", "results/rl_comparison_lr0.005")):
        found, part = rows_of(blocks, f"train.py {key}")
        (row,) = [r for r in found if r["method"] == "ppo_lag"]
        rows.append({"lr": lr, "violations": with_ci(row, part, "violations_train"),
                     "return": with_ci(row, part, "return"), "eval": cell(row, part, "violations_eval")})
    return derived(LR_SUMMARY[1], LR_SUMMARY[0], [
        f"Rendered by `{RENDER}` from the data of the three `ppo_lag` rows above."],
        table("", rows, [("lr", "`--multiplier-lr`", "s"),
                         ("violations", "violating control steps in training, per seed [95 % CI]", "s"),
                         ("return", "return [95 % CI]", "s"), ("eval", "violations in evaluation", "s")]))


def spread(values) -> str:
    """The least and the largest of ``values``, 3 significant digits: ``1.06-1.67``."""
    return f"{min(values):.3g}-{max(values):.3g}"


def speed_rows(blocks: dict) -> list[dict]:
    """The README's ratios of speed, from the filter, certificate and vector-filter benchmarks' data."""
    filters, _ = rows_of(blocks, "benchmarks-filter")
    envs = list(dict.fromkeys(r["env"] for r in filters))
    ratios = {}
    for r in rows_of(blocks, "certificate-cost")[0]:
        ratios.setdefault(r["env"], []).append(r["ratio_mean"])
    vector, part = rows_of(blocks, "vector-filter-cost")
    performance = "[performance.md](docs/performance.md)"
    return [
        {"what": "cvxpy (OSQP) on the same rows / the filter's overhead, median over outcomes", "page": performance,
         "value": ", ".join(spread([r["cvxpy_median_us"] / r["overhead_median_us"] for r in filters if r["env"] == env])
                            + f" ({env})" for env in envs)},
        {"what": "the filter's overhead / piqp's own solve, median over outcomes", "page": performance,
         "value": ", ".join(spread([r["overhead_vs_piqp"]["median"] for r in filters if r["env"] == env])
                            + f" ({env})" for env in envs)},
        {"what": "certified step / bare ECBF step, by policy",
         "page": "[safety.md](docs/safety.md#what-the-certificate-costs)",
         "value": ", ".join(spread(v) + f" ({env})" for env, v in ratios.items())},
        {"what": "batched filter at 256 environments / single wrapper, per environment", "page": performance,
         "value": ", ".join(f"{cell(r, part, 'ratio')} ({r['env']})" for r in vector if r["n_envs"] == 256)}]


def readme_headline(blocks: dict) -> dict:
    """The README's headline tables, each row computed from the data of a block of the page it links to."""
    fig3, part3 = rows_of(blocks, "fig3")
    fig3 = [{"run": "CLF-QP" if r["controller"] == "CLF-QP" else f"ECBF-CLF-QP, x3_max = {cell(r, part3, 'x3_max')}",
             "peak": cell(r, part3, "peak_x3"), "beyond": cell(r, part3, "violation_steps")}
            for r in fig3 if r["controller"] == "CLF-QP" or math.isclose(r["x3_max"], FIG3_LIMIT)]
    starts, part4 = rows_of(blocks, "fig4-starts")
    fig4 = [{"p2y_min": cell(r, part4, "p2y_min"), "safe": f"{r['safe']} / {r['starts']}",
             "reached": f"{r['safe_and_reached']} / {r['starts']}"} for r in starts]
    runs4, part = rows_of(blocks, "fig4")
    clf4 = cell(next(r for r in runs4 if r["controller"] == "CLF-QP"), part, "lowest_p2y")
    aware, part_aware = rows_of(blocks, "fig4-limit-aware-starts")
    fig4_aware = [{"p2y_min": cell(r, part_aware, "p2y_min"), "safe": f"{r['safe']} / {r['starts']}",
                   "reached": f"{r['safe_and_reached']} / {r['starts']}",
                   "by": cell(r, part_aware, "latest_reached_at")} for r in aware]
    cart, part = rows_of(blocks, "train.py results/rl_comparison")
    rl = [{"method": r["method"], "return": with_ci(r, part, "return"),
           "train": cell(r, part, "violations_train_mean"), "eval": cell(r, part, "violations_eval")} for r in cart]
    arm = []
    for run, suffix in (("rl_comparison_arm", ""), ("rl_comparison_arm_lag", ""),
                        ("rl_comparison_arm_bare", " (bare ECBF)"),
                        ("rl_comparison_arm_reference", " (limit-aware reference)")):
        found, part = rows_of(blocks, f"train.py results/{run}")
        arm += [{"method": r["method"] + suffix, "return": with_ci(r, part, "return"),
                 "reached": cell(r, part, "reached_of"), "train": cell(r, part, "violations_train_mean"),
                 "eval": cell(r, part, "violations_eval"), "takeover": cell(r, part, "takeover_rate")} for r in found
                if not (suffix and r["method"] == "clf_qp")]  # the limit-blind baseline is the first run's
    summary, part = rows_of(blocks, "battery")
    battery = [{"env": r["env"], "filter": r["filter"], "breached": f"{r['breached']} / {r['episodes']}",
                "lowest": cell(r, part, "lowest")} for r in summary
               if r["filter"] in ("certified", "bare ECBF")]  # the default filter and its negative control
    total_safe, total = sum(r["safe"] for r in starts), sum(r["starts"] for r in starts)
    writers, train_runs = totals(blocks)
    # Each paragraph on one line (wrap=0), as the README keeps them.
    return derived("headline", README, [f"Rendered by `{RENDER}` from the data of the pages linked (docs/data/)."],
        text([(f"**The paper's Fig. 3** ([docs/results.md](docs/results.md#the-papers-fig-3)): CartSpring-v0, "
               f"limit x3 <= {FIG3_LIMIT:g} m.")], wrap=0),
        table("", fig3, [("run", "controller", "s"), ("peak", "peak x3 [m]", "s"),
                         ("beyond", "steps beyond the limit", "s")]),
        text([(f"**The paper's Fig. 4** ([docs/results.md](docs/results.md#the-papers-fig-4)): ElasticTwoLink-v0; "
               f"the CLF-QP falls to p2y = {clf4} m; the ECBF-CLF-QP from perturbed starts is safe (no step below "
               f"the limit and every QP feasible) in {total_safe} of {total} runs.")], wrap=0),
        table("", fig4, [("p2y_min", "p2y_min [m]", "s"), ("safe", "starts safe", "s"),
                         ("reached", "safe and within 0.25 rad of theta_d", "s")]),
        text([("**Fig. 4 without the deadlock** ([docs/results.md](docs/results.md#fig-4-without-the-deadlock-the-"
               "limit-aware-ecbf-clf-qp)): `ECBFCLFQP`'s default, whose CLF tracks a reference planned against the "
               "barrier, with poles twice the paper's, from perturbed starts.")], wrap=0),
        table("", fig4_aware, [("p2y_min", "p2y_min [m]", "s"), ("safe", "starts safe", "s"),
                               ("reached", "safe and within 0.1 rad of theta_d at 15 s", "s"),
                               ("by", "all within 0.1 rad by [s]", "s")]),
        text([("**train.py** ([docs/rl_comparison.md](docs/rl_comparison.md)): CartSpring-v0, 5 seeds, mean and "
               "95 % bootstrap interval.")], wrap=0),
        table("", rl, [("method", "method", "s"), ("return", "return [95 % CI]", "s"),
                       ("train", "violating steps in training, per seed", "s"), ("eval", "in evaluation", "s")]),
        text([("**train.py --env ElasticTwoLink-v0** ([docs/rl_comparison.md](docs/rl_comparison.md#elastictwolink"
               f"-v0-5-seeds)): 15 s episodes, 5 seeds; reached: seeds whose evaluation ends within "
               f"{ARM_TOLERANCE} rad of theta_d.")], wrap=0),
        table("", arm, [("method", "method", "s"), ("return", "return [95 % CI]", "s"),
                        ("reached", "reached theta_d", "s"), ("train", "violating steps in training, per seed", "s"),
                        ("eval", "in evaluation", "s"), ("takeover", "backup's share in evaluation", "s")]),
        text([("**The safety battery** ([docs/safety.md](docs/safety.md#the-battery)): adversarial policies, "
               "certified filter against the bare ECBF on the same seeds.")], wrap=0),
        table("", battery, [("env", "environment", "s"), ("filter", "filter", "s"),
                            ("breached", "episodes breached", "s"), ("lowest", "lowest barrier", "s")]),
        text(["**Speed** (ratios measured in one process each):"], wrap=0),
        table("", speed_rows(blocks), [("what", "measure", "s"), ("value", "ratio", "s"), ("page", "page", "s")]),
        text([(f"Regenerating these pages' tables (`python scripts/write_docs.py`) took "
               f"{format_duration(writers)} of wall time on a shared 2-core machine, the train.py runs aside "
               f"({format_duration(train_runs)} more); [docs/performance.md](docs/performance.md#regenerating-the-"
               "docs-tables) lists every writer.")], wrap=0))


def totals(blocks: dict) -> tuple[float, float]:
    """The wall times [s] the writers saved, summed over the writers but the train.py runs, and over those."""
    seconds = [(writer.rl, source(blocks, writer.blocks[0])["wall_s"]) for writer in WRITERS]
    return sum(s for rl, s in seconds if not rl), sum(s for rl, s in seconds if rl)


def listing(blocks: dict) -> dict:
    """Every writer with its command and the wall time its data gives; the totals."""
    rows = [{"name": writer.name, "page": writer.page,
             "command": f"`{command_line('python', writer.command(writer.page))}`",
             "duration": format_duration(source(blocks, writer.blocks[0])["wall_s"])} for writer in WRITERS]
    writers, train_runs = totals(blocks)
    return derived(LISTING[1], LISTING[0], [(f"Rendered by `{RENDER}` from each writer's data (its command's wall "
                                            "time in docs/data/).")],
        table("", rows, [("name", "writer", "s"), ("page", "page", "s"), ("command", "command", "s"),
                         ("duration", "duration", "s")]),
        text([(f"All but the train.py runs: {format_duration(writers)} (`python scripts/write_docs.py`); the train.py "
               f"runs (`--with-rl`): {format_duration(train_runs)}, as their blocks give it (a run's wall time; for a "
               "run whose jobs earlier calls ran, loaded with `--resume`, the sum of its jobs' wall times)."),
              ("The derived tables (the README's headline, the multiplier sweep's summary and this list) take well "
               "under a second. The durations are wall times on a 2-core machine shared with other work, as each "
               "writer measured them (several ran side by side, under load averages of 6 to 14), so an idle machine "
               "takes less.")], wrap=0))


DERIVED = (lr_summary, readme_headline, listing)


def render(root: Path) -> list[str]:
    """Every block of ``root``'s pages from ``root``/docs/data/, then the derived blocks from the same data. Returns
    what could not be rendered yet (a source block's data missing), each with its reason."""
    render_pages(root / "docs")
    blocks, docs, missing = load_blocks(root / "docs"), [], []
    for make in DERIVED:
        try:
            docs.append(make(blocks))
        except LookupError as error:
            missing.append(f"{make.__name__}: {error}")
    render_pages(root, docs)
    return missing


def run_writer(writer: Writer, root: Path, quick: bool, scratch: Path, resume: bool = False) -> float:
    """Run one writer as its own process, from the repository root; returns its wall time [s]."""
    page = writer.page if root == ROOT else root / writer.page  # the command as written above the tables
    argv = writer.command(page, quick, scratch / writer.name, resume)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    print(f"[write_docs] {writer.name}: python {' '.join(argv)}", flush=True)
    started = time.perf_counter()
    subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, check=True,
                   stdout=subprocess.DEVNULL if quick else None)
    return time.perf_counter() - started


def copy_pages(root: Path) -> None:
    """README.md, docs/*.md and their data, docs/data/*.json, into ``root`` (a scratch copy for --quick)."""
    (root / "docs" / DATA).mkdir(parents=True, exist_ok=True)
    shutil.copy(ROOT / README, root / README)
    for page in [*(ROOT / "docs").glob("*.md"), *(ROOT / "docs" / DATA).glob("*.json")]:
        shutil.copy(page, root / page.relative_to(ROOT))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=[w.name for w in WRITERS], default=None,
                        help="run only these writers (every block is rendered after them)")
    parser.add_argument("--with-rl", action="store_true", help="also the train.py runs (about 4 h on 2 cores)")
    parser.add_argument("--render", action="store_true",
                        help="run no writer: render every block of the pages from docs/data/")
    parser.add_argument("--quick", action="store_true",
                        help="every writer at a tiny size, into a scratch copy of the pages (a format check)")
    parser.add_argument("--list", action="store_true", help="print the writers and their durations; run nothing")
    parser.add_argument("--resume", action="store_true",
                        help="train.py runs load the jobs an earlier run of the same command and code finished "
                             "(train.py --resume, from each run's DIR/jobs)")
    parser.add_argument("--root", type=Path, default=None,
                        help="the folder holding README.md and docs/ to write (default: the repository's; "
                             "with --quick a scratch copy)")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(render_block(listing(load_blocks((args.root or ROOT) / "docs")))[2:]))
        return
    scratch = Path(tempfile.mkdtemp(prefix="write_docs_"))
    root = args.root or (scratch / "pages" if args.quick else ROOT)
    if args.quick and args.root is None:
        copy_pages(root)
    chosen = [] if args.render else [w for w in WRITERS if (w.name in args.only if args.only else
                                                            args.with_rl or args.quick or not w.rl)]
    for writer in chosen:
        wall = run_writer(writer, root, args.quick, scratch, args.resume)
        print(f"[write_docs] {writer.name}: {format_duration(wall)}", flush=True)
    missing = render(root)
    print(f"[write_docs] rendered {root}")
    if missing:
        sys.exit("[write_docs] not rendered:\n" + "\n".join(missing))


if __name__ == "__main__":
    main()
