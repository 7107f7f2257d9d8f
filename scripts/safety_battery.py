"""The safety battery: the default (certified) filter against adversarial policies, the bare ECBF on the same seeds.

    python scripts/safety_battery.py                      # both environments, writes results/battery/
    python scripts/safety_battery.py --env CartSpring-v0 --random-starts 1 --cart-horizon 10 --search 4
    python scripts/safety_battery.py --write-docs docs/safety.md   # the table of docs/safety.md
    python scripts/safety_battery.py --blend-steps 4              # also the certificate that blends (see below)
    python scripts/safety_battery.py --between-samples            # also the certificate that checks between samples
    python scripts/safety_battery.py --cart-backup-horizon 48     # also the cart's certificate with a longer horizon

For each environment: the default wrapper ``ECBFSafetyWrapper(env)`` (poles chosen at the start, the environment's
backup behind the QP) and the same wrapper with ``backup=None`` (the paper's bare ECBF, the negative control),
from the default start and from random certified starts, under the policies of :func:`agents.adversaries.battery`
(constant actions, the bounds included; random actions held 20 ms and 100 ms; bang-bang square waves at the
plant's resonances; energy pumping) and the worst piecewise-constant sequence a random search finds against the
certified filter (:func:`agents.adversaries.worst_sequence`). With ``--blend-steps N`` another filter runs on the
same episodes: the certificate that, when the QP's answer is refused, bisects N times toward it from the backup
action (``ECBFSafetyWrapper(backup_blend_steps=N)``); with ``--between-samples``, each certified filter also runs
with the certificate's check between samples (``certificate_between_samples=True``); with
``--cart-backup-horizon H``, CartSpring-v0's episodes also run the certificate whose backup may take H seconds to
reach its set (``ECBFSafetyWrapper(backup_horizon=H)``). Violations are counted at
every control instant and between instants: exactly on CartSpring-v0 (zero-order hold through the matrix
exponential at tenths of the period), by RK4 at tenths of the period on ElasticTwoLink-v0. Prints a table
(violations, between instants, takeovers by the backup, lowest barrier, infeasible ECBF steps, how far and how
abruptly the filter moved the policy's actions) and writes ``battery.json``.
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
from agents.adversaries import battery, worst_sequence
from agents.report import command_line, format_table, table, write_block
from safe_envs.plant import zoh_matrices
from wrappers import ECBFSafetyWrapper

FRACTIONS = np.linspace(0.1, 0.9, 9)
COLUMNS = [
    ("env", "environment", "s"), ("policy", "policy", "s"), ("start", "start", "s"), ("filter", "filter", "s"),
    ("violations", "steps below the limit", "d"), ("between", "between instants", "d"),
    ("takeovers", "backup steps", "d"), ("lowest", "lowest barrier", ".4g"), ("infeasible", "infeasible ECBF", "d"),
    ("override", "override", ".3f"), ("change", "step change", ".4f"),
]


def make_filtered(env_id: str, certified: bool, horizon: float, poles=None, blend_steps: int = 0,
                  between: bool = False, backup_horizon: float | None = None):
    """The default wrapper (or the bare ECBF; or with ``blend_steps`` the certificate that blends, with ``between``
    the one that checks between samples, with ``backup_horizon`` [s] the one whose backup may take that long) on a
    fresh environment; the poles it chose, for the twins."""
    env = gym.make(env_id, horizon=horizon)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(env, poles=poles, backup="auto" if certified else None,
                                 backup_blend_steps=blend_steps if certified else 0,
                                 certificate_between_samples=between and certified,
                                 **({"backup_horizon": backup_horizon} if backup_horizon and certified else {}))
    return safe


def random_certified_starts(env_id: str, count: int, rng, horizon: float) -> list[np.ndarray]:
    """States drawn from a box of slow states and kept when the default filter certifies them."""
    probe = make_filtered(env_id, True, horizon)
    base = probe.unwrapped
    starts = []
    for _ in range(200 * max(count, 1)):
        if len(starts) == count:
            break
        if env_id == "CartSpring-v0":
            x = np.concatenate([rng.uniform(-1.0, 3.0, 3), rng.uniform(-0.5, 0.5, 3)])
        else:
            theta = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi / 2, np.pi / 2)])
            motors = base.backup.rest_motor_angles(theta)
            x = np.concatenate([theta, motors, rng.normal(0.0, 0.5, 4)])
        if probe.certified(x):
            starts.append(x)
    return starts


def between_instants(base, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The barrier at tenths of each control period (rows: steps), with each step's action held."""
    plant = base.plant
    if base.sampled_model.kind == "zoh-linear":
        a, b = plant.linear_matrices()
        values = []
        for fraction in FRACTIONS:
            ad, bd = zoh_matrices(a, b, fraction * base.dt)
            inside = states[:-1] @ ad.T + actions @ bd.T
            values.append([plant.evaluate_barrier(x) for x in inside])
        return np.array(values).T
    values = np.empty((len(actions), len(FRACTIONS)))
    h = base.dt / 10
    for k, (x, u) in enumerate(zip(states[:-1], actions)):
        for j in range(len(FRACTIONS)):
            x = plant.rk4_step(x, u, h)
            values[k, j] = plant.evaluate_barrier(x)
    return values


