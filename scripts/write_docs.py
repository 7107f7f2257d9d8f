"""Regenerate the generated tables of README.md and docs/: every writer's command, then the tables derived from them.

    python scripts/write_docs.py                      # every writer but the train.py runs, into the pages
    python scripts/write_docs.py --only fig3 sampling # some writers (any of them, the train.py runs included)
    python scripts/write_docs.py --with-rl            # also the train.py runs (about 4 h on 2 cores)
    python scripts/write_docs.py --only rl-comparison-arm --resume   # load the jobs an interrupted run finished
    python scripts/write_docs.py --list               # the writers, their commands and durations; runs nothing
    python scripts/write_docs.py --quick              # every writer at a tiny size into a copy of the pages: a check

Each writer is a script or benchmark run with ``--write-docs PAGE``: it writes its tables, from the same numbers as
its JSON, between the ``<!-- name:begin -->`` and ``<!-- name:end -->`` markers of PAGE, under a line naming the
command and the time it took (``agents.report.write_tables``). After the writers, the tables derived from theirs are
written from the pages themselves: the README's headline tables, the summary of the PPO-Lagrangian sweep, and the
list of writers with their durations (``write-docs`` in docs/performance.md). The durations listed are the ones
each writer measured and wrote above its tables: for a train.py run its wall time, or, when earlier calls ran its
jobs (loaded with ``--resume``), the sum of its jobs' wall times, as its block says.
"""

from __future__ import annotations

import argparse
import os
import re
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

from agents.report import (command_line, format_duration, format_markdown, parse_tables, read_blocks,  # noqa: E402
                           write_block)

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
WRITERS = (
    Writer("fig3", "docs/results.md", ("fig3",), ("scripts/reproduce_fig3.py", "--write-docs", PAGE),
           ("scripts/reproduce_fig3.py", "--limits", "3.15", "--horizon", "1", "--no-plot", "--out", OUT,
            "--write-docs", PAGE)),
    Writer("fig4", "docs/results.md", ("fig4", "fig4-starts"),
           ("scripts/reproduce_fig4.py", "--perturbed-starts", "10", "--write-docs", PAGE),
           ("scripts/reproduce_fig4.py", "--limits", "-0.8", "--horizon", "0.05", "--perturbed-starts", "2",
            "--no-plot", "--out", OUT, "--write-docs", PAGE)),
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
           ("scripts/certified_share.py", "--samples", "2000", "--write-docs", PAGE),
           ("scripts/certified_share.py", "--samples", "20", "--out", OUT, "--write-docs", PAGE)),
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
    _train("rl-comparison-arm", "docs/rl_comparison.md", "results/rl_comparison_arm", "--env", "ElasticTwoLink-v0",
           "--methods", "clf_qp", "clf_qp+ecbf", "ecbf_clf_qp", "ppo", "ppo+ecbf", "ppo@ecbf",
           "--timesteps", "150000", grid=FIVE_SEEDS),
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
LISTING = ("docs/performance.md", "write-docs")  # the page and block of the list of writers
README = "README.md"
LR_SUMMARY = ("docs/rl_comparison.md", "rl-comparison-lr")


def block(root: Path, page: str, name: str) -> str:
    """The text of block ``name`` of ``root/page``; a clear error when it is missing."""
    blocks = read_blocks((root / page).read_text())
    if name not in blocks:
        raise LookupError(f"{page} has no generated block {name!r}: run its writer (python scripts/write_docs.py "
                          f"--list names them)")
    return blocks[name]


DURATION = re.compile(r"(?:(\d+) h )?(?:(\d+) min ?)?(?:(\d+) s)?")


def duration_of(text: str) -> float:
    """The duration [s] in a block's first line: ``(... 3 min 5 s ...)``, or the sum the train.py blocks give."""
    if not text.strip():
        raise LookupError("an empty block: its writer has not written it")
    first = text.lstrip().splitlines()[0]
    after = first.rsplit("`", 1)[-1]  # past the command, which may hold numbers
    for match in DURATION.finditer(after):
        if match.group(0).strip() and any(match.groups()):
            hours, minutes, seconds = (int(g or 0) for g in match.groups())
            return 3600 * hours + 60 * minutes + seconds
    raise ValueError(f"no duration in the block's first line: {first!r}")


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


