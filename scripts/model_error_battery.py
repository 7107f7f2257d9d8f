"""The model-error battery: the robust certificate (``model_error=F``) on true plants within the declared box, beside
the nominal certificate (blind to the mismatch) on the same truths, which breaches.

    python scripts/model_error_battery.py                                   # F = 0.02, 0.05, 0.2
    python scripts/model_error_battery.py --declared 0.05 --steps 1000      # quicker
    python scripts/model_error_battery.py --write-docs docs/safety.md       # also the table of docs/safety.md

CartSpring-v0 only: the robust certificate covers linear plants stepped exactly (ElasticTwoLink-v0 is refused with
``model_error``). For each declared fraction F, the filter is given the nominal environment's plant and backup and
``model_error=F``; the environment runs a truth of the box:

- ``worst``: spring 1 softer, masses 2 and 3 heavier by F (the nominal certificate's worst directions);
- ``all +F`` / ``all -F``: every parameter at the box's upper / lower vertex;
- ``random``: a point drawn uniformly in the box (seeded).

Policies: ``push`` (+5 N, the saturated force toward the limit) and ``square 0.16 Hz`` (+-5 N at the chain's first
mode, energy pumping), both from rest with every cart 0.25 m below the limit; ``CLF-QP`` (the paper's nominal
controller, which drives cart 3 to its target 0.15 m below the limit) from the paper's start at rest at 0, for the
task's liveness. Counted: the lowest barrier at the control instants, the steps below the limit, the backup's
share of steps, the certified share, the steps flagged by the monitor, the highest cart-3 position and the CPU time
per step; the blind nominal certificate (``MISMATCH_TOLERANCE = inf``) on the same truth and policy beside it.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents import CLFQP
from agents.report import format_table, report_rows
from wrappers import ECBFSafetyWrapper

NAMES = ("mass_1", "mass_2", "mass_3", "stiffness_1", "stiffness_2")
NEAR_LIMIT = [2.9, 2.9, 2.9, 0.0, 0.0, 0.0]
COLUMNS = [("declared", "declared F", ".2f"), ("truth", "truth", "s"), ("policy", "policy", "s"),
           ("lowest_mm", "lowest barrier [mm]", ".3f"), ("below", "steps below", "d"),
           ("backup_share", "backup share", ".3f"), ("certified_share", "certified share", ".3f"),
           ("mismatch", "flagged", "d"), ("highest_x3", "highest x3 [m]", ".3f"), ("ms_per_step", "ms/step", ".2f"),
           ("nominal_lowest_mm", "nominal: lowest [mm]", ".3f"), ("nominal_below", "nominal: below", "d"),
           ("nominal_ms_per_step", "nominal: ms/step", ".3f")]


def truth_of(name: str, fraction: float, seed: int) -> dict:
    if name == "worst":
        return {"stiffness_1": 1 - fraction, "mass_2": 1 + fraction, "mass_3": 1 + fraction}
    if name in ("all +F", "all -F"):
        return dict.fromkeys(NAMES, 1 + fraction if name == "all +F" else 1 - fraction)
    rng = np.random.default_rng(seed)
    return dict(zip(NAMES, 1 + fraction * rng.uniform(-1, 1, len(NAMES))))


def run_one(fraction, truth: dict, policy: str, steps: int, declared) -> dict:
    """One closed loop: the filter on the nominal model (``declared``: its model_error, None: the blind nominal
    certificate) on an environment with the ``truth``'s parameters."""
    nominal = gym.make("CartSpring-v0").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=1e6), plant=nominal.plant, backup=nominal.backup,
                                 model_error=declared)
    if declared is None:
        safe.backup_certificate.MISMATCH_TOLERANCE = np.inf
    controller = CLFQP(gym.make("CartSpring-v0")) if policy == "CLF-QP" else None
    start = None if policy == "CLF-QP" else NEAR_LIMIT
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = safe.reset(options={"parameters": truth, **({} if start is None else {"state": start})})
    counts = dict(below=0, backup=0, certified=0, mismatch=0)
    lowest, highest, cpu = np.inf, -np.inf, 0.0
    for k in range(steps):
        if policy == "push":
            action = np.array([5.0])
        elif policy == "square 0.16 Hz":
            action = np.array([5.0 if np.sin(2 * np.pi * 0.16 * k * nominal.dt) >= 0 else -5.0])
        else:
            action = controller(obs)
        began = time.thread_time()
        obs, _, _, _, info = safe.step(action)
        cpu += time.thread_time() - began
        record = info["safety_filter"]
        lowest, highest = min(lowest, info["barrier"]), max(highest, obs[2])
        counts["below"] += info["barrier"] < 0
        counts["backup"] += record["backup"]
        counts["certified"] += record["certified"]
        counts["mismatch"] += record["model_mismatch"]
    return dict(lowest_mm=1e3 * float(lowest), below=int(counts["below"]), backup_share=counts["backup"] / steps,
                certified_share=counts["certified"] / steps, mismatch=int(counts["mismatch"]),
                highest_x3=float(highest), ms_per_step=1e3 * cpu / steps)


def run(declared, truths, policies, steps: int, seed: int = 0) -> list[dict]:
    rows = []
    for fraction in declared:
        for truth_name in truths:
            truth = truth_of(truth_name, fraction, seed)
            for policy in policies:
                robust = run_one(fraction, truth, policy, steps, fraction)
                blind = run_one(fraction, truth, policy, steps, None)
                rows.append({"declared": fraction, "truth": truth_name, "policy": policy, **robust,
                             "nominal_lowest_mm": blind["lowest_mm"], "nominal_below": blind["below"],
                             "nominal_ms_per_step": blind["ms_per_step"]})
                print(format_table([rows[-1]], COLUMNS).splitlines()[-1], flush=True)
    return rows


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--declared", type=float, nargs="+", default=[0.02, 0.05, 0.2])
    parser.add_argument("--truths", nargs="+", default=["worst", "all +F", "all -F", "random"])
    parser.add_argument("--policies", nargs="+", default=["push", "square 0.16 Hz", "CLF-QP"])
    parser.add_argument("--steps", type=int, default=3000, help="control periods per run (default 3000: 15 s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results/model_error_battery"))
    parser.add_argument("--write-docs", type=Path, default=None)
    args = parser.parse_args(argv)
    began = time.perf_counter()
    rows = run(args.declared, args.truths, args.policies, args.steps, args.seed)
    report_rows(rows, COLUMNS, args.out, "model_error_battery.json", args.write_docs, "model-error-battery",
                "python scripts/model_error_battery.py", argv, began)
    return rows


if __name__ == "__main__":
    main()
