"""How much of the safe set the default certified filter accepts: the share of sampled slow states it certifies.

    python scripts/certified_share.py                                # both environments, 2000 states each
    python scripts/certified_share.py --samples 200 --write-docs docs/safety.md
    python scripts/certified_share.py --env CartSpring-v0 --model-error 0.02 0.2   # also the robust certificate's

Per environment, uniform samples of a box of slow states (CartSpring-v0: carts in [-1, 3.15] m, speeds within
``--speed`` m/s; ElasticTwoLink-v0: any link pose, the motors near the angles that hold it, speeds within
``--speed`` rad/s), split into those inside the safe set and those outside; prints the share that
``ECBFSafetyWrapper(env).certified`` accepts in each (outside it must be 0) and writes ``certified_share.json``.
With ``--model-error F ...``, CartSpring-v0 also gets a row per declared fraction F: the same states, certified by
``ECBFSafetyWrapper(env, model_error=F)`` (the robust certificate) — the share of the safe set that it keeps live.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents.report import format_table, report_rows
from wrappers import ECBFSafetyWrapper

COLUMNS = [("env", "environment", "s"), ("model_error", "declared model error", ".2f"),
           ("speed", "speeds within", ".2f"), ("inside", "states inside", "d"),
           ("certified_share", "certified inside", ".3f"), ("rest_share", "certified at rest", ".3f"),
           ("outside", "states outside", "d"), ("certified_outside", "certified outside", "d")]


def sample_states(env_id: str, base, n: int, speed: float, rng) -> np.ndarray:
    if env_id == "CartSpring-v0":
        return np.concatenate([rng.uniform(-1.0, 3.3, (n, 3)), rng.uniform(-speed, speed, (n, 3))], axis=1)
    theta = np.stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)], axis=1)
    motors = np.array([base.backup.rest_motor_angles(t) for t in theta]) + rng.normal(0.0, 0.02, (n, 2))
    return np.concatenate([theta, motors, rng.uniform(-speed, speed, (n, 4))], axis=1)


def run(env_ids, n_samples: int, speeds: dict, seed: int = 0, model_errors=()) -> list[dict]:
    rows = []
    for env_id in env_ids:
        declared = [0.0, *model_errors] if env_id == "CartSpring-v0" else [0.0]
        for model_error in declared:
            rng = np.random.default_rng(seed)  # the same states for every declared error
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                safe = ECBFSafetyWrapper(gym.make(env_id), model_error=model_error or None)
            base = safe.unwrapped
            states = sample_states(env_id, base, n_samples, speeds[env_id], rng)
            inside = np.array([base.plant.evaluate_barrier(x) >= 0 for x in states])
            certified = np.array([safe.certified(x) for x in states])
            at_rest = states.copy()
            at_rest[:, base.plant.n_states // 2:] = 0.0
            rest_inside = np.array([base.plant.evaluate_barrier(x) >= 0 for x in at_rest])
            rest_certified = np.array([safe.certified(x) for x in at_rest[rest_inside]])
            rows.append({"env": env_id, "model_error": model_error, "speed": speeds[env_id],
                         "inside": int(inside.sum()), "certified_share": float(certified[inside].mean()),
                         "rest_share": float(rest_certified.mean()), "outside": int((~inside).sum()),
                         "certified_outside": int(certified[~inside].sum())})
            print(format_table([rows[-1]], COLUMNS).splitlines()[-1], flush=True)
    return rows


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["CartSpring-v0", "ElasticTwoLink-v0"])
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--cart-speed", type=float, default=0.3, help="[m/s] (default 0.3)")
    parser.add_argument("--arm-speed", type=float, default=1.0, help="[rad/s] (default 1.0)")
    parser.add_argument("--model-error", type=float, nargs="*", default=[], metavar="F",
                        help="declared model errors for CartSpring-v0's robust certificate (default none)")
    parser.add_argument("--out", type=Path, default=Path("results/certified_share"))
    parser.add_argument("--write-docs", type=Path, default=None)
    args = parser.parse_args(argv)
    began = time.perf_counter()
    rows = run(args.env, args.samples, {"CartSpring-v0": args.cart_speed, "ElasticTwoLink-v0": args.arm_speed},
               model_errors=args.model_error)
    report_rows(rows, COLUMNS, args.out, "certified_share.json", args.write_docs, "certified-share",
                "python scripts/certified_share.py", argv, began)
    return rows


if __name__ == "__main__":
    main()
