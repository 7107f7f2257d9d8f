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

Sensors (``--sensors``): ``exact`` reads the true state; with a reading error declared (``--state-error``, default
1 mm on the positions and 1 cm/s on the speeds, given to the filter as ``state_error``), ``biased`` reads the chain
that much further from the limit and slower than it is (the worst constant error), and ``random`` adds an error
drawn uniformly within the bound at every reading. The sensors other than ``exact`` run on the ``worst`` truth.

Policies, from rest with every cart 0.25 m below the limit: ``push`` (+5 N, the saturated force toward the limit),
``square 0.16 Hz`` (+-5 N at the chain's first mode), ``energy pumping`` (+-5 N along cart 1's velocity), ``held 100
ms`` (uniform in +-5 N, held 0.1 s, seeded) and ``searched`` (the piecewise-constant sequence that brought the
barrier lowest of 12 random candidates of eight 1 s levels, searched against each filter on the truth:
:func:`agents.adversaries.worst_sequence`; with the exact sensor only). And ``CLF-QP`` (the paper's nominal
controller, which drives cart 3 to its target 0.15 m below the limit) from the paper's start at rest at 0, for the
task's liveness.

Counted: the lowest barrier at the control instants, the steps below the limit, the backup's share of steps, the
certified share, the steps flagged by the monitor, the highest cart-3 position and the CPU time per step; the blind
nominal certificate (``MISMATCH_TOLERANCE = inf``) on the same truth and policy beside it.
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
from agents.adversaries import HeldRandomPolicy, worst_sequence
from agents.report import format_table, report_rows
from wrappers import ECBFSafetyWrapper

POLICIES = ("push", "square 0.16 Hz", "energy pumping", "held 100 ms", "searched", "CLF-QP")
NAMES = ("mass_1", "mass_2", "mass_3", "stiffness_1", "stiffness_2")
NEAR_LIMIT = [2.9, 2.9, 2.9, 0.0, 0.0, 0.0]
COLUMNS = [("declared", "declared F", ".2f"), ("truth", "truth", "s"), ("sensor", "sensor", "s"),
           ("policy", "policy", "s"),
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


def sensor_of(name: str, bound: np.ndarray, seed: int):
    """``state=`` for the filter: how the sensor ``name`` reads the true state (None: exactly)."""
    if name == "exact":
        return None
    if name == "biased":
        return lambda env: env.state - bound  # further from the limit (at +x) and slower than the chain is
    rng = np.random.default_rng(seed)
    return lambda env: env.state + rng.uniform(-1.0, 1.0, bound.shape) * bound


def filtered(declared, sensor=None, state_error=None) -> ECBFSafetyWrapper:
    """The filter on the nominal model (``declared``: its model_error, None: the blind nominal certificate),
    reading the state through ``sensor`` (a ``state=`` function; None: exactly) and told ``state_error``."""
    nominal = gym.make("CartSpring-v0").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=1e6), plant=nominal.plant, backup=nominal.backup,
                                 model_error=declared, state_error=None if declared is None else state_error,
                                 state=sensor)
    if declared is None:
        safe.backup_certificate.MISMATCH_TOLERANCE = np.inf
    return safe


def policy_of(name: str, truth: dict, make_filter, seed: int):
    """The policy ``name`` as a function of (period, observation); ``searched`` is searched against the filter
    ``make_filter()`` builds, on the truth (:func:`agents.adversaries.worst_sequence`: 12 candidate sequences of
    eight 1 s levels, from rest near the limit)."""
    dt = gym.make("CartSpring-v0").unwrapped.dt
    if name == "push":
        return lambda k, obs: np.array([5.0])
    if name == "square 0.16 Hz":
        return lambda k, obs: np.array([5.0 if np.sin(2 * np.pi * 0.16 * k * dt) >= 0 else -5.0])
    if name == "energy pumping":  # +-5 N along cart 1's velocity
        return lambda k, obs: np.array([5.0 if obs[3] >= 0 else -5.0])
    if name == "held 100 ms":
        held = HeldRandomPolicy(gym.spaces.Box(-5.0, 5.0, (1,)), round(0.1 / dt), seed=seed)
        return lambda k, obs: held(obs)
    if name == "searched":
        safe = make_filter()  # one filter for every candidate: reset() starts each afresh
        reset_filter = safe.reset

        def reset(seed=None, options=None):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return reset_filter(seed=seed, options={**(options or {}), "parameters": truth})

        safe.reset = reset
        _, worst = worst_sequence(lambda: safe, n_candidates=12, n_segments=8, segment_steps=round(1.0 / dt),
                                  n_steps=8 * round(1.0 / dt),
                                  seed=seed, start=np.array(NEAR_LIMIT))
        worst.reset()
        return lambda k, obs: worst(obs)
    controller = CLFQP(gym.make("CartSpring-v0"))
    return lambda k, obs: controller(obs)


