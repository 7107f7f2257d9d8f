"""Reproduce the paper's Fig. 4: CLF-QP against ECBF-CLF-QP on ElasticTwoLink-v0 for several limits p2y_min.

    python scripts/reproduce_fig4.py                        # limits -1.0 -0.8 -0.65 -0.5, writes results/fig4/
    python scripts/reproduce_fig4.py --controller limit-aware   # the ECBF-CLF-QP without the deadlock
    python scripts/reproduce_fig4.py --limits -1 -0.9 -0.8 -0.75 -0.7 -0.65 -0.6 -0.55 -0.5    # the sweep
    python scripts/reproduce_fig4.py --perturbed-starts 10   # also 9 starts moved by about 1e-9 per limit
    python scripts/reproduce_fig4.py --candidates 4 --limits -1 -0.6 -0.3   # the deadlock's fixes side by side
    python scripts/reproduce_fig4.py --perturbed-starts 10 --write-docs docs/results.md   # the tables of the docs

Two ECBF-CLF-QPs (``--controller``, :data:`CONTROLLERS`): ``paper`` (the default) is eq. (42) as the paper gives
it, the CLF regulating y = theta - theta_d with the paper's poles -[5 5.5 6 10]; ``limit-aware`` (the default of
:class:`agents.ECBFCLFQP`) tracks a reference planned against the barrier (:mod:`agents.reference`), with poles
twice the paper's and the CLF rate 3. ``--candidates N`` runs every fix of the CBF-CLF deadlock that was measured
(:data:`CANDIDATES`) from N starts per limit.

The closed loop of the paper's controller is chaotic: a start moved by 1e-9 (or any change of rounding) can change
which runs reach theta_d. ``--perturbed-starts N`` measures how often each outcome occurs over N starts per limit
(the default start and N - 1 moved by ``--perturbation`` times a standard normal in every state; seeded).

The arm swings from theta = [-pi, 0] to theta_d = [pi, 0] through the bottom; the ECBF keeps the end effector
above p2y_min. Prints a table (lowest p2y, peak torques, final angle error per run), writes ``fig4.json`` and saves
``fig4_elastic_two_link.png`` (link angles, torques, and the end-effector path with the forbidden region);
``--write-docs PAGE`` writes the same rows as markdown tables into PAGE's blocks (``fig4`` and ``fig4-starts`` for
the paper's controller, ``fig4-limit-aware`` and ``fig4-limit-aware-starts`` for the limit-aware one,
``fig4-candidates``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents import CLFQP, ECBFCLFQP, rollout
from agents.report import command_line, format_table, table, write_block
from safe_envs.paper import ELASTIC_TWO_LINK_POLES

PAPER_POLES = list(ELASTIC_TWO_LINK_POLES)  # p_b = -[5 5.5 6 10] (Sec. IV.B)
FAST_POLES = [2.0 * pole for pole in PAPER_POLES]

#: The ECBF-CLF-QPs of ``--controller``: the keywords of :class:`agents.ECBFCLFQP` (besides margin and poles).
CONTROLLERS = {
    "limit-aware": {"reference": "limit-aware"},
    "paper": {"reference": None},
}
#: Their default poles.
CONTROLLER_POLES = {"limit-aware": FAST_POLES, "paper": PAPER_POLES}
#: The fixes of the CBF-CLF deadlock measured side by side (``--candidates``), in the order of the table: each is
#: the keywords of :class:`agents.ECBFCLFQP` over the 5 mm margin. The CLF rate is 1 unless given (3 with a
#: reference, agents.clf_qp.REFERENCE_CLF_SETTINGS).
CANDIDATES = {
    "paper (constant target, paper poles, p = 100)": {"reference": None, "poles": PAPER_POLES},
    "paper, CLF slack weight p = 1e6": {"reference": None, "poles": PAPER_POLES, "slack_weight": 1e6},
    "constant target, poles x2": {"reference": None, "poles": FAST_POLES},
    "constant target, poles x2, CLF rate 3": {"reference": None, "poles": FAST_POLES, "decay_rate": 3.0},
    "limit-aware reference, paper poles": {"reference": "limit-aware", "poles": PAPER_POLES},
    "limit-aware reference, poles x2, CLF rate 1": {"reference": "limit-aware", "poles": FAST_POLES,
                                                     "decay_rate": 1.0},
    "limit-aware reference, poles x2 (default)": {"reference": "limit-aware", "poles": FAST_POLES},
}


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


def controller_settings(name: str, poles=None, margin=0.0, slack_weight=None) -> dict:
    """The keywords of :class:`agents.ECBFCLFQP` for the controller ``name`` of :data:`CONTROLLERS` (its poles
    unless given)."""
    return {**CONTROLLERS[name], "poles": CONTROLLER_POLES[name] if poles is None else poles, "margin": margin,
            **({} if slack_weight is None else {"slack_weight": slack_weight})}


def controller(env, name: str, poles=None, margin=0.0, slack_weight=None) -> ECBFCLFQP:
    """The ECBF-CLF-QP ``name`` of :data:`CONTROLLERS` on ``env``."""
    return ECBFCLFQP(env, **controller_settings(name, poles, margin, slack_weight))


def run(limits, name, poles=None, margin=0.0, slack_weight=None, **env_kwargs):
    """The CLF-QP once (scored against the first limit) and the ECBF-CLF-QP ``name`` for each limit."""
    rows, runs = [], []
    env = gym.make("ElasticTwoLink-v0", **{**env_kwargs, "p2y_min": limits[0]})
    trajectory = rollout(env, CLFQP(env, slack_weight=slack_weight))
    rows.append(summarise("CLF-QP", limits[0], env, trajectory))
    runs.append(("CLF-QP", limits[0], env, trajectory))
    for p2y_min in limits:
        env = gym.make("ElasticTwoLink-v0", **{**env_kwargs, "p2y_min": p2y_min})
        trajectory = rollout(env, controller(env, name, poles, margin, slack_weight))
        rows.append(summarise("ECBF-CLF-QP", p2y_min, env, trajectory))
        runs.append(("ECBF-CLF-QP", p2y_min, env, trajectory))
    return rows, runs


def _one_start(job) -> dict:
    """One ECBF-CLF-QP run from a given start (a worker's job): its summary, with when it last was ``reached``
    rad or more from theta_d."""
    settings, p2y_min, start, reached, env_kwargs = job
    warnings.simplefilter("ignore")  # Corollary 2 and default-settings warnings, once per worker, not per run
    env = gym.make("ElasticTwoLink-v0", **{**env_kwargs, "p2y_min": p2y_min})
    trajectory = rollout(env, ECBFCLFQP(env, **settings), options={"state": start})
    row = summarise("ECBF-CLF-QP", p2y_min, env, trajectory)
    distance = np.linalg.norm(trajectory.states[:, :2] - np.asarray(env.unwrapped.params.theta_target), axis=1)
    away = np.nonzero(distance >= reached)[0]
    row["reached_at"] = (None if len(away) and away[-1] == len(distance) - 1
                         else float(trajectory.times[away[-1] + 1]) if len(away) else 0.0)
    return row


def _starts(env_kwargs, n_starts: int, perturbation: float, rng) -> list[np.ndarray]:
    initial = gym.make("ElasticTwoLink-v0", **env_kwargs).unwrapped.initial_state
    return [initial + (perturbation * rng.standard_normal(8) if index else 0.0) for index in range(n_starts)]


def perturbed_starts(limits, settings: dict, n_starts: int, perturbation: float, seed=0, reached=0.1, workers=1,
                     **env_kwargs) -> list[dict]:
    """The ECBF-CLF-QP with keywords ``settings`` from ``n_starts`` starts per limit (the default one first): one
    summary row per limit.

    A run *reaches* theta_d when it ends within ``reached`` rad of it, is *safe* when no step is below the limit
    and every QP was feasible. The runs go to ``workers`` processes.
    """
    rng = np.random.default_rng(seed)
    jobs = [(settings, p2y_min, start, reached, env_kwargs) for p2y_min in limits
            for start in _starts(env_kwargs, n_starts, perturbation, rng)]
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            outcomes = pool.map(_one_start, jobs, chunksize=1)
    else:
        outcomes = [_one_start(job) for job in jobs]
    table = []
    for index, p2y_min in enumerate(limits):
        runs = outcomes[index * n_starts:(index + 1) * n_starts]
        safe = [row["violation_steps"] == 0 and row["infeasible_steps"] == 0 for row in runs]
        times = [row["reached_at"] for ok, row in zip(safe, runs) if ok and row["final_angle_error"] < reached]
        table.append({
            "p2y_min": p2y_min, "starts": n_starts, "safe": sum(safe),
            "safe_and_reached": len(times),
            "latest_reached_at": max(times) if len(times) == n_starts else None,
            "median_room": float(np.median([row["lowest_p2y"] - p2y_min for row in runs])),
            "peak_torque": float(max(max(row["peak_tau1"], row["peak_tau2"]) for row in runs)),
            "final_errors": [round(row["final_angle_error"], 3) for row in runs],
            "runs": runs,
        })
    return table


def candidates(limits, n_starts: int, perturbation: float, margin: float, seed=0, reached=0.1, workers=1,
               **env_kwargs) -> list[dict]:
    """Every fix of :data:`CANDIDATES`, bare (no certificate), from ``n_starts`` starts per limit: one row per
    candidate."""
    rows = []
    for name, settings in CANDIDATES.items():
        # The bare QPs (backup=None): the deadlock is the controller's, and the certificate would hide how it fails.
        table = perturbed_starts(limits, {**settings, "margin": margin, "backup": None}, n_starts, perturbation,
                                 seed, reached, workers, **env_kwargs)
        runs = [row for level in table for row in level["runs"]]
        rows.append({
            "candidate": name,
            "per_limit": " ".join(f"{level['safe_and_reached']}/{level['starts']}" for level in table),
            "safe": sum(level["safe"] for level in table), "runs": len(runs),
            "reached": sum(level["safe_and_reached"] for level in table),
            "peak_torque": float(max(level["peak_torque"] for level in table)),
            "median_room": float(np.median([row["lowest_p2y"] - row["p2y_min"] for row in runs])),
        })
    return rows


COLUMNS = [
    ("controller", "controller", "s"), ("p2y_min", "p2y_min [m]", ".2f"),
    ("lowest_p2y", "lowest p2y [m]", ".4f"), ("peak_tau1", "peak |tau1| [N m]", ".1f"),
    ("peak_tau2", "peak |tau2| [N m]", ".1f"), ("final_theta1", "final th1", ".3f"),
    ("final_theta2", "final th2", ".3f"), ("final_angle_error", "|th - th_d| [rad]", ".3f"),
    ("violation_steps", "steps below", "d"), ("infeasible_steps", "infeasible", "d"),
]
#: The paper's controller's table of perturbed starts (reached: within 0.25 rad at the end).
PAPER_START_COLUMNS = [
    ("p2y_min", "p2y_min [m]", ".2f"), ("starts", "starts", "d"), ("safe", "safe", "d"),
    ("safe_and_reached", "safe, within 0.25 rad of th_d", "d"),
    ("median_room", "median lowest p2y - p2y_min [m]", ".4f"),
    ("final_errors", "|th - th_d| at the end [rad]", {"join": " ", "format": ""}),  # each as rounded (str())
]
#: Within this of theta_d [rad] at the end, a run reached it: the paper's controller's table, and the others'.
REACHED = {"paper": 0.25, "limit-aware": 0.1}
START_COLUMNS = [
    ("p2y_min", "p2y_min [m]", ".2f"), ("starts", "starts", "d"), ("safe", "safe", "d"),
    ("safe_and_reached", "safe and within 0.1 rad of th_d at the end", "d"),
    ("latest_reached_at", "all within 0.1 rad by [s]", ".1f"),
    ("median_room", "median lowest p2y - p2y_min [m]", ".4f"), ("peak_torque", "peak |tau| [N m]", ".0f"),
    ("final_errors", "|th - th_d| at the end [rad]", {"join": " ", "format": ""}),  # each as rounded (str())
]
CANDIDATE_COLUMNS = [
    ("candidate", "ECBF-CLF-QP", "s"), ("per_limit", "safe and within 0.1 rad, per limit", "s"),
    ("safe", "safe runs", "d"), ("reached", "safe and within 0.1 rad", "d"), ("runs", "runs", "d"),
    ("peak_torque", "peak |tau| [N m]", ".0f"), ("median_room", "median lowest p2y - p2y_min [m]", ".4f"),
]
#: The docs' blocks of each controller: the single runs', the perturbed starts'.
BLOCKS = {"paper": ("fig4", "fig4-starts"), "limit-aware": ("fig4-limit-aware", "fig4-limit-aware-starts")}


def write_docs(page: Path, command: str, wall_s: float, report: dict) -> None:
    """The tables into ``page``'s blocks of the controller (:data:`BLOCKS`; ``fig4-candidates`` with
    ``--candidates``), their documents in ``page``'s data/."""
    if "candidates" in report:
        found = report["candidates"]
        write_block(page, "fig4-candidates", [table("", found["rows"], CANDIDATE_COLUMNS), (
            f"At the limits {' '.join(f'{limit:g}' for limit in found['limits'])} m (in that order in the second "
            f"column), from {found['starts']} starts each (the default and {found['starts'] - 1} moved by "
            f"{found['perturbation']:g}), each QP bare (backup=None: the deadlock is the controller's), margin "
            f"{report['margin']:g} m, 15 s. Safe: no step below the limit and every QP feasible.")], command, wall_s)
        return
    name = report["controller"]
    runs_block, starts_block = BLOCKS[name]
    write_block(page, runs_block, [table("", report["runs"], COLUMNS), (
        f"The {name} ECBF-CLF-QP (poles {report['poles']}). The CLF-QP ignores the limit and is scored against the "
        f"first. Margin {report['margin']:g} m; `infeasible`: steps where the ECBF row could not be met and the "
        "least-violating action was applied.")], command, wall_s)
    if "perturbed_starts" in report:
        ensemble = report["perturbed_starts"]
        columns = PAPER_START_COLUMNS if name == "paper" else START_COLUMNS
        write_block(page, starts_block, [table("", ensemble["limits"], columns), (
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
    parser.add_argument("--controller", choices=sorted(CONTROLLERS), default="paper",
                        help="the ECBF-CLF-QP (default paper: eq. (42) with the constant target and the paper's "
                             "poles; limit-aware: agents.ECBFCLFQP's default, with poles twice the paper's)")
    parser.add_argument("--limits", type=float, nargs="+", default=[-1.0, -0.8, -0.65, -0.5],
                        help="limits p2y_min [m] for the ECBF-CLF-QP runs (default: -1.0 -0.8 -0.65 -0.5)")
    parser.add_argument("--poles", type=float, nargs="+", default=None,
                        help="ECBF poles (default: the controller's, the paper's -[5 5.5 6 10] or twice them)")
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
    parser.add_argument("--candidates", type=int, default=0, metavar="N",
                        help="also run every candidate fix of the deadlock (CANDIDATES) from N starts per limit")
    parser.add_argument("--perturbation", type=float, default=1e-9,
                        help="scale of the moved starts' offset, in every state's units (default 1e-9)")
    parser.add_argument("--workers", type=int, default=1, help="processes for the runs from several starts")
    parser.add_argument("--out", type=Path, default=Path("results/fig4"), help="output folder")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="also write the tables as markdown into PAGE's blocks of the controller")
    started = time.perf_counter()
    args = parser.parse_args(argv)
    if args.perturbed_starts < 0 or args.candidates < 0 or args.workers < 1:
        parser.error("--perturbed-starts and --candidates must be non-negative and --workers positive")
    poles = CONTROLLER_POLES[args.controller] if args.poles is None else args.poles
    env_kwargs = {"horizon": args.horizon, "dt": args.dt}
    if args.candidates:
        if args.perturbed_starts or args.poles is not None or args.slack_weight is not None:
            parser.error("--candidates runs the candidates alone, each with its own poles and slack weight: leave out "
                         "--perturbed-starts, --poles and --slack-weight")
        found = candidates(args.limits, args.candidates, args.perturbation, args.margin, workers=args.workers,
                           **env_kwargs)
        print("The deadlock's candidate fixes:")
        print(format_table(found, CANDIDATE_COLUMNS))
        report = {"margin": args.margin, "candidates": {"limits": args.limits, "starts": args.candidates,
                                                         "perturbation": args.perturbation, "rows": found}}
        _save(args, argv, started, report, "fig4_candidates.json")
        return found

    rows, runs = run(args.limits, args.controller, poles, args.margin, args.slack_weight, **env_kwargs)
    print(format_table(rows, COLUMNS))
    report = {"controller": args.controller, "poles": poles, "margin": args.margin,
              "slack_weight": args.slack_weight, "runs": rows}
    if args.perturbed_starts:
        settings = controller_settings(args.controller, poles, args.margin, args.slack_weight)
        starts = perturbed_starts(args.limits, settings, args.perturbed_starts, args.perturbation,
                                  reached=REACHED[args.controller], workers=args.workers, **env_kwargs)
        print(f"\nECBF-CLF-QP ({args.controller}) from {args.perturbed_starts} starts per limit (moved by "
              f"{args.perturbation:g}):")
        print(format_table(starts, PAPER_START_COLUMNS if args.controller == "paper" else START_COLUMNS))
        report["perturbed_starts"] = {"perturbation": args.perturbation, "limits": starts}
    if not args.no_plot:
        args.out.mkdir(parents=True, exist_ok=True)
        plot(runs, args.out / "fig4_elastic_two_link.png")
        print(f"saved {args.out / 'fig4_elastic_two_link.png'}")
    _save(args, argv, started, report, "fig4.json")
    return rows


def _save(args, argv, started: float, report: dict, name: str) -> None:
    """``report`` as ``name`` in ``--out``, and into the docs' blocks with ``--write-docs``."""
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / name).write_text(json.dumps(report, indent=2))
    if args.write_docs is not None:
        command = command_line("python scripts/reproduce_fig4.py", sys.argv[1:] if argv is None else argv)
        write_docs(args.write_docs, command, time.perf_counter() - started, report)


if __name__ == "__main__":
    main()
