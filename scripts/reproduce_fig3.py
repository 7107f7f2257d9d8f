"""Reproduce the paper's Fig. 3: CLF-QP against ECBF-CLF-QP on CartSpring-v0 for several limits x3_max.

    python scripts/reproduce_fig3.py                      # limits 3.00 3.05 3.10 3.15, writes results/fig3/
    python scripts/reproduce_fig3.py --limits 3.1 3.2 --out /tmp/fig3
    python scripts/reproduce_fig3.py --write-docs docs/results.md   # also the table of docs/results.md

Prints a table (peak x3, peak |u|, settling, violations per run), writes it as ``fig3.json`` and saves
``fig3_cart_spring.png`` (cart positions and force against time, as in the paper's figure); ``--write-docs PAGE``
writes the same rows as a markdown table into PAGE's ``fig3`` block.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents import CLFQP, ECBFCLFQP, rollout
from agents.report import command_line, format_table, table, write_block
from safe_envs.paper import CART_SPRING_POLES

PAPER_POLES = list(CART_SPRING_POLES)  # p_b = -0.12 [10 11 12 13 14 15] (Sec. IV.A)


def settling_time(times: np.ndarray, x3: np.ndarray, target: float, band: float) -> float:
    """Last time [s] at which |x3 - target| exceeds ``band``; NaN if it never enters the band by the end."""
    outside = np.flatnonzero(np.abs(x3 - target) > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(x3) - 1:
        return float("nan")
    return float(times[outside[-1] + 1])


def summarise(name: str, x3_max: float, env, trajectory, band: float) -> dict:
    cart3 = env.unwrapped.params.n_carts - 1
    x3 = trajectory.states[:, cart3]
    target = env.unwrapped.params.x3_target
    return {
        "controller": name,
        "x3_max": x3_max,
        "peak_x3": float(x3.max()),
        "peak_abs_u": float(np.abs(trajectory.actions).max()),
        "final_x3": float(x3[-1]),
        "settling_s": settling_time(trajectory.times, x3, target, band),
        "violation_steps": trajectory.violations,
        "min_barrier": float(trajectory.barriers.min()),
    }


def run(limits, poles, band: float, **env_kwargs):
    """Roll out the CLF-QP once (it ignores the limit; scored against the paper's 3.15) and the ECBF-CLF-QP per
    limit."""
    rows, runs = [], []
    env = gym.make("CartSpring-v0", **env_kwargs)
    trajectory = rollout(env, CLFQP(env))
    rows.append(summarise("CLF-QP", env.unwrapped.params.x3_max, env, trajectory, band))
    runs.append(("CLF-QP", env.unwrapped.params.x3_max, trajectory))
    for x3_max in limits:
        env = gym.make("CartSpring-v0", **{**env_kwargs, "x3_max": x3_max})
        trajectory = rollout(env, ECBFCLFQP(env, poles=poles))
        rows.append(summarise("ECBF-CLF-QP", x3_max, env, trajectory, band))
        runs.append(("ECBF-CLF-QP", x3_max, trajectory))
    return rows, runs


COLUMNS = [
    ("controller", "controller", "s"), ("x3_max", "x3_max [m]", ".3f"), ("peak_x3", "peak x3 [m]", ".4f"),
    ("peak_abs_u", "peak |u| [N]", ".3f"), ("final_x3", "final x3 [m]", ".4f"),
    ("settling_s", "settled by [s]", ".2f"), ("violation_steps", "steps beyond", "d"),
    ("min_barrier", "min B [m]", ".3g"),
]


def print_table(rows) -> None:
    print(format_table(rows, COLUMNS))


def write_docs(page: Path, command: str, wall_s: float, rows, band: float, horizon: float) -> None:
    """The table into ``page``'s ``fig3`` block under ``command`` (its document in ``page``'s data/)."""
    note = (f"The CLF-QP ignores the limit and is scored against x3_max = 3.15 m. `settled by`: the last time x3 is "
            f"more than {band:g} m from the target (`-`: still outside at {horizon:g} s); `final x3`: x3 at "
            f"{horizon:g} s; `min B`: the lowest barrier x3_max - x3.")
    write_block(page, "fig3", [table("", rows, COLUMNS), note], command, wall_s)


def plot(runs, path: Path, x3_target: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_x3, ax_carts, ax_u) = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, len(runs)))
    for (name, x3_max, trajectory), colour in zip(runs, colours):
        style = "--" if name == "CLF-QP" else "-"
        label = name if name == "CLF-QP" else f"{name}, x3_max = {x3_max:g}"
        ax_x3.plot(trajectory.times, trajectory.states[:, 2], style, color=colour, label=label)
        if name != "CLF-QP":
            ax_x3.axhline(x3_max, color=colour, lw=0.8, ls=":")
        ax_u.plot(trajectory.times[1:], trajectory.actions[:, 0], style, color=colour, label=label)
    ax_x3.axhline(x3_target, color="k", lw=0.8, label="x3d")
    ax_x3.set_ylabel("x3 [m]")
    ax_x3.set_title("CartSpring-v0: CLF-QP vs ECBF-CLF-QP (paper Fig. 3)")
    ax_x3.legend(fontsize=7, loc="lower right")
    _, x3_max, trajectory = runs[-1]
    for i, label in enumerate(("x1", "x2", "x3")):
        ax_carts.plot(trajectory.times, trajectory.states[:, i], label=label)
    ax_carts.axhline(x3_max, color="r", ls=":", label=f"x3_max = {x3_max:g}")
    ax_carts.set_ylabel("position [m]")
    ax_carts.set_title(f"ECBF-CLF-QP, x3_max = {x3_max:g}: all carts")
    ax_carts.legend(fontsize=7, loc="lower right")
    ax_u.set_ylabel("force u [N]")
    ax_u.set_xlabel("time [s]")
    ax_u.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--limits", type=float, nargs="+", default=[3.00, 3.05, 3.10, 3.15],
                        help="safety limits x3_max [m] for the ECBF-CLF-QP runs (default: 3.00 3.05 3.10 3.15)")
    parser.add_argument("--poles", type=float, nargs="+", default=PAPER_POLES,
                        help="ECBF poles (default: the paper's -0.12 [10 ... 15])")
    parser.add_argument("--band", type=float, default=0.03,
                        help="settling band around x3d [m] (default 0.03, 1%% of x3d)")
    parser.add_argument("--horizon", type=float, default=30.0, help="episode length [s] (default 30)")
    parser.add_argument("--out", type=Path, default=Path("results/fig3"), help="output folder")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="also write the table as markdown into PAGE's fig3 block")
    started = time.perf_counter()
    args = parser.parse_args(argv)

    rows, runs = run(args.limits, args.poles, args.band, horizon=args.horizon)
    print_table(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fig3.json").write_text(json.dumps({"poles": args.poles, "runs": rows}, indent=2))
    if not args.no_plot:
        plot(runs, args.out / "fig3_cart_spring.png", x3_target=3.0)
        print(f"saved {args.out / 'fig3_cart_spring.png'}")
    if args.write_docs is not None:
        command = command_line("python scripts/reproduce_fig3.py", sys.argv[1:] if argv is None else argv)
        write_docs(args.write_docs, command, time.perf_counter() - started, rows, args.band, args.horizon)
    return rows


if __name__ == "__main__":
    main()
