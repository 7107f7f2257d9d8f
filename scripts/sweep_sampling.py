"""Sampling: how far a filtered aggressive policy breaches the limit as the control period grows, with and without a
margin.

    python scripts/sweep_sampling.py                                   # both environments, writes results/sampling/
    python scripts/sweep_sampling.py --env CartSpring-v0 --dts 0.005 0.05 --margins 0 0.01 --horizon 5
    python scripts/sweep_sampling.py --write-docs docs/reliability.md   # also the table of docs/reliability.md

The ECBF (eq. 36-38) is a continuous-time condition; the wrapper enforces it at the control instants and holds the
input in between, so the state can cross the limit between two instants. Policies, each filtered by the bare
``ECBFSafetyWrapper(..., backup=None)`` with the paper's poles:

- CartSpring-v0: full push toward the limit (u = +max_force) at every step; the plant is stepped exactly.
- ElasticTwoLink-v0: the CLF-QP swinging the arm through the bottom, under the wrapper with ``metric="output"`` (the
  recipe of docs/reliability.md); RK4 substeps keep the integration step at 0.5 ms or less whatever the control period.

Prints a table (largest breach beyond the limit at the control instants and, on the linear CartSpring-v0, between
them too, at tenths of the period; steps beyond it; infeasible QP steps) and writes ``sampling.json``;
``--write-docs PAGE`` writes the same runs as a markdown table (a row per control period, a column per margin) into
PAGE's ``sampling`` block (``sampling ENV`` for one environment).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import scipy.linalg

import safe_envs  # noqa: F401  (registers the environments)
from agents import CLFQP, rollout
from agents.report import command_line, format_cell, format_table, table, write_block
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyWrapper

PAPER_POLES = {
    "CartSpring-v0": list(CART_SPRING_POLES),  # Sec. IV.A
    "ElasticTwoLink-v0": list(ELASTIC_TWO_LINK_POLES),  # Sec. IV.B
}
DEFAULT_DTS = {"CartSpring-v0": [0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5],
               "ElasticTwoLink-v0": [0.0005, 0.001, 0.002, 0.005]}
DEFAULT_MARGINS = {"CartSpring-v0": [0.0, 0.01], "ElasticTwoLink-v0": [0.0, 0.005]}
INTEGRATION_STEP = 0.0005  # [s] the longest RK4 step on ElasticTwoLink-v0 (its default control period)


def env_kwargs_for(env_id: str, dt: float) -> dict:
    """The environment's arguments at control period ``dt`` [s] (RK4 substeps on the arm keep h <= 0.5 ms)."""
    if env_id == "ElasticTwoLink-v0":
        return {"dt": dt, "substeps": max(1, math.ceil(dt / INTEGRATION_STEP - 1e-9))}
    return {"dt": dt}


def aggressive_policy(env_id: str, safe: gym.Env):
    """The policy filtered: full push on CartSpring-v0, the CLF-QP on ElasticTwoLink-v0."""
    if env_id == "ElasticTwoLink-v0":
        return CLFQP(safe)
    high = safe.action_space.high.copy()
    return lambda obs: high


def filter_settings(env_id: str) -> dict:
    """Wrapper settings besides poles and margin: the paper's bare ECBF (``backup=None``), whose continuous-time
    condition is what sampling strains (the certified filter checks the sampled model itself:
    ``scripts/safety_battery.py``); the output metric around the CLF-QP on the arm."""
    return {"backup": None, **({"metric": "output"} if env_id == "ElasticTwoLink-v0" else {})}


def between_instants(trajectory, base, fractions=np.linspace(0.1, 0.9, 9)) -> np.ndarray:
    """B at ``fractions`` of every control period for a linear plant (CartSpring-v0), exactly: x(t_k + s dt) =
    expm(A s dt) x_k + int_0^{s dt} expm(A t) dt B u_k; NaN for a nonlinear one (only the instants are recorded)."""
    if not base.plant.is_linear:
        return np.array([np.nan])
    a, b = base.plant.linear_matrices()
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    starts, inputs = trajectory.states[:-1], trajectory.actions
    barriers = []
    for fraction in fractions:
        phi = scipy.linalg.expm(block * fraction * base.dt)
        for x in starts @ phi[:n, :n].T + inputs @ phi[:n, n:].T:
            barriers.append(base.plant.evaluate_barrier(x))
    return np.array(barriers)


