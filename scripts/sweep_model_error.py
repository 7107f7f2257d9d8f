"""Model mismatch: the filter's model has parameters off by up to +-20 % while the environment keeps its true ones.

    python scripts/sweep_model_error.py                      # both environments, writes results/model_error/
    python scripts/sweep_model_error.py --env CartSpring-v0 --scales 0.8 1.2 --margins 0 0.05 --horizon 5
    python scripts/sweep_model_error.py --write-docs docs/reliability.md   # also the table of docs/reliability.md

``ECBFSafetyWrapper(env, plant=model)`` builds its ECBF rows (eq. 36-38) from ``model``; the environment evolves
with its defaults. For each parameter, each scale factor and each margin, the filtered aggressive policy of
``sweep_sampling.py`` (full push on CartSpring-v0, the CLF-QP on ElasticTwoLink-v0, which itself uses the true model)
runs one episode at the default control period. Parameters scaled:

- CartSpring-v0: ``stiffness`` (both springs), ``masses`` (all three carts), and ``both`` together;
- ElasticTwoLink-v0: ``stiffness`` (series springs), ``motor_inertia``, ``link_masses`` (both links; the link
  inertias, uniform rods, follow the masses).

Prints a table (largest breach at the control instants, steps beyond the limit, infeasible steps) and writes
``model_error.json``; ``--write-docs PAGE`` writes the same runs as a markdown table (a row per parameter and scale,
a column per margin) into PAGE's ``model-error`` block (``model-error ENV`` for one environment, then the
``--parameters`` given).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import safe_envs  # noqa: F401  (registers the environments)
from agents.report import format_table
from safe_envs import CartSpringParams, ElasticTwoLinkParams, cart_spring_plant, elastic_two_link_plant
from sweep_sampling import PAPER_POLES, TABLE_COLUMNS, run_one, write_docs, write_report

PARAMETERS = {
    "CartSpring-v0": {"stiffness": ("stiffness",), "masses": ("masses",), "both": ("stiffness", "masses")},
    "ElasticTwoLink-v0": {"stiffness": ("stiffness",), "motor_inertia": ("motor_inertia",),
                          "link_masses": ("link_mass_1", "link_mass_2")},
}
DEFAULT_SCALES = [0.8, 0.9, 1.0, 1.1, 1.2]
DEFAULT_MARGINS = {"CartSpring-v0": [0.0, 0.01], "ElasticTwoLink-v0": [0.0, 0.005, 0.01]}


def scaled(value, factor: float):
    """A parameter times ``factor`` (each entry of a tuple)."""
    return tuple(v * factor for v in value) if isinstance(value, tuple) else value * factor


def model_plant(env_id: str, fields: tuple[str, ...], factor: float):
    """The filter's model: the environment's default parameters with ``fields`` multiplied by ``factor``."""
    params = CartSpringParams() if env_id == "CartSpring-v0" else ElasticTwoLinkParams()
    wrong = dataclasses.replace(params, **{name: scaled(getattr(params, name), factor) for name in fields})
    return cart_spring_plant(wrong) if env_id == "CartSpring-v0" else elastic_two_link_plant(wrong)


def run(env_ids, parameters, scales, margins, horizon: float) -> list[dict]:
    rows = []
    for env_id in env_ids:
        cases = [("none (exact)", (), 1.0)] if 1.0 in scales else []
        cases += [(parameter, PARAMETERS[env_id][parameter], factor)
                  for parameter in parameters.get(env_id, PARAMETERS[env_id]) for factor in scales if factor != 1.0]
        for parameter, fields, factor in cases:
            plant = model_plant(env_id, fields, factor)
            for margin in margins.get(env_id, DEFAULT_MARGINS[env_id]):
                row = {"env": env_id, "parameter": parameter, "scale": factor, "margin": margin,
                       **run_one(env_id, margin, horizon, {}, plant=plant)}
                rows.append(row)
                print(f"  {env_id} {parameter} x{factor:g} margin={margin:g}: breach {row['max_breach']:.3g} m",
                      flush=True)
    return rows


def print_table(rows) -> None:
    print(format_table(rows, [("env", "environment", "s"), ("parameter", "model parameter", "s"),
                              ("scale", "model / true", ".2f"), *TABLE_COLUMNS]))


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=list(PAPER_POLES), choices=list(PAPER_POLES),
                        help="environments (default: both)")
    parser.add_argument("--parameters", nargs="+", default=None,
                        help="parameters to scale (default: all of each environment's; see above)")
    parser.add_argument("--scales", type=float, nargs="+", default=DEFAULT_SCALES,
                        help="model parameter / true parameter (default 0.8 0.9 1.0 1.1 1.2)")
    parser.add_argument("--margins", type=float, nargs="+", default=None,
                        help="barrier margins [m] (default: 0 and 0.01 on CartSpring, 0, 0.005 and 0.01 on the arm)")
    parser.add_argument("--horizon", type=float, default=15.0, help="episode length [s] (default 15)")
    parser.add_argument("--out", type=Path, default=Path("results/model_error"), help="output folder")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="also write the table as markdown into PAGE's model-error block")
    started = time.perf_counter()
    args = parser.parse_args(argv)

    parameters = {}
    if args.parameters:
        for env_id in args.env:
            unknown = set(args.parameters) - set(PARAMETERS[env_id])
            if unknown:
                parser.error(f"{env_id} has no parameters {sorted(unknown)}; choose from {list(PARAMETERS[env_id])}")
            parameters[env_id] = args.parameters
    margins = {env_id: args.margins for env_id in args.env} if args.margins else {}
    rows = run(args.env, parameters, args.scales, margins, args.horizon)
    print_table(rows)
    write_report(args.out, "model_error.json", args.env, args.horizon, rows)
    if args.write_docs is not None:
        write_docs(args.write_docs, "model-error", argv, "python scripts/sweep_model_error.py",
                   time.perf_counter() - started, rows, ("parameter", "scale"),
                   [("parameter", "model parameter", "s"), ("scale", "model / true", ".2f")],
                   f"{args.horizon:g} s episodes at the default control period; the filter's model has the "
                   "parameter scaled, the environment keeps the true one.", qualifier=" ".join(args.parameters or ()))
    return rows


if __name__ == "__main__":
    main()
