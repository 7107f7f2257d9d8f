"""The built-in environments' hand-written backups beside the one ``backup="linearised"`` builds for the same plant.

For each environment and backup: the backup's share of steps under the adversary battery
(:func:`agents.adversaries.battery`) from the default start, the lowest barrier reached (< 0: breached), and the
share of random safe states the certificate vouches for (CartSpring-v0: a box of positions and speeds;
ElasticTwoLink-v0: any link pose, the motors near the angles that hold it against gravity, speeds within 1 rad/s).
``--write-docs`` writes the table into docs/safety.md.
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


def _cart_states(base, rng, count: int) -> np.ndarray:
    """Positions in [0, 3.15] m, speeds within 0.5 m/s."""
    return rng.uniform([0.0] * 3 + [-0.5] * 3, [3.15] * 3 + [0.5] * 3, (count, 6))


def _arm_states(base, rng, count: int) -> np.ndarray:
    """Link angles anywhere, the motors within about 0.02 rad of the angles that hold the links still, speeds within
    1 rad/s."""
    links = rng.uniform(-np.pi, np.pi, (count, 2))
    motors = np.array([base.backup.rest_motor_angles(q) for q in links]) + rng.normal(0.0, 0.02, (count, 2))
    return np.concatenate([links, motors, rng.uniform(-1.0, 1.0, (count, 4))], axis=1)


#: Per environment: how the random states for the certified share are drawn.
SAMPLERS = {"CartSpring-v0": _cart_states, "ElasticTwoLink-v0": _arm_states}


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
        states = SAMPLERS[env_id](env.unwrapped, np.random.default_rng(0), samples)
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
    parser.add_argument("--envs", nargs="+", default=list(SAMPLERS), choices=list(SAMPLERS))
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