def run_episode(safe, policy, start) -> dict:
    """One episode of ``policy`` through the filter ``safe`` from ``start`` (None: the default)."""
    base = safe.unwrapped
    policy.reset()
    obs, _ = safe.reset(seed=0, options=None if start is None else {"state": start})
    states, actions, nominal = [base.state.copy()], [], []
    takeovers = infeasible = 0
    lowest = np.inf
    truncated = terminated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = safe.step(policy(obs))
        report = info["safety_filter"]
        takeovers += bool(report.get("backup", False))
        infeasible += not report["feasible"]
        lowest = min(lowest, info["barrier"])
        states.append(base.state.copy())
        actions.append(report["u_safe"])
        nominal.append(report["u_nominal"])
    states, actions, nominal = np.array(states), np.array(actions), np.array(nominal)
    barriers = np.array([base.plant.evaluate_barrier(x) for x in states[1:]])
    inside = between_instants(base, states, actions)
    # In shares of each input's range, averaged over the inputs: how far the applied actions were from the
    # policy's, and how much they moved from one control period to the next (a chattering filter moves a lot).
    span = np.asarray(safe.action_space.high, float) - np.asarray(safe.action_space.low, float)
    return {"violations": int(np.count_nonzero(~(barriers >= 0))), "between": int(np.count_nonzero(~(inside >= 0))),
            "takeovers": takeovers, "lowest": float(min(lowest, inside.min())), "infeasible": infeasible,
            "steps": len(actions), "override": float(np.mean(np.abs(actions - nominal) / span)),
            "change": float(np.mean(np.abs(np.diff(actions, axis=0)) / span)) if len(actions) > 1 else 0.0}


def filters(blend_steps: int, between: bool = False,
            backup_horizon: float | None = None) -> list[tuple[str, bool, int, bool, float | None]]:
    """(name, certified, bisection steps, check between samples, backup horizon [s] or None for the default) of the
    filters each episode runs through."""
    certified = [("certified", 0)] + ([(f"certified, blend {blend_steps}", blend_steps)] if blend_steps else [])
    out = []
    for name, steps in certified:
        out.append((name, True, steps, False, None))
        if between:
            out.append((f"{name}, between samples", True, steps, True, None))
    if backup_horizon:
        out.append((f"certified, backup horizon {backup_horizon:g} s", True, 0, False, backup_horizon))
    return out + [("bare ECBF", False, 0, False, None)]


