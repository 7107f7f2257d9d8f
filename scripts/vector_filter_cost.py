"""Measure the batched ECBF filter's cost per environment against the single-environment wrapper.

    python scripts/vector_filter_cost.py                          # 1 16 256 1024 envs, both environments
    python scripts/vector_filter_cost.py --n-envs 1 64 --repeats 20

For each environment id the states are the reset state perturbed at random and the nominal actions uniform over
twice the action box (so that a good share of them needs filtering). Prints, per number of environments, the
median wall time of one ``ECBFSafetyVectorWrapper.filter`` call divided by the number of environments, next to that
of one ``ECBFSafetyWrapper.filter`` call (the single wrapper, piqp) timed alternately with it, and their ratio.
Stepping the environments is not timed.
"""

from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from wrappers import ECBFSafetyVectorWrapper, ECBFSafetyWrapper

PAPER_POLES = {
    "CartSpring-v0": (-0.12 * np.arange(10, 16)).tolist(),  # Sec. IV.A
    "ElasticTwoLink-v0": [-5.0, -5.5, -6.0, -10.0],  # Sec. IV.B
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 16, 256, 1024])
    parser.add_argument("--repeats", type=int, default=50, help="filter calls timed per configuration")
    parser.add_argument("--env-ids", nargs="+", default=list(PAPER_POLES))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    warnings.simplefilter("ignore")  # perturbed states may fail Corollary 2 or the QP: only time is measured here
    print("| env | n_envs | batched [us/env] | single wrapper [us/env] | ratio |")
    print("|---|---:|---:|---:|---:|")
    for env_id in args.env_ids:
        for n_envs in args.n_envs:
            repeats = max(5, args.repeats * 16 // max(n_envs, 16))
            batched, single = paired_costs(env_id, n_envs, repeats, rng)
            print(f"| {env_id} | {n_envs} | {1e6 * batched:.2f} | {1e6 * single:.2f} | {batched / single:.3f} |")

if __name__ == "__main__":
    main()
