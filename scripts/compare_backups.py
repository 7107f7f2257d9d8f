"""The built-in environments' hand-written backups beside the one ``backup="linearised"`` builds for the same plant.

For each environment and backup: the backup's share of steps under the adversary battery
(:func:`agents.adversaries.battery`) from the default start, the lowest barrier reached (< 0: breached), and the
share of random safe states the certificate vouches for. ``--write-docs`` writes the table into docs/safety.md.

The arm is left out by default: its builder would bound the Hessian of the RK4 step of an 8-state model
symbolically, which takes longer than this script is meant to.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401 - registers the environments
from agents.adversaries import battery
from agents.report import command_line, format_table, table, write_block
from wrappers import ECBFSafetyWrapper

#: Per environment: the box the random states for the certified share are drawn from [state units].
BOXES = {"CartSpring-v0": ([0.0, 0.0, 0.0, -0.5, -0.5, -0.5], [3.15, 3.15, 3.15, 0.5, 0.5, 0.5])}


def compare(env_id: str, steps: int, samples: int) -> list[dict]:
    rows = []
    for backup in ("auto", "linearised"):
        env = ECBFSafetyWrapper(gym.make(env_id), backup=backup)
        env.reset(seed=0)
        policies = battery(env)
        shares, lowest = [], np.inf
        for policy in policies.values():
            obs, _ = env.reset(seed=0)
            policy.reset()
            backups = 0
            for k in range(steps):
                obs, _, terminated, truncated, info = env.step(policy(obs))
                lowest = min(lowest, float(info["barrier"]))
                backups += bool(info["safety_filter"]["backup"])
                if terminated or truncated:
                    break
            shares.append(backups / (k + 1))
        low, high = (np.asarray(b, float) for b in BOXES[env_id])
        states = np.random.default_rng(0).uniform(low, high, (samples, low.size))
        safe = [x for x in states if env.unwrapped.plant.evaluate_barrier(x) > 1e-4]
        rows.append({"env": env_id, "backup": type(env.backup_certificate.backup).__name__,
                     "policies": len(policies), "backup_share": float(np.mean(shares)),
                     "backup_share_max": float(np.max(shares)), "lowest": lowest,
                     "certified_share": float(np.mean([env.certified(x) for x in safe])), "samples": len(safe)})
    return rows


COLUMNS = [("env", "environment", "s"), ("backup", "backup", "s"), ("policies", "adversaries", "d"),
           ("backup_share", "backup's share (mean)", ".3f"), ("backup_share_max", "backup's share (worst)", ".3f"),
           ("lowest", "lowest barrier", ".3g"), ("samples", "safe states", "d"),
           ("certified_share", "certified share", ".3f")]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(BOXES), choices=list(BOXES))
    parser.add_argument("--steps", type=int, default=1500, help="steps per episode")
    parser.add_argument("--samples", type=int, default=200, help="random states for the certified share")
    parser.add_argument("--write-docs", type=Path, nargs="?", const=Path("docs/safety.md"), default=None,
                        help="write the table into this page (default docs/safety.md)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    rows = [row for env_id in args.envs for row in compare(env_id, args.steps, args.samples)]
    wall = time.perf_counter() - start
    print(format_table(rows, COLUMNS))
    if args.write_docs is not None:
        command = command_line("python scripts/compare_backups.py", sys.argv[1:] if argv is None else argv)
        write_block(args.write_docs, "built-backups", [table("", rows, COLUMNS)], command, wall)
    return rows


if __name__ == "__main__":
    main()