def run(env_ids, random_starts: int, horizons: dict, search: int, seed: int = 0, blend_steps: int = 0,
        between: bool = False, cart_backup_horizon: float | None = None) -> list[dict]:
    rows = []
    rng = np.random.default_rng(seed)
    for env_id in env_ids:
        horizon = horizons[env_id]
        certified = make_filtered(env_id, True, horizon)
        poles = [c.poles.tolist() for c in certified.certificates]
        starts = [("default", None)] + [(f"random {i + 1}", x) for i, x in enumerate(
            random_certified_starts(env_id, random_starts, rng, horizon))]
        policies = battery(certified)
        if search:
            n_steps = certified.unwrapped.n_steps
            segments = 12
            value, worst = worst_sequence(lambda: make_filtered(env_id, True, horizon, poles), search, segments,
                                          max(1, n_steps // segments), n_steps, seed=seed)
            policies[f"worst of {search} searched"] = worst
        for policy_name, policy in policies.items():
            for start_name, start in starts:
                for filter_name, backup, steps, check, backup_horizon in filters(
                        blend_steps, between, cart_backup_horizon if env_id == "CartSpring-v0" else None):
                    safe = make_filtered(env_id, backup, horizon, poles, steps, check, backup_horizon)
                    began = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        outcome = run_episode(safe, policy, start)
                    rows.append({"env": env_id, "policy": policy_name, "start": start_name, "filter": filter_name,
                                 **outcome, "wall_s": time.perf_counter() - began})
                    print(format_table([rows[-1]], COLUMNS).splitlines()[-1], flush=True)
    return rows


def summary(rows) -> list[dict]:
    """Per environment and filter: episodes, episodes with a violation, and the totals."""
    out = []
    for env_id in dict.fromkeys(row["env"] for row in rows):
        for filter_name in dict.fromkeys(row["filter"] for row in rows if row["env"] == env_id):
            chosen = [r for r in rows if r["env"] == env_id and r["filter"] == filter_name]
            steps = max(1, sum(r["steps"] for r in chosen))
            out.append({"env": env_id, "filter": filter_name, "episodes": len(chosen),
                        "breached": sum(r["violations"] + r["between"] > 0 for r in chosen),
                        "violations": sum(r["violations"] for r in chosen),
                        "between": sum(r["between"] for r in chosen),
                        "takeover_rate": sum(r["takeovers"] for r in chosen) / steps,
                        "lowest": min(r["lowest"] for r in chosen),
                        "infeasible": sum(r["infeasible"] for r in chosen),
                        "override": sum(r["override"] * r["steps"] for r in chosen) / steps,
                        "change": sum(r["change"] * r["steps"] for r in chosen) / steps,
                        "wall_s": sum(r["wall_s"] for r in chosen)})
    return out


SUMMARY_COLUMNS = [
    ("env", "environment", "s"), ("filter", "filter", "s"), ("episodes", "episodes", "d"),
    ("breached", "episodes breached", "d"), ("violations", "steps below", "d"), ("between", "between instants", "d"),
    ("takeover_rate", "takeover rate", ".3f"), ("lowest", "lowest barrier", ".4g"),
    ("infeasible", "infeasible ECBF", "d"), ("override", "mean override", ".3f"), ("change", "mean step change", ".4f"),
    ("wall_s", "wall [s]", ".1f"),
]


def write_docs(path: Path, command: str, rows, wall_s: float) -> None:
    """The battery's tables in the ``battery`` block of the page ``path`` (its document in the page's data/): the
    summary, then every episode folded."""
    write_block(path, "battery", [table("", summary(rows), SUMMARY_COLUMNS),
                                  table("", rows, COLUMNS, details="Every episode")], command, wall_s)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["CartSpring-v0", "ElasticTwoLink-v0"])
    parser.add_argument("--random-starts", type=int, default=2, help="random certified starts per environment")
    parser.add_argument("--cart-horizon", type=float, default=30.0, help="CartSpring-v0 episode [s] (default 30)")
    parser.add_argument("--arm-horizon", type=float, default=3.0, help="ElasticTwoLink-v0 episode [s] (default 3)")
    parser.add_argument("--search", type=int, default=8, help="candidates of the worst-sequence search (0: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--blend-steps", type=int, default=0,
                        help="also run the certificate that bisects this many times toward a refused answer")
    parser.add_argument("--between-samples", action="store_true",
                        help="also run each certified filter with its check between samples")
    parser.add_argument("--cart-backup-horizon", type=float, default=None, metavar="H",
                        help="also run CartSpring-v0's certificate with a backup horizon of H seconds")
    parser.add_argument("--out", type=Path, default=Path("results/battery"))
    parser.add_argument("--write-docs", type=Path, default=None, help="write the tables into this markdown page")
    args = parser.parse_args(argv)
    began = time.perf_counter()
    horizons = {"CartSpring-v0": args.cart_horizon, "ElasticTwoLink-v0": args.arm_horizon}
    if args.cart_backup_horizon is not None and not (np.isfinite(args.cart_backup_horizon)
                                                     and args.cart_backup_horizon > 0):
        parser.error(f"--cart-backup-horizon must be a positive number of seconds; got {args.cart_backup_horizon}")
    rows = run(args.env, args.random_starts, horizons, args.search, args.seed, args.blend_steps,
               args.between_samples, args.cart_backup_horizon)
    wall_s = time.perf_counter() - began
    print()
    print(format_table(summary(rows), SUMMARY_COLUMNS))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "battery.json").write_text(json.dumps({"rows": rows, "summary": summary(rows)}, indent=2))
    if args.write_docs:
        command = command_line("python scripts/safety_battery.py", sys.argv[1:] if argv is None else argv)
        write_docs(args.write_docs, command, rows, wall_s)
    return rows


if __name__ == "__main__":
    main()
