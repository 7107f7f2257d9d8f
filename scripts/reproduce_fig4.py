"""Reproduce the paper's Fig. 4: CLF-QP against ECBF-CLF-QP on ElasticTwoLink-v0 for several limits p2y_min.

    python scripts/reproduce_fig4.py                        # limits -1.0 -0.8 -0.65 -0.5, writes results/fig4/
    python scripts/reproduce_fig4.py --limits -1 -0.9 -0.8 -0.75 -0.7 -0.65 -0.6 -0.55 -0.5    # the sweep
    python scripts/reproduce_fig4.py --limits -0.9 --horizon 5
    python scripts/reproduce_fig4.py --perturbed-starts 10   # also 9 starts moved by about 1e-9 per limit
    python scripts/reproduce_fig4.py --perturbed-starts 10 --write-docs docs/results.md   # the tables of the docs

The closed loop is chaotic: a start moved by 1e-9 (or any change of rounding) can change which runs reach theta_d.
``--perturbed-starts N`` measures how often each outcome occurs over N starts per limit (the default start and
N - 1 moved by ``--perturbation`` times a standard normal in every state; seeded).

The arm swings from theta = [-pi, 0] to theta_d = [pi, 0] through the bottom; the ECBF keeps the end effector
above p2y_min. Prints a table (lowest p2y, peak torques, final angle error per run), writes ``fig4.json`` and saves
``fig4_elastic_two_link.png`` (link angles, torques, and the end-effector path with the forbidden region);
``--write-docs PAGE`` writes the same rows as markdown tables into PAGE's ``fig4`` and ``fig4-starts`` blocks.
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
from safe_envs.paper import ELASTIC_TWO_LINK_POLES

PAPER_POLES = list(ELASTIC_TWO_LINK_POLES)  # p_b = -[5 5.5 6 10] (Sec. IV.B)


def summarise(name: str, p2y_min: float, env, trajectory) -> dict:
    base = env.unwrapped
    heights = np.array([base.end_effector(x)[1] for x in trajectory.states])
    error = trajectory.states[-1, :2] - np.asarray(base.params.theta_target)
    return {
        "controller": name,
        "p2y_min": p2y_min,
        "lowest_p2y": float(heights.min()),
        "peak_tau1": float(np.abs(trajectory.actions[:, 0]).max()),
        "peak_tau2": float(np.abs(trajectory.actions[:, 1]).max()),
        "final_theta1": float(trajectory.states[-1, 0]),
        "final_theta2": float(trajectory.states[-1, 1]),
        "final_angle_error": float(np.linalg.norm(error)),
        "violation_steps": trajectory.violations,
        "infeasible_steps": int(np.count_nonzero(~trajectory.feasible)),
        "finite": bool(np.all(np.isfinite(trajectory.states)) and np.all(np.isfinite(trajectory.actions))),
    }


def run(limits, poles, margin=0.0, slack_weight=None, **env_kwargs):
    """The CLF-QP once (scored against the first limit) and the ECBF-CLF-QP for each limit."""
    rows, runs = [], []
    env = gym.make("ElasticTwoLink-v0", **{**env_kwargs, "p2y_min": limits[0]})
    trajectory = rollout(env, CLFQP(env, slack_weight=slack_weight))
    rows.append(summarise("CLF-QP", limits[0], env, trajectory))
    runs.append(("CLF-QP", limits[0], env, trajectory))
    for p2y_min in limits:
        env = gym.make("ElasticTwoLink-v0", **{**env_kwargs, "p2y_min": p2y_min})
        trajectory = rollout(env, ECBFCLFQP(env, poles=poles, margin=margin, slack_weight=slack_weight))
        rows.append(summarise("ECBF-CLF-QP", p2y_min, env, trajectory))
        runs.append(("ECBF-CLF-QP", p2y_min, env, trajectory))
    return rows, runs


def perturbed_starts(limits, poles, n_starts: int, perturbation: float, margin=0.0, slack_weight=None, seed=0,
                     reached=0.25, **env_kwargs) -> list[dict]:
    """The ECBF-CLF-QP from ``n_starts`` starts per limit (the default one first): one summary row per limit.

    A run *reaches* theta_d when it ends within ``reached`` rad of it, is *safe* when no step is below the limit
    and every QP was feasible.
    """
    rng = np.random.default_rng(seed)
    table = []
    for p2y_min in limits:
        outcomes = []
        for index in range(n_starts):
            env = gym.make("ElasticTwoLink-v0", **{**env_kwargs, "p2y_min": p2y_min})
            start = env.unwrapped.initial_state + (perturbation * rng.standard_normal(8) if index else 0.0)
            trajectory = rollout(env, ECBFCLFQP(env, poles=poles, margin=margin, slack_weight=slack_weight),
                                 options={"state": start})
            outcomes.append(summarise("ECBF-CLF-QP", p2y_min, env, trajectory))
        safe = [row["violation_steps"] == 0 and row["infeasible_steps"] == 0 for row in outcomes]
        table.append({
            "p2y_min": p2y_min, "starts": n_starts, "safe": sum(safe),
            "safe_and_reached": sum(ok and row["final_angle_error"] < reached for ok, row in zip(safe, outcomes)),
            "median_room": float(np.median([row["lowest_p2y"] - p2y_min for row in outcomes])),
            "final_errors": [round(row["final_angle_error"], 3) for row in outcomes],
            "runs": outcomes,
        })
    return table


COLUMNS = [
    ("controller", "controller", "s"), ("p2y_min", "p2y_min [m]", ".2f"),
    ("lowest_p2y", "lowest p2y [m]", ".4f"), ("peak_tau1", "peak |tau1| [N m]", ".1f"),
    ("peak_tau2", "peak |tau2| [N m]", ".1f"), ("final_theta1", "final th1", ".3f"),
    ("final_theta2", "final th2", ".3f"), ("final_angle_error", "|th - th_d| [rad]", ".3f"),
    ("violation_steps", "steps below", "d"), ("infeasible_steps", "infeasible", "d"),
]
START_COLUMNS = [
    ("p2y_min", "p2y_min [m]", ".2f"), ("starts", "starts", "d"), ("safe", "safe", "d"),
    ("safe_and_reached", "safe, within 0.25 rad of th_d", "d"),
    ("median_room", "median lowest p2y - p2y_min [m]", ".4f"),
    ("final_errors", "|th - th_d| at the end [rad]", {"join": " ", "format": ""}),  # each as rounded (str())
]


def write_docs(page: Path, command: str, wall_s: float, report: dict) -> None:
    """The tables into ``page``'s ``fig4`` block (and ``fig4-starts`` with perturbed starts), their documents in
    ``page``'s data/."""
    write_block(page, "fig4", [table("", report["runs"], COLUMNS), (
        f"The CLF-QP ignores the limit and is scored against the first. Margin {report['margin']:g} m; `infeasible`: "
        "steps where the ECBF row could not be met and the least-violating action was applied.")], command, wall_s)
    if "perturbed_starts" in report:
        ensemble = report["perturbed_starts"]
        write_block(page, "fig4-starts", [table("", ensemble["limits"], START_COLUMNS), (
            f"The default start and {ensemble['limits'][0]['starts'] - 1} moved by {ensemble['perturbation']:g} "
            "times a standard normal in every state, per limit. Safe: no step below the limit and every QP "
            "feasible.")], command, wall_s)