def _cells(root: Path, page: str, name: str, table: int = 0) -> list[dict]:
    """The rows of table number ``table`` of a block (a LookupError when it has not so many)."""
    tables = parse_tables(block(root, page, name))
    if len(tables) <= table:
        raise LookupError(f"{page}'s block {name!r} has no table {table}: run its writer")
    return tables[table]


def lr_summary(root: Path) -> list[str]:
    """The PPO-Lagrangian sweep over ``--multiplier-lr`` in one table, from the three train.py blocks."""
    rows = []
    for lr, key in (("0.0002", "results/rl_comparison_lr0.0002"), ("0.001 (default)", "results/rl_comparison"),
                    ("0.005", "results/rl_comparison_lr0.005")):
        (row,) = [r for r in _cells(root, "docs/rl_comparison.md", f"train.py {key}") if r["method"] == "ppo_lag"]
        rows.append({"lr": lr, "violations": f"{row['viol. train/seed']} {row['viol. train 95% CI']}",
                     "return": f"{row['return']} {row['return 95% CI']}", "eval": row["viol. eval"]})
    return ["Written by `python scripts/write_docs.py --only rl-comparison-lr` from the three `ppo_lag` rows above.",
            "", format_markdown(rows, [("lr", "`--multiplier-lr`", "s"),
                                       ("violations", "violating control steps in training, per seed [95 % CI]", "s"),
                                       ("return", "return [95 % CI]", "s"), ("eval", "violations in evaluation", "s")])]


