"""Measure the batched ECBF filter's cost per environment against the single-environment wrapper.

    python scripts/vector_filter_cost.py                          # 1 16 256 1024 envs, both environments
    python scripts/vector_filter_cost.py --n-envs 1 64 --repeats 20
    python scripts/vector_filter_cost.py --write-docs docs/performance.md   # also the table of docs/performance.md

For each environment id the states are the reset state perturbed at random and the nominal actions uniform over
twice the action box (so that a good share of them needs filtering). Prints, per number of environments, the
median wall time of one ``ECBFSafetyVectorWrapper.filter`` call divided by the number of environments, next to that
of one ``ECBFSafetyWrapper.filter`` call (the single wrapper, piqp) timed alternately with it, and their ratio.
Stepping the environments is not timed. Writes the rows to ``vector_filter_cost.json`` in ``--out``;
``--write-docs PAGE`` writes the same rows as a markdown table into PAGE's ``vector-filter-cost`` block.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents.report import command_line, format_table, table, write_block
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyVectorWrapper, ECBFSafetyWrapper

PAPER_POLES = {
    "CartSpring-v0": list(CART_SPRING_POLES),  # Sec. IV.A
    "ElasticTwoLink-v0": list(ELASTIC_TWO_LINK_POLES),  # Sec. IV.B
}


def perturbed(rng, x0: np.ndarray, count: int) -> np.ndarray:
    return x0 + rng.normal(0.0, 0.2, (count, x0.size))


def paired_costs(env_id: str, n_envs: int, repeats: int, rng) -> tuple[float, float]:
    """Median seconds per environment of one ``ECBFSafetyVectorWrapper.filter`` call over ``n_envs`` environments,
    and of one ``ECBFSafetyWrapper.filter`` call, timed alternately so that both see the same load on the machine."""
    envs = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="sync")
    batched = ECBFSafetyVectorWrapper(envs, poles=PAPER_POLES[env_id])
    batched.reset(seed=0)
    single = ECBFSafetyWrapper(gym.make(env_id), poles=PAPER_POLES[env_id])
    single.reset(seed=0)
    bases = [env.unwrapped for env in envs.unwrapped.envs]
    x0, high = single.unwrapped.state.copy(), envs.single_action_space.high
    batched_times, single_times = [], []
    single_calls = max(1, min(n_envs, 16))  # enough single calls per round to average over states and QP branches
    for _ in range(repeats):
        for base, x in zip(bases, perturbed(rng, x0, n_envs)):
            base.state = x
        actions = rng.uniform(-2.0, 2.0, (n_envs, *high.shape)) * high
        start = time.perf_counter()
        batched.filter(actions)
        batched_times.append((time.perf_counter() - start) / n_envs)
        for x, u in zip(perturbed(rng, x0, single_calls), actions):
            single.unwrapped.state = x
            start = time.perf_counter()
            single.filter(u)
            single_times.append(time.perf_counter() - start)
    envs.close()
    # Medians: on a shared machine a few calls are preempted, and a mean would measure the other jobs.
    return float(np.median(batched_times)), float(np.median(single_times))


COLUMNS = [("env", "environment", "s"), ("n_envs", "environments", "d"), ("batched_us", "batched [us/env]", ".2f"),
           ("single_us", "single wrapper [us]", ".2f"), ("ratio", "ratio", ".3f")]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 16, 256, 1024])
    parser.add_argument("--repeats", type=int, default=50, help="filter calls timed per configuration")
    parser.add_argument("--env-ids", nargs="+", default=list(PAPER_POLES))
    parser.add_argument("--out", type=Path, default=Path("results/vector_filter_cost"), help="output folder")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="also write the table as markdown into PAGE's vector-filter-cost block")
    started = time.perf_counter()
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    warnings.simplefilter("ignore")  # perturbed states may fail Corollary 2 or the QP: only time is measured here
    rows = []
    for env_id in args.env_ids:
        for n_envs in args.n_envs:
            repeats = max(5, args.repeats * 16 // max(n_envs, 16))
            batched, single = paired_costs(env_id, n_envs, repeats, rng)
            rows.append({"env": env_id, "n_envs": n_envs, "repeats": repeats, "batched_us": 1e6 * batched,
                         "single_us": 1e6 * single, "ratio": batched / single})
            print(format_table(rows[-1:], COLUMNS).splitlines()[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "vector_filter_cost.json").write_text(json.dumps(rows, indent=2))
    if args.write_docs is not None:
        write_block(args.write_docs, "vector-filter-cost", [table("", rows, COLUMNS), (
            "Medians over the timed calls; ratio: the batched filter's cost per environment over the single "
            "wrapper's per call, timed alternately on the same states.")],
            command_line("python scripts/vector_filter_cost.py", sys.argv[1:] if argv is None else argv),
            time.perf_counter() - started)
    return rows


if __name__ == "__main__":
    main()