def plot(runs, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 8))
    ax_theta1, ax_theta2 = fig.add_subplot(2, 3, 1), fig.add_subplot(2, 3, 2)
    ax_tau1, ax_tau2 = fig.add_subplot(2, 3, 4), fig.add_subplot(2, 3, 5)
    ax_path = fig.add_subplot(1, 3, 3)
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, len(runs)))
    for (name, p2y_min, env, trajectory), colour in zip(runs, colours):
        style = "--" if name == "CLF-QP" else "-"
        label = name if name == "CLF-QP" else f"ECBF, p2y_min = {p2y_min:g}"
        t = trajectory.times
        ax_theta1.plot(t, trajectory.states[:, 0], style, color=colour, label=label)
        ax_theta2.plot(t, trajectory.states[:, 1], style, color=colour, label=label)
        ax_tau1.plot(t[1:], trajectory.actions[:, 0], style, color=colour, lw=0.8, label=label)
        ax_tau2.plot(t[1:], trajectory.actions[:, 1], style, color=colour, lw=0.8, label=label)
        path_xy = np.array([env.unwrapped.end_effector(x) for x in trajectory.states[::10]])
        ax_path.plot(path_xy[:, 0], path_xy[:, 1], style, color=colour, label=label)
        if name != "CLF-QP":
            ax_path.axhline(p2y_min, color=colour, lw=0.8, ls=":")
    lowest = min(p2y_min for name, p2y_min, _, _ in runs if name != "CLF-QP")
    ax_path.axhspan(-2.2, lowest, color="red", alpha=0.12, label=f"forbidden below {lowest:g} m")
    ax_path.set_xlim(-2.2, 2.2), ax_path.set_ylim(-2.2, 2.2), ax_path.set_aspect("equal")
    ax_path.set_xlabel("p2x [m]"), ax_path.set_ylabel("p2y [m]"), ax_path.set_title("end-effector path")
    ax_path.legend(fontsize=7, loc="upper right")
    for ax, label in ((ax_theta1, "theta1 [rad]"), (ax_theta2, "theta2 [rad]"), (ax_tau1, "tau1 [N m]"),
                      (ax_tau2, "tau2 [N m]")):
        ax.set_ylabel(label)
        ax.set_xlabel("time [s]")
    ax_theta1.legend(fontsize=7)
    fig.suptitle("ElasticTwoLink-v0: CLF-QP vs ECBF-CLF-QP (paper Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--limits", type=float, nargs="+", default=[-1.0, -0.8, -0.65, -0.5],
                        help="limits p2y_min [m] for the ECBF-CLF-QP runs (default: -1.0 -0.8 -0.65 -0.5)")
    parser.add_argument("--poles", type=float, nargs="+", default=PAPER_POLES,
                        help="ECBF poles (default: the paper's -[5 5.5 6 10])")
    parser.add_argument("--horizon", type=float, default=15.0, help="episode length [s] (default 15)")
    parser.add_argument("--dt", type=float, default=0.0005, help="control period [s] (default 0.0005)")
    parser.add_argument("--margin", type=float, default=0.005,
                        help="tighten the barrier by this much [m] against the 0.5 ms sampling (default 0.005; "
                             "0 is the paper's bare condition, which rides the limit with breaches of about 1 mm)")
    parser.add_argument("--slack-weight", type=float, default=None,
                        help="CLF slack weight p (default: the environment's setting in agents.PAPER_CLF_SETTINGS)")
    parser.add_argument("--perturbed-starts", type=int, default=0,
                        help="also run the ECBF-CLF-QP from this many starts per limit (the default one and "
                             "N - 1 moved by --perturbation) and tabulate how often each outcome occurs")
    parser.add_argument("--perturbation", type=float, default=1e-9,
                        help="scale of the moved starts' offset, in every state's units (default 1e-9)")
    parser.add_argument("--out", type=Path, default=Path("results/fig4"), help="output folder")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="also write the tables as markdown into PAGE's fig4 and fig4-starts blocks")
    started = time.perf_counter()
    args = parser.parse_args(argv)

    rows, runs = run(args.limits, args.poles, args.margin, args.slack_weight, horizon=args.horizon, dt=args.dt)
    print(format_table(rows, COLUMNS))
    report = {"poles": args.poles, "margin": args.margin, "slack_weight": args.slack_weight, "runs": rows}
    if args.perturbed_starts:
        if args.perturbed_starts < 1:
            parser.error("--perturbed-starts must be a positive integer")
        starts = perturbed_starts(args.limits, args.poles, args.perturbed_starts, args.perturbation, args.margin,
                                 args.slack_weight, horizon=args.horizon, dt=args.dt)
        print(f"\nECBF-CLF-QP from {args.perturbed_starts} starts per limit (moved by {args.perturbation:g}):")
        print(format_table(starts, START_COLUMNS))
        report["perturbed_starts"] = {"perturbation": args.perturbation, "limits": starts}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fig4.json").write_text(json.dumps(report, indent=2))
    if not args.no_plot:
        plot(runs, args.out / "fig4_elastic_two_link.png")
        print(f"saved {args.out / 'fig4_elastic_two_link.png'}")
    if args.write_docs is not None:
        command = command_line("python scripts/reproduce_fig4.py", sys.argv[1:] if argv is None else argv)
        write_docs(args.write_docs, command, time.perf_counter() - started, report)
    return rows


if __name__ == "__main__":
    main()