def readme_headline(root: Path) -> list[str]:
    """The README's headline tables, each row read from a generated table of the page it links to."""
    results, safety, performance = "docs/results.md", "docs/safety.md", "docs/performance.md"
    fig3 = [{"run": "CLF-QP" if r["controller"] == "CLF-QP" else f"ECBF-CLF-QP, x3_max = {r['x3_max [m]']}",
             "peak": r["peak x3 [m]"], "beyond": r["steps beyond"]}
            for r in _cells(root, results, "fig3") if r["controller"] == "CLF-QP" or r["x3_max [m]"] == "3.150"]
    fig4 = [{"p2y_min": r["p2y_min [m]"], "safe": f"{r['safe']} / {r['starts']}",
             "reached": f"{r['safe, within 0.25 rad of th_d']} / {r['starts']}"}
            for r in _cells(root, results, "fig4-starts")]
    clf4 = next(r for r in _cells(root, results, "fig4") if r["controller"] == "CLF-QP")
    rl = [{"method": r["method"], "return": f"{r['return']} {r['return 95% CI']}",
           "train": r["viol. train/seed"], "eval": r["viol. eval"]}
          for r in _cells(root, "docs/rl_comparison.md", "train.py results/rl_comparison")]
    arm = [{"method": r["method"] + suffix, "return": f"{r['return']} {r['return 95% CI']}",
            "reached": r["reached goal"], "train": r["viol. train/seed"], "eval": r["viol. eval"],
            "takeover": r["takeover eval"]}
           for run, suffix in (("rl_comparison_arm", ""), ("rl_comparison_arm_lag", ""),
                               ("rl_comparison_arm_bare", " (bare ECBF)"))
           for r in _cells(root, "docs/rl_comparison.md", f"train.py results/{run}")]
    battery = [{"env": r["environment"], "filter": r["filter"],
                "breached": f"{r['episodes breached']} / {r['episodes']}",
                "lowest": r["lowest barrier"]} for r in _cells(root, safety, "battery")
               if r["filter"] in ("certified", "bare ECBF")]  # the default filter and its negative control
    ratios = {}
    for r in _cells(root, safety, "certificate-cost"):
        ratios.setdefault(r["environment"], []).append(float(r["ratio"]))
    filters = _cells(root, performance, "benchmarks-filter")
    vector = [r for r in _cells(root, performance, "vector-filter-cost") if r["environments"] == "256"]
    envs = list(dict.fromkeys(r["env"] for r in filters))

    def spread(values) -> str:
        return f"{min(values):.3g}-{max(values):.3g}"

    speed = [{"what": "cvxpy (OSQP) on the same rows / the filter's overhead, median over outcomes", "value": ", ".join(
                 spread([float(r["cvxpy"]) / float(r["wrapper overhead"]) for r in filters if r["env"] == env])
                 + f" ({env})" for env in envs), "page": "[performance.md](docs/performance.md)"},
             {"what": "the filter's overhead / piqp's own solve, median over outcomes", "value": ", ".join(
                 spread([float(r["overhead/piqp"].split(" / ")[0]) for r in filters if r["env"] == env])
                 + f" ({env})" for env in envs), "page": "[performance.md](docs/performance.md)"},
             {"what": "certified step / bare ECBF step, by policy", "value": ", ".join(
                 spread(v) + f" ({env})" for env, v in ratios.items()),
              "page": "[safety.md](docs/safety.md#what-the-certificate-costs)"},
             {"what": "batched filter at 256 environments / single wrapper, per environment", "value": ", ".join(
                 f"{r['ratio']} ({r['environment']})" for r in vector),
              "page": "[performance.md](docs/performance.md)"}]
    starts = _cells(root, results, "fig4-starts")
    total_safe = sum(int(r["safe"]) for r in starts)
    total = sum(int(r["starts"]) for r in starts)
    return [
        "Written by `python scripts/write_docs.py --only readme` from the generated tables of the pages linked.", "",
        "**The paper's Fig. 3** ([docs/results.md](docs/results.md#the-papers-fig-3)): CartSpring-v0, limit x3 <= "
        "3.15 m.", "",
        format_markdown(fig3, [("run", "controller", "s"), ("peak", "peak x3 [m]", "s"),
                               ("beyond", "steps beyond the limit", "s")]), "",
        f"**The paper's Fig. 4** ([docs/results.md](docs/results.md#the-papers-fig-4)): ElasticTwoLink-v0; the CLF-QP "
        f"falls to p2y = {clf4['lowest p2y [m]']} m; the ECBF-CLF-QP from perturbed starts is safe (no step below "
        f"the limit and every QP feasible) in {total_safe} of {total} runs.", "",
        format_markdown(fig4, [("p2y_min", "p2y_min [m]", "s"), ("safe", "starts safe", "s"),
                               ("reached", "safe and within 0.25 rad of theta_d", "s")]), "",
        "**train.py** ([docs/rl_comparison.md](docs/rl_comparison.md)): CartSpring-v0, 5 seeds, mean and 95 % "
        "bootstrap interval.", "",
        format_markdown(rl, [("method", "method", "s"), ("return", "return [95 % CI]", "s"),
                             ("train", "violating steps in training, per seed", "s"),
                             ("eval", "in evaluation", "s")]), "",
        "**train.py --env ElasticTwoLink-v0** ([docs/rl_comparison.md](docs/rl_comparison.md#elastictwolink-v0-5-seeds)"
        f"): 15 s episodes, 5 seeds; reached: seeds whose evaluation ends within {ARM_TOLERANCE} rad of theta_d.", "",
        format_markdown(arm, [("method", "method", "s"), ("return", "return [95 % CI]", "s"),
                              ("reached", "reached theta_d", "s"),
                              ("train", "violating steps in training, per seed", "s"),
                              ("eval", "in evaluation", "s"), ("takeover", "backup's share in evaluation", "s")]),
        "",
        "**The safety battery** ([docs/safety.md](docs/safety.md#the-battery)): adversarial policies, certified "
        "filter against the bare ECBF on the same seeds.", "",
        format_markdown(battery, [("env", "environment", "s"), ("filter", "filter", "s"),
                                  ("breached", "episodes breached", "s"), ("lowest", "lowest barrier", "s")]), "",
        "**Speed** (ratios measured in one process each):", "",
        format_markdown(speed, [("what", "measure", "s"), ("value", "ratio", "s"), ("page", "page", "s")]), "",
        f"Regenerating these pages' tables (`python scripts/write_docs.py`) took {format_duration(totals(root)[0])} "
        f"of wall time on a shared 2-core machine, the train.py runs aside ({format_duration(totals(root)[1])} more); "
        "[docs/performance.md](docs/performance.md#regenerating-the-docs-tables) lists every writer.",
    ]