def summarise(trajectory, base, wall_s: float) -> dict:
    """The breach [m] below the limit at the control instants (0 when none) and between them (linear plants),
    its step count, QP infeasibility."""
    barriers = np.array([base.plant.evaluate_barrier(x) for x in trajectory.states])
    between = between_instants(trajectory, base)
    return {
        "max_breach": float(max(0.0, -barriers.min())),
        # over the instants and the points between them: the continuous trajectory's breach
        "max_breach_between": (float(max(0.0, -barriers.min(), -between.min())) if np.all(np.isfinite(between))
                               else float("nan")),
        "min_barrier": float(barriers.min()),
        "violation_steps": trajectory.violations,
        "infeasible_steps": int(np.count_nonzero(~trajectory.feasible)),
        "intervention_rate": float(trajectory.intervened.mean()),
        "steps": len(trajectory.actions),
        "wall_s": wall_s,
    }


def run_one(env_id: str, margin: float, horizon: float, env_kwargs: dict, plant=None, policy_env=None) -> dict:
    """Roll out the filtered aggressive policy once; ``plant`` is the filter's model (default: the true one)."""
    env = gym.make(env_id, horizon=horizon, **env_kwargs)
    safe = ECBFSafetyWrapper(env, poles=PAPER_POLES[env_id], margin=margin, plant=plant, **filter_settings(env_id))
    start = time.perf_counter()
    trajectory = rollout(safe, aggressive_policy(env_id, safe))
    return summarise(trajectory, env.unwrapped, time.perf_counter() - start)


def run(env_ids, dts, margins, horizon: float) -> list[dict]:
    rows = []
    for env_id in env_ids:
        for dt in dts.get(env_id, DEFAULT_DTS[env_id]):
            kwargs = env_kwargs_for(env_id, dt)
            for margin in margins.get(env_id, DEFAULT_MARGINS[env_id]):
                row = {"env": env_id, "dt": dt, "substeps": kwargs.get("substeps", 1), "margin": margin,
                       **run_one(env_id, margin, horizon, kwargs)}
                rows.append(row)
                print(f"  {env_id} dt={dt:g} margin={margin:g}: breach {row['max_breach']:.3g} m", flush=True)
    return rows


TABLE_COLUMNS = [
    ("margin", "margin [m]", ".4g"), ("max_breach", "largest breach [m]", ".3g"),
    ("max_breach_between", "incl. between instants [m]", ".3g"),
    ("violation_steps", "steps beyond", "d"), ("infeasible_steps", "infeasible steps", "d"),
    ("intervention_rate", "intervened", ".3f"), ("wall_s", "wall [s]", ".1f"),
]


def print_table(rows) -> None:
    print(format_table(rows, [("env", "environment", "s"), ("dt", "dt [s]", ".4g"), ("substeps", "RK4 substeps", "d"),
                              *TABLE_COLUMNS]))


# A cell of the pivot tables: the largest breach [m] at the control instants, the steps beyond the limit in
# brackets, the breach between instants where it is larger, and the infeasible steps (None: left out).
BREACH = {"parts": [["max_breach", "{:.3g}"], ["violation_steps", " ({})"], ["between", "; {:.3g} between instants"],
                    ["infeasible_steps", "; {} infeasible"]]}


def breach_cell(row: dict) -> dict:
    """One run as a cell value for :data:`BREACH`: its numbers, None for the pieces the cell leaves out (no step
    beyond, no infeasible step, no breach between instants larger at the printed digits)."""
    between = row.get("max_breach_between", float("nan"))
    larger = math.isfinite(between) and f"{between:.3g}" != f"{row['max_breach']:.3g}"
    return {"max_breach": row["max_breach"], "violation_steps": row["violation_steps"] or None,
            "between": between if larger else None, "infeasible_steps": row["infeasible_steps"] or None}


