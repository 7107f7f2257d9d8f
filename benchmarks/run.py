"""Run the benchmark suite: print its tables and optionally write them as JSON.

    python -m benchmarks                      # the full run (3 to 15 minutes on a shared 2-core machine)
    python -m benchmarks --quick --out DIR    # a short version; DIR/benchmarks.json
    python benchmarks/run.py --sections filter env
    python -m benchmarks --sections filter env growth ppo stability --write-docs docs/performance.md

Sections: ``filter`` (filter cost per step against cvxpy and piqp), ``env`` (environment step against Gymnasium's
classic control), ``growth`` (barriers, relative degree, number of environments), ``ppo`` (training wall time with
and without the filter), ``stability`` (a long filtered run's time and memory) and ``portability`` (the
filter on Sync and Async vector envs, unpickling a filtered environment, import times). Every figure is a ratio to a
baseline measured in the same process; times are medians and 99th percentiles. ``--write-docs PAGE`` writes each
section's tables as markdown into PAGE's block for it (``benchmarks-SECTION``; the certificate's:
``certificate-cost``), from the same numbers as ``benchmarks.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.report import command_line, format_table, table, write_block  # noqa: E402

__all__ = ["FULL", "QUICK", "SECTIONS", "Sizes", "main", "run"]


@dataclass(frozen=True)
class Sizes:
    """How much each section measures."""

    filter_samples: int  # (state, action) samples per environment and outcome
    filter_rollout_steps: int  # steps per rollout that collects the states
    env_samples: int  # timed steps per environment
    barrier_counts: tuple
    barrier_steps: int
    n_carts: tuple
    relative_degree_steps: int
    n_envs: tuple
    n_envs_env_steps: int  # environment steps per N (rounds = this / N, at least n_envs_min_rounds)
    n_envs_min_rounds: int
    ppo_timesteps: int
    ppo_profile_agent_steps: int
    stability_steps: int
    ppo_kwargs: dict | None = None
    ppo_repeats: int = 2  # training runs per arm, in the order U F F U (benchmarks.ppo_cost)
    placement_n_envs: tuple = (4, 16, 64)  # vector sizes for the filter's placement on Sync / Async vector envs
    placement_steps: int = 300  # timed vector steps per size and placement
    import_repeats: int = 5  # fresh processes per import (and per unpickling) timed
    certificate_steps: tuple = (4000, 2000)  # certified and bare steps per policy (CartSpring-v0, ElasticTwoLink-v0)
    certificate_batch: int = 256  # vector size of the batched certified filter
    certificate_compile_envs: tuple = ("CartSpring-v0", "ElasticTwoLink-v0")  # built in fresh processes
    unpickle_envs: tuple = ("CartSpring-v0", "ElasticTwoLink-v0")  # filtered environments loaded in fresh processes


FULL = Sizes(500, 2000, 20000, tuple(range(1, 9)), 2000, tuple(range(1, 9)), 3000, (1, 4, 16, 64, 256, 1024), 8192,
             5, 20000, 500, 1_000_000)
QUICK = Sizes(100, 1000, 5000, (1, 2, 4, 8), 600, (1, 3, 5, 8), 1000, (1, 16, 256, 1024), 2048, 3, 4096, 100, 20000,
              ppo_repeats=1, placement_steps=100, import_repeats=3)
SECTIONS = ("filter", "certificate", "env", "growth", "ppo", "stability", "portability")


def machine() -> dict:
    """What the numbers were measured on."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu": cpu, "python": platform.python_version(), "platform": platform.platform(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def _progress(section: str, started: float) -> None:
    print(f"[benchmarks] {section} (after {time.perf_counter() - started:.0f} s)", file=sys.stderr, flush=True)


def run(sizes: Sizes, sections=SECTIONS) -> dict:
    """Every requested section, as a JSON-ready dict keyed by section."""
    results = {"machine": machine(), "sizes": asdict(sizes)}
    started = time.perf_counter()
    if "filter" in sections:
        _progress("filter", started)
        from benchmarks.filter_cost import filter_cost

        results["filter"] = filter_cost(n_samples=sizes.filter_samples, rollout_steps=sizes.filter_rollout_steps)
    if "certificate" in sections:
        _progress("certificate", started)
        from benchmarks.certificate_cost import certificate_cost, compile_times, robust_cost, rollout_step_times

        results["certificate"] = certificate_cost(n_steps=sizes.certificate_steps, batch_envs=sizes.certificate_batch)
        results["certificate"]["compile"] = compile_times(sizes.certificate_compile_envs)
        results["certificate"]["rollout_step"] = rollout_step_times()
        results["certificate"]["robust"] = robust_cost(sizes.certificate_steps[0])
    if "env" in sections:
        _progress("env", started)
        from benchmarks.env_step import env_step_cost, profile_env_step

        results["env"] = env_step_cost(n_samples=sizes.env_samples)
        results["env"]["profiles"] = {env_id: profile_env_step(env_id, n_steps=sizes.env_samples)
                                      for env_id in ("CartSpring-v0", "ElasticTwoLink-v0")}
    if "growth" in sections:
        _progress("growth", started)
        from benchmarks.growth import barrier_count_cost, n_envs_cost, relative_degree_cost

        results["growth"] = {
            "barriers": barrier_count_cost(sizes.barrier_counts, sizes.barrier_steps),
            "relative_degree": relative_degree_cost(sizes.n_carts, sizes.relative_degree_steps),
            "n_envs": n_envs_cost(sizes.n_envs, sizes.n_envs_env_steps, sizes.n_envs_min_rounds,
                                  pool_steps=sizes.filter_rollout_steps),
        }
    if "ppo" in sections:
        _progress("ppo", started)
        from benchmarks.ppo_cost import ppo_cost, profile_filtered_step

        results["ppo"] = ppo_cost(sizes.ppo_timesteps, ppo_kwargs=sizes.ppo_kwargs,
                                  env_agent_steps=sizes.ppo_profile_agent_steps, repeats=sizes.ppo_repeats)
        results["ppo"]["profile"] = profile_filtered_step(sizes.ppo_profile_agent_steps)
    if "stability" in sections:
        _progress("stability", started)
        from benchmarks.stability import stability

        results["stability"] = stability(sizes.stability_steps)
    if "portability" in sections:
        _progress("portability", started)
        from benchmarks.portability import import_times, unpickle_cost, vector_filter_placement

        results["portability"] = {
            "placement": vector_filter_placement(sizes.placement_n_envs, sizes.placement_steps),
            "imports": import_times(repeats=sizes.import_repeats),
            "unpickle": unpickle_cost(sizes.unpickle_envs, repeats=sizes.import_repeats),
        }
    results["wall_s"] = time.perf_counter() - started
    results["machine"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return results


PAIR = "{median:.2f} / {p99:.2f}"  # the format of a {median, p99} ratio: 'median / p99'
RUNS = {"join": " / ", "format": {"join": " ", "format": ".1f"}}  # [unfiltered runs, filtered runs] [s]


def _profile_table(profile: dict, top: int = 10) -> tuple:
    rows = [{**f, "per_call_us": 1e6 * f["tottime_s"] / max(f["calls"], 1)} for f in profile["functions"][:top]]
    return rows, [("function", "function", "s"), ("calls", "calls", "d"),
                  ("per_call_us", "own time/call [us]", ".2f"), ("share", "share", ".2f")]


def section_tables(results: dict) -> dict[str, list[tuple[str, list, list, bool]]]:
    """Each section's tables as (title, rows, columns, for the docs), columns as in :func:`agents.report.format_table`;
    the profiles are printed, not written into the docs."""
    out = {}
    if "filter" in results:
        out["filter"] = [("Filter cost per step [us, median]; ratios median / p99", results["filter"]["rows"], [
            ("env", "env", "s"), ("outcome", "outcome", "s"), ("bare_median_us", "bare step", ".1f"),
            ("overhead_median_us", "wrapper overhead", ".1f"), ("overhead_p99_us", "p99", ".0f"),
            ("cvxpy_median_us", "cvxpy", ".1f"), ("piqp_median_us", "piqp floor", ".1f"),
            ("overhead_vs_cvxpy", "overhead/cvxpy", PAIR), ("overhead_vs_piqp", "overhead/piqp", PAIR),
            ("overhead_vs_bare", "overhead/bare", PAIR),
        ], True)]
    if "env" in results:
        rows = [{**row, "ok": "yes" if row["meets_target"] else "NO"}
                for row in results["env"]["rows"]]
        out["env"] = [("Environment step [us, median]; ratio median / p99; target <= 2x", rows, [
            ("env", "env", "s"), ("baseline", "baseline", "s"), ("stack", "stack", "s"),
            ("env_median_us", "env", ".1f"), ("baseline_median_us", "baseline", ".1f"),
            ("ratio", "ratio", PAIR), ("ok", "meets", "s"),
        ], True)]
        for env_id, profile in results["env"]["profiles"].items():
            out["env"].append((f"{env_id} step profile (unwrapped, cProfile own time)", *_profile_table(profile),
                               False))
    if "growth" in results:
        growth = results["growth"]
        out["growth"] = [("Filter overhead against the number of barriers (CartSpring-v0)",
                          growth["barriers"]["rows"], [
            ("barriers", "barriers", "d"), ("added", "added", "s"), ("overhead_median_us", "overhead [us]", ".1f"),
            ("overhead_vs_first", "vs 1 barrier", PAIR), ("overhead_vs_bare", "vs bare step", PAIR),
            ("solved_share", "QP share", ".2f"),
        ], True)]
        out["growth"].append(("Relative degree (CartSpring-v0, n_carts carts): cost and accuracy",
                              growth["relative_degree"]["rows"], [
            ("relative_degree", "r", "d"), ("overhead_median_us", "overhead [us]", ".1f"),
            ("overhead_vs_first", "vs r=2", PAIR), ("place_gain_error", "K err place", ".1e"),
            ("np_poly_gain_error", "K err np.poly", ".1e"), ("ecbf_gain_error", "K err ECBF", ".1e"),
            ("pole_error", "pole err", ".1e"), ("pole_error_exact_gains", "pole err exact K", ".1e"),
            ("worst_ecbf_residual", "worst residual", ".1e"), ("largest_b", "max |b|", ".2e"),
            ("infeasible_share", "infeasible", ".2f"), ("min_barrier", "min B [m]", ".3f"),
        ], True))
        columns = [("n_envs", "N", "d"), ("bare_per_env_us", "bare/env", ".1f"),
                   ("wrapped_per_env_us", "wrapped/env", ".1f"), ("wrapped_vs_bare", "wrapped/bare", PAIR),
                   ("loop_filter_per_env_us", "filter loop/env", ".1f"), ("loop_filter_vs_first", "loop vs N=1", PAIR)]
        for name in growth["n_envs"]["batch_columns"]:
            columns += [(f"{name}_per_env_us", f"{name}/env", ".2f"), (f"loop_vs_{name}", f"loop/{name}", PAIR)]
        out["growth"].append(("Number of environments (CartSpring-v0), time per environment [us, median]",
                              growth["n_envs"]["rows"], columns, True))
    if "ppo" in results:
        ppo = results["ppo"]
        ppo_row = {**ppo, "runs": [ppo["unfiltered_runs_s"], ppo["filtered_runs_s"]]}
        out["ppo"] = [("PPO training wall time (CartSpring-v0, train.py settings)", [ppo_row], [
            ("timesteps", "agent steps", "d"), ("unfiltered_s", "unfiltered [s]", ".1f"),
            ("filtered_s", "filtered [s]", ".1f"), ("runs", "runs U / F [s]", RUNS), ("ratio", "ratio", ".2f"),
            ("target", "target", ".2f"),
            ("intervention_rate", "interventions", ".3f"), ("torch_threads", "torch threads", "d"),
            ("agent_step_unfiltered_us", "env/agent step [us]", ".0f"),
            ("agent_step_filtered_us", "filtered env/agent step [us]", ".0f"), ("agent_step_ratio", "env ratio", PAIR),
        ], True), ("Where the filtered training step spends its time (cProfile, cumulative)",
                   ppo["profile"]["parts"]["parts"], [("part", "part", "s"), ("cumtime_s", "time [s]", ".3f"),
                                                      ("share", "share", ".2f")], False),
            ("... and its most expensive functions (own time)", *_profile_table(ppo["profile"]["top"]), False)]
    if "stability" in results:
        s = results["stability"]
        row = {**s, "first": s["first_tenth"]["median_us"], "last": s["last_tenth"]["median_us"],
               "rss_mb": s["rss_growth_bytes"] / 2**20}
        out["stability"] = [("Long filtered run (CartSpring-v0, random policy)", [row], [
            ("n_steps", "steps", "d"), ("first", "first tenth [us]", ".1f"), ("last", "last tenth [us]", ".1f"),
            ("last_vs_first", "last/first", PAIR), ("rss_mb", "RSS growth [MiB]", ".2f"),
            ("rss_growth_per_step_bytes", "RSS B/step", ".3f"), ("traced_steps", "traced steps", "d"),
            ("traced_growth_per_step_bytes", "traced B/step", ".3f"),
        ], True)]
    if "certificate" in results:
        out["certificate"] = certificate_tables(results["certificate"])
    if "portability" in results:
        out["portability"] = portability_tables(results["portability"])
    return out


def tables(results: dict) -> str:
    """The results as plain-text tables, one per section."""
    return "\n\n".join(f"{title}\n{format_table(rows, columns)}" for section in section_tables(results).values()
                        for title, rows, columns, _ in section)


def certificate_tables(certificate: dict) -> list[tuple]:
    """The certificate section's tables: certified step over the bare ECBF's step, batching, first use."""
    rows = [{**row, "certified_us": row["certified"]["mean_us"], "bare_us": row["bare"]["mean_us"],
             "p99_us": row["certified"]["p99_us"]} for row in certificate["policies"]]
    steps = ("The certified filter's step against the bare ECBF's (default wrapper vs backup=None, CPU time per "
             "step, mean)", rows, [
                 ("env", "environment", "s"), ("policy", "policy", "s"), ("takeover_rate", "takeovers", ".3f"),
                 ("bare_us", "bare [us]", ".1f"), ("certified_us", "certified [us]", ".1f"),
                 ("p99_us", "certified p99 [us]", ".0f"), ("ratio_mean", "ratio", ".2f")], True)
    batch = [{**row, "batched_us": 1e6 * row["batched_per_env_s"], "single_us": 1e6 * row["single_filter_s"],
              "unfiltered_us": 1e6 * row["unfiltered_per_env_s"]} for row in certificate["batch"]]
    batched = ("Certified, batched: filter cost per environment against the single certified wrapper's", batch, [
        ("env", "environment", "s"), ("n_envs", "N", "d"), ("unfiltered_us", "unfiltered [us/env]", ".1f"),
        ("batched_us", "batched step [us/env]", ".1f"), ("single_us", "single filter [us]", ".1f"),
        ("ratio_to_single", "filter cost ratio", ".3f")], True)
    compile_row = [{"cold": certificate["compile"]["cold cache"], "warm": certificate["compile"]["warm cache"]}]
    first = ("First use in a fresh process: the default certified wrappers built and reset [s]", compile_row,
             [("cold", "empty cache (compiles)", ".1f"), ("warm", "numba's cache on disk", ".1f")], True)
    rollout = ("One step of the backup rollout [us]: the environment's numpy integrator against the numba one",
               certificate["rollout_step"], [
                   ("env", "environment", "s"), ("numpy_us", "numpy (transition)", ".2f"),
                   ("compiled_call_us", "numba, one call", ".2f"), ("in_rollout_us", "numba, in the rollout", ".3f"),
                   ("speedup", "speed-up", ".0f")], True)
    tables = [steps, batched, first, rollout]
    if "robust" in certificate:
        tables.append(("The robust certificate's step (CartSpring-v0, model_error=F, on the model) against the nominal "
                       "certified step and the bare ECBF's [us, CPU time per step, mean]", certificate["robust"], [
                           ("model_error", "F", ".2f"), ("policy", "policy", "s"),
                           ("takeover_rate", "takeovers", ".3f"), ("bare_us", "bare", ".1f"),
                           ("nominal_us", "nominal certified", ".1f"), ("robust_us", "robust", ".1f"),
                           ("robust_p99_us", "robust p99", ".0f"), ("vs_nominal", "robust / nominal", ".2f"),
                           ("vs_bare", "robust / bare", ".2f")], True))
    return tables


def portability_tables(portability: dict) -> list[tuple]:
    """The portability section's three tables (written into docs/portability.md)."""
    placement = ("Filter placement on vector envs (CartSpring-v0, forces over [-8, 8] N), wall time per environment "
                 "[us, median]", portability["placement"]["rows"], [
                     ("n_envs", "N", "d"), ("mode", "vector env", "s"), ("placement", "filter", "s"),
                     ("bare_per_env_us", "unfiltered", ".1f"), ("filtered_per_env_us", "filtered", ".1f"),
                     ("filtered_p99_us", "p99", ".0f"), ("filter_per_env_us", "filter cost", ".1f"),
                     ("filtered_vs_bare", "filtered/unfiltered", PAIR), ("filter_vs_sync", "cost vs sync", ".2f"),
                 ], True)
    imports = (f"Import time in a fresh process [s, median of {portability['imports']['repeats']}]; ratio to "
               f"{portability['imports']['baseline']}", portability["imports"]["rows"], [
                   ("module", "import", "s"), ("median_s", "median [s]", ".3f"), ("max_s", "max [s]", ".3f"),
                   ("vs_baseline", "ratio", ".2f")], True)
    unpickle = ("Loading a pickled filtered environment in a fresh process [s]; ratio to building it there",
                portability["unpickle"]["rows"], [
                    ("env", "env", "s"), ("pickle_bytes", "bytes", "d"), ("first_load_s", "first load", ".4f"),
                    ("second_load_s", "second load", ".4f"), ("build_s", "build", ".3f"),
                    ("first_vs_build", "first/build", ".3f"), ("second_vs_build", "second/build", ".4f")], True)
    return [placement, imports, unpickle]


DOC_BLOCKS = {"certificate": "certificate-cost"}  # a section's block name in the docs; otherwise benchmarks-SECTION


def write_docs(page: Path, command: str, results: dict) -> list[str]:
    """Each section's tables into ``page``'s block for it (``benchmarks-SECTION``; the certificate's
    ``certificate-cost``; each block's document in the page's data/), under the command and the machine; returns
    the blocks' names."""
    machine = results["machine"]
    load = (machine.get("load_average_end") or [float("nan")])[0]
    names = []
    for section, section_list in section_tables(results).items():
        name = DOC_BLOCKS.get(section, f"benchmarks-{section}")
        write_block(page, name, [*(table(title, rows, columns) for title, rows, columns, docs in section_list if docs),
                                 f"{machine['cpu']}, Python {machine['python']}; load average {load:.1f} at the end. "
                                 "Read the ratios: each is against a baseline timed in the same process."],
                    command, results["wall_s"])
        names.append(name)
    return names


def _finite_or_null(value):
    """``value`` with every NaN or infinity replaced by None, so that the file is strict JSON."""
    if isinstance(value, dict):
        return {key: _finite_or_null(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a short version of every section")
    parser.add_argument("--out", type=Path, default=None, help="write DIR/benchmarks.json")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="sections to run")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="write each section's tables, as markdown, into PAGE's block for it "
                             "(benchmarks-SECTION; the certificate's: certificate-cost)")
    args = parser.parse_args(argv)
    results = run(QUICK if args.quick else FULL, args.sections)
    results["command"] = command_line("python -m benchmarks", sys.argv[1:] if argv is None else argv)
    print(tables(results))
    if args.write_docs is not None:
        write_docs(args.write_docs, results["command"], results)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "benchmarks.json"
        path.write_text(json.dumps(_finite_or_null(results), indent=2, allow_nan=False))
        print(f"\nwrote {path}")
    return results


if __name__ == "__main__":
    main()