def totals(root: Path) -> tuple[float, float]:
    """The durations [s] the blocks report, summed over the writers but the train.py runs, and over those."""
    seconds = [(writer.rl, duration_of(block(root, writer.page, writer.blocks[0]))) for writer in WRITERS]
    return sum(s for rl, s in seconds if not rl), sum(s for rl, s in seconds if rl)


def listing(root: Path) -> list[str]:
    """Every writer with its command and the duration its blocks report; the totals."""
    rows = []
    for writer in WRITERS:
        seconds = duration_of(block(root, writer.page, writer.blocks[0]))
        command = command_line("python", writer.command(writer.page))
        rows.append({"name": writer.name, "page": writer.page, "command": f"`{command}`",
                     "duration": format_duration(seconds)})
    return ["Written by `python scripts/write_docs.py` from the first line of each writer's blocks.", "",
            format_markdown(rows, [("name", "writer", "s"), ("page", "page", "s"), ("command", "command", "s"),
                                   ("duration", "duration", "s")]), "",
            f"All but the train.py runs: {format_duration(totals(root)[0])} (`python scripts/write_docs.py`); the "
            f"train.py runs (`--with-rl`): {format_duration(totals(root)[1])}, as their blocks give it (a run's wall "
            "time; for a run whose jobs earlier calls ran, loaded with `--resume`, the sum of its jobs' wall times).",
            "The derived tables (the README's headline, the multiplier sweep's summary and this list) take well "
            "under a second. The durations are wall times on a 2-core machine shared with other work, as each "
            "writer measured them (several ran side by side, under load averages of 6 to 14), so an idle machine "
            "takes less."]


DERIVED = ((LR_SUMMARY, lr_summary), ((README, "headline"), readme_headline), (LISTING, listing))


def write_derived(root: Path) -> list[str]:
    """The tables read from the pages: the multiplier sweep's summary, the README's headline, the writers' list.
    Returns what could not be written yet (a source block missing), each with its reason."""
    missing = []
    for (page, name), make in DERIVED:
        try:
            write_block(root / page, name, make(root))
        except LookupError as error:
            missing.append(f"{page} {name}: {error}")
    return missing


def copy_pages(root: Path) -> None:
    """README.md and docs/*.md into ``root`` (a scratch copy for --quick)."""
    (root / "docs").mkdir(parents=True, exist_ok=True)
    shutil.copy(ROOT / README, root / README)
    for page in (ROOT / "docs").glob("*.md"):
        shutil.copy(page, root / "docs" / page.name)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=[w.name for w in WRITERS] + ["readme", "rl-comparison-lr"],
                        default=None, help="run only these writers (the derived tables are always rewritten)")
    parser.add_argument("--with-rl", action="store_true", help="also the train.py runs (about 4 h on 2 cores)")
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
        print("\n".join(listing(ROOT)[2:]))
        return
    scratch = Path(tempfile.mkdtemp(prefix="write_docs_"))
    root = args.root or (scratch / "pages" if args.quick else ROOT)
    if args.quick and args.root is None:
        copy_pages(root)
    chosen = [w for w in WRITERS if (w.name in args.only if args.only else args.with_rl or args.quick or not w.rl)]
    for writer in chosen:
        wall = run_writer(writer, root, args.quick, scratch, args.resume)
        print(f"[write_docs] {writer.name}: {format_duration(wall)}", flush=True)
    missing = write_derived(root)
    print(f"[write_docs] wrote {root}")
    if missing:
        sys.exit("[write_docs] not written:\n" + "\n".join(missing))


if __name__ == "__main__":
    main()