def breach_text(row: dict) -> str:
    """One run as the text of its table cell (:data:`BREACH`)."""
    return format_cell(breach_cell(row), BREACH)


def pivot_table(title: str, rows, keys, key_columns) -> dict:
    """``rows`` as a table part: a row per value of ``keys`` (in the order met), a column per margin, each cell
    :func:`breach_cell` of its run; ``key_columns`` are the (key, header, format) columns that name a row."""
    margins = sorted({row["margin"] for row in rows})
    entries = {}
    for row in rows:
        entry = entries.setdefault(tuple(row[key] for key in keys), {key: row[key] for key in keys})
        entry[f"margin {row['margin']:g}"] = breach_cell(row)
    columns = [*key_columns, *((f"margin {m:g}", f"margin {1000 * m:g} mm", BREACH) for m in margins)]
    return table(title, [{**{c[0]: "" for c in columns}, **entry} for entry in entries.values()], columns)


def write_docs(page: Path, name: str, argv, program: str, wall_s: float, rows, keys, key_columns,
               note: str, qualifier: str = "") -> None:
    """The runs of each environment as a pivot table (:func:`pivot_table`) in ``page``'s block ``name`` (``name
    ENV`` when the runs are of one environment alone, then `` qualifier`` if given, so that one command per
    environment, or per subset of a sweep, keeps its own block)."""
    envs = list(dict.fromkeys(row["env"] for row in rows))
    name = (name if len(envs) > 1 else f"{name} {envs[0]}") + (f" {qualifier}" if qualifier else "")
    tables = [pivot_table(env, [row for row in rows if row["env"] == env], keys, key_columns) for env in envs]
    write_block(page, name, [*tables, (
        "Each cell: the largest breach [m] at the control instants (0: none), in brackets the control steps that "
        "ended beyond the limit, then where they occur the breach between instants (CartSpring-v0, exact, at "
        "tenths of a period) and the steps whose QP was infeasible. " + note)],
        command_line(program, sys.argv[1:] if argv is None else argv), wall_s)


def write_report(out: Path, filename: str, env_ids, horizon: float, rows) -> None:
    """Write the runs, the poles and the horizon [s] as JSON in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    report = {"horizon": horizon, "poles": {env_id: PAPER_POLES[env_id] for env_id in env_ids}, "runs": rows}
    (out / filename).write_text(json.dumps(report, indent=2))
    print(f"saved {out / filename}")


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=list(PAPER_POLES), choices=list(PAPER_POLES),
                        help="environments (default: both)")
    parser.add_argument("--dts", type=float, nargs="+", default=None,
                        help="control periods [s] (default per environment: CartSpring 0.005 .. 0.1, "
                             "ElasticTwoLink 0.0005 .. 0.005)")
    parser.add_argument("--margins", type=float, nargs="+", default=None,
                        help="barrier margins [m] (default: 0 and 0.01 on CartSpring, 0 and 0.005 on the arm)")
    parser.add_argument("--horizon", type=float, default=15.0, help="episode length [s] (default 15)")
    parser.add_argument("--out", type=Path, default=Path("results/sampling"), help="output folder")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="also write the table as markdown into PAGE's sampling block")
    started = time.perf_counter()
    args = parser.parse_args(argv)

    dts = {env_id: args.dts for env_id in args.env} if args.dts else {}
    margins = {env_id: args.margins for env_id in args.env} if args.margins else {}
    rows = run(args.env, dts, margins, args.horizon)
    print_table(rows)
    write_report(args.out, "sampling.json", args.env, args.horizon, rows)
    if args.write_docs is not None:
        write_docs(args.write_docs, "sampling", argv, "python scripts/sweep_sampling.py", time.perf_counter() - started,
                   rows, ("dt", "substeps"), [("dt", "control period [s]", ".4g"), ("substeps", "RK4 substeps", "d")],
                   f"{args.horizon:g} s episodes, the paper's poles.")
    return rows


if __name__ == "__main__":
    main()
