"""Environment step cost against Gymnasium's own classic control, measured in the same run.

CartSpring-v0 against CartPole-v1 (both a few lines of linear algebra per step) and ElasticTwoLink-v0 (one control
period, all its RK4 substeps) against Acrobot-v1 (one RK4 step of a two-link arm), each pair both through
``gym.make`` (the same wrapper stack: order enforcing, the passive checker, a time limit where registered) and
unwrapped. Actions are drawn uniformly from each action space before timing; episodes that end are reset outside it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from benchmarks.timing import StepTimer, interleaved_samples, profile_top, ratio, summary

__all__ = ["PAIRS", "TARGET_RATIO", "env_step_cost", "profile_env_step"]

PAIRS = (("CartSpring-v0", "CartPole-v1"), ("ElasticTwoLink-v0", "Acrobot-v1"))
TARGET_RATIO = 2.0  # ours at most twice the classic-control step (issue 5)


def _timer(env_id: str, unwrapped: bool, n_actions: int, seed: int) -> StepTimer:
    env = gym.make(env_id)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(n_actions)]
    return StepTimer(env.unwrapped if unwrapped else env, actions, seed=seed)


def env_step_cost(n_samples: int = 20000, seed: int = 0) -> dict:
    """Section 2: per-step time of each of our environments over its classic-control counterpart.

    Returns ``{"rows": [...]}``, one row per (pair, stack) with the median and p99 step time [us] of each and the
    ratio ours / theirs (median and p99), and whether the median meets :data:`TARGET_RATIO`.
    """
    rows = []
    for ours, theirs in PAIRS:
        for unwrapped in (False, True):
            timers = {name: _timer(name, unwrapped, 1000, seed) for name in (ours, theirs)}
            samples = interleaved_samples(timers, n_samples)
            stats = {name: summary(s) for name, s in samples.items()}
            step_ratio = ratio(stats[ours], stats[theirs])
            rows.append({
                "env": ours, "baseline": theirs, "stack": "unwrapped" if unwrapped else "gym.make",
                "env_median_us": stats[ours]["median_us"], "env_p99_us": stats[ours]["p99_us"],
                "baseline_median_us": stats[theirs]["median_us"], "baseline_p99_us": stats[theirs]["p99_us"],
                "ratio": step_ratio, "target": TARGET_RATIO, "meets_target": bool(step_ratio["median"] <= TARGET_RATIO),
                "n": stats[ours]["n"],
            })
    return {"rows": rows}


def profile_env_step(env_id: str, n_steps: int = 20000, top: int = 10, seed: int = 0) -> dict:
    """cProfile of ``n_steps`` unwrapped steps of ``env_id`` under random actions: its ``top`` functions."""
    timer = _timer(env_id, True, 1000, seed)

    def steps():
        for _ in range(n_steps):
            timer()

    return profile_top(steps, top=top)