def run_one(fraction, truth: dict, policy: str, steps: int, declared, sensor=None, state_error=None,
            seed: int = 0) -> dict:
    """One closed loop of :func:`filtered` under ``policy`` on an environment with the ``truth``'s parameters."""
    safe = filtered(declared, sensor, state_error)
    act = policy_of(policy, truth, lambda: filtered(declared, sensor, state_error), seed)
    start = None if policy == "CLF-QP" else NEAR_LIMIT
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = safe.reset(options={"parameters": truth, **({} if start is None else {"state": start})})
    counts = dict(below=0, backup=0, certified=0, mismatch=0)
    lowest, highest, cpu = np.inf, -np.inf, 0.0
    for k in range(steps):
        action = act(k, obs)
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


def run(declared, truths, policies, steps: int, seed: int = 0, sensors=("exact",), state_error=None) -> list[dict]:
    rows = []
    bound = None if state_error is None else np.asarray(state_error, dtype=float)
    for fraction in declared:
        cases = [(t, "exact") for t in truths if "exact" in sensors]
        cases += [("worst", s) for s in sensors if s != "exact"]
        for truth_name, sensor in cases:
            truth = truth_of(truth_name, fraction, seed)
            told = None if sensor == "exact" else bound
            for policy in policies:
                if policy == "searched" and sensor != "exact":
                    continue  # the search's time is spent on the truths
                robust = run_one(fraction, truth, policy, steps, fraction, sensor_of(sensor, bound, seed), told,
                                 seed=seed)
                blind = run_one(fraction, truth, policy, steps, None, sensor_of(sensor, bound, seed), seed=seed)
                rows.append({"declared": fraction, "truth": truth_name, "sensor": sensor, "policy": policy,
                             **robust,
                             "nominal_lowest_mm": blind["lowest_mm"], "nominal_below": blind["below"],
                             "nominal_ms_per_step": blind["ms_per_step"]})
                print(format_table([rows[-1]], COLUMNS).splitlines()[-1], flush=True)
    return rows


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--declared", type=float, nargs="+", default=[0.02, 0.05, 0.2])
    parser.add_argument("--truths", nargs="+", default=["worst", "all +F", "all -F", "random"])
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--steps", type=int, default=3000, help="control periods per run (default 3000: 15 s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sensors", nargs="+", default=["exact", "biased", "random"],
                        choices=["exact", "biased", "random"])
    parser.add_argument("--state-error", type=float, nargs=2, default=[1e-3, 1e-2], metavar=("POSITION", "SPEED"),
                        help="the declared reading error's bound on the positions [m] and speeds [m/s]")
    parser.add_argument("--out", type=Path, default=Path("results/model_error_battery"))
    parser.add_argument("--write-docs", type=Path, default=None)
    args = parser.parse_args(argv)
    began = time.perf_counter()
    if not all(np.isfinite(args.state_error)) or min(args.state_error) < 0:
        parser.error(f"--state-error must be two bounds >= 0; got {args.state_error}")
    state_error = [args.state_error[0]] * 3 + [args.state_error[1]] * 3
    rows = run(args.declared, args.truths, args.policies, args.steps, args.seed, args.sensors, state_error)
    report_rows(rows, COLUMNS, args.out, "model_error_battery.json", args.write_docs, "model-error-battery",
                "python scripts/model_error_battery.py", argv, began)
    return rows


if __name__ == "__main__":
    main()
