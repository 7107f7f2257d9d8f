"""Compare the CLF-QP and PPO baselines against their ECBF-filtered versions (the project's main job).

    python train.py                                   # CartSpring-v0, all seven methods, seed 0
    python train.py --seed 0 1 2 --timesteps 100000   # more seeds, a larger PPO budget
    python train.py --env ElasticTwoLink-v0            # the arm: 15 s episodes, 150000 agent steps per PPO run
    python train.py --seed 0 1 2 3 --backend ray --workers 2   # the same grid as Ray tasks (the ray extra)
    python train.py --methods ppo ppo_lag ppo+ecbf --seed 0 1 2 3 4 --write-docs docs/rl_comparison.md
    python train.py --bare-ecbf                       # every filter without its certificate (the paper's bare ECBF)
    python train.py --backup-horizon 10 --certificate-between-samples   # the filters' options: "the safety filters"

Methods (all by default): clf_qp, clf_qp+ecbf, ecbf_clf_qp, ppo, ppo+ecbf, ppo@ecbf and ppo_lag (PPO-Lagrangian,
agents/ppo_lagrangian.py); see agents/comparison.py; the grid of jobs behind them is agents/grid.py. Writes
DIR/report.json (report["methods"][name][metric], with 95 % bootstrap intervals over the seeds), prints the same as
a table, and saves DIR/learning_curves.png, DIR/evaluation.png and DIR/pareto.png (return against training
violations); --write-docs also writes the table, as markdown, into a page.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import shutil
import sys
import time
from pathlib import Path

import safe_envs  # noqa: F401  (registers the environments)
from agents.comparison import DEFAULT_METHODS, FILTERS, METHODS, SETUPS, summarise_runs
from agents.grid import Job, PPOSettings, code_digest, plan_jobs, run_grid
from agents.filter_description import describe_filter
from agents.report import command_line, format_table, table, write_block
from agents.statistics import pareto_front

COLUMNS = [
    ("method", "method", "s"), ("return_mean", "return", ".2f"), ("return_std", "± std", ".2f"),
    ("return_ci", "return 95% CI", "[{0:.2f}, {1:.2f}]"), ("violations_train", "viol. train", "d"),
    ("violations_train_mean", "viol. train/seed", ".0f"),
    ("violations_train_ci", "viol. train 95% CI", "[{0:.0f}, {1:.0f}]"),
    ("violations_eval", "viol. eval", "d"),
    ("max_breach", "max breach", ".4f"), ("intervention_rate", "interv. eval", ".3f"),
    ("intervention_rate_train", "interv. train", ".3f"), ("infeasible_train", "infeas. train", "d"),
    ("infeasible_eval", "infeas. eval", "d"), ("takeover_rate_train", "takeover train", ".3f"),
    ("takeover_rate", "takeover eval", ".3f"), ("wall_s", "wall [s]", ".1f"),
]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", choices=sorted(SETUPS), default=["CartSpring-v0"],
                        help="environment id(s); with several, each writes DIR/<id>/ (default CartSpring-v0)")
    parser.add_argument("--timesteps", type=int, default=None,
                        help="agent steps per PPO run (default: "
                             + ", ".join(f"{setup.timesteps} on {env_id}" for env_id, setup in SETUPS.items()) + ")")
    parser.add_argument("--seed", type=int, nargs="+", default=[0], help="one or more seeds (default 0)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(DEFAULT_METHODS),
                        help="methods to run (default all)")
    parser.add_argument("--out", type=Path, default=Path("results/train"), help="output folder")
    parser.add_argument("--device", default="cpu", help="torch device for PPO (default cpu)")
    parser.add_argument("--n-envs", type=int, default=1, help="environments PPO collects from (default 1)")
    parser.add_argument("--vec-env", choices=["dummy", "subproc"], default="dummy",
                        help="SB3 DummyVecEnv (in turn, in this process; default) or SubprocVecEnv (a process each)")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch threads per PPO run (default 1, fastest for these small networks; "
                             "0: torch's default)")
    parser.add_argument("--horizon", type=float, default=None,
                        help="episode length [s] for every method (default: 20 for CartSpring-v0, 15 for "
                             "ElasticTwoLink-v0)")
    parser.add_argument("--intervention-penalty", type=float, default=0.0,
                        help="ppo+ecbf: reward minus this times the squared normalised correction (default 0)")
    parser.add_argument("--tracking-penalty", type=float, default=None, metavar="W",
                        help="every PPO method: train on the reward minus W |y|_1 per second, y the tracking "
                             "output (theta - theta_d on the arm; agents/rewards.py); evaluation scores the "
                             "environment's own reward (default: "
                             + ", ".join(f"{setup.tracking_penalty:g} on {env_id}" for env_id, setup in SETUPS.items())
                             + ")")
    parser.add_argument("--learn-from", choices=["nominal", "filtered"], default="nominal",
                        help="ppo+ecbf: store the policy's own action (default) or the filtered one in PPO's buffer")
    parser.add_argument("--cost-limit", type=float, default=0.0,
                        help="ppo_lag: limit on the mean episode cost [violating control steps per episode] "
                             "(default 0)")
    parser.add_argument("--multiplier-lr", type=float, default=0.001,
                        help="ppo_lag: the Lagrange multiplier's dual-ascent step per rollout (default 0.001)")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PATH",
                        help="also write the table as markdown into PATH, between the markers "
                             "<!-- train.py DIR:begin --> and <!-- train.py DIR:end --> (DIR: the run's output folder, "
                             "--out or --out/ENV; added at the end if absent)")
    _add_filter_arguments(parser)
    parser.add_argument("--resume", action="store_true",
                        help="load the jobs already finished in DIR/jobs by an earlier run with the same settings and "
                             "code, and run only the others (every run keeps each job's result there as it ends)")
    parser.add_argument("--tensorboard", action="store_true", help="write TensorBoard logs to DIR/tensorboard")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar while PPO trains")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNGs")
    parser.add_argument("--backend", choices=["local", "ray"], default="local",
                        help="run the grid's jobs in this process (default) or as Ray tasks (the ray extra)")
    parser.add_argument("--ray-address", default=None,
                        help="with --backend ray: the cluster to join (e.g. auto or ray://head:10001); "
                             "default a local Ray")
    parser.add_argument("--workers", type=int, default=None,
                        help="with --backend ray and no address: local worker processes (default: all cores)")
    args = parser.parse_args(argv)
    if args.timesteps is not None and args.timesteps < 1:
        parser.error("--timesteps must be a positive integer")
    if args.n_envs < 1:
        parser.error("--n-envs must be a positive integer")
    if not (math.isfinite(args.cost_limit) and args.cost_limit >= 0):
        parser.error(f"--cost-limit must be a finite number >= 0; got {args.cost_limit}")
    if not (math.isfinite(args.multiplier_lr) and args.multiplier_lr > 0):
        parser.error(f"--multiplier-lr must be a finite number > 0; got {args.multiplier_lr}")
    if args.tracking_penalty is not None and not (math.isfinite(args.tracking_penalty)
                                                  and args.tracking_penalty >= 0):
        parser.error(f"--tracking-penalty must be a finite number >= 0; got {args.tracking_penalty}")
    _check_filter_arguments(parser, args)
    return args


def _own_barriers(env_id: str) -> list:
    """The environment's own barrier (the entries of barrier None) in each filter of the setup: its
    wrappers.BarrierOptions."""
    setup = SETUPS[env_id]
    return [entry for name in FILTERS for entry in getattr(setup, name).barriers if entry.barrier is None]


def _own_barrier_degrees(env_id: str) -> set[int]:
    """The relative degrees of the environment's own barrier in the setup's filters (the number of its poles)."""
    return {len(entry.poles) for entry in _own_barriers(env_id) if entry.poles is not None}


def _per_env(describe) -> str:
    """``describe(env_id)`` for every setup, for the help: "A on CartSpring-v0, B on ElasticTwoLink-v0", or "A"
    where every setup gives A."""
    texts = {env_id: describe(env_id) for env_id in SETUPS}
    if len(set(texts.values())) == 1:
        return next(iter(texts.values()))
    return ", ".join(f"{text} on {env_id}" for env_id, text in texts.items())


def _add_filter_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of the safety filters' options (wrappers.FilterOptions); unset, each keeps the setup's value."""
    group = parser.add_argument_group(
        "the safety filters",
        "Each flag changes every filter of the run (wrappers.FilterOptions): the controller filter (the wrapper\n"
        "around the CLF-QP, the ECBF-CLF-QP's rows and certificate) and the learning filter (PPO's, in training and\n"
        "in evaluation). Unset, a filter keeps its setup's value (agents.comparison.SETUPS; A/B below: the\n"
        "controller filter's/the learning filter's).")

    def setting(read):  # one value per setup, or the controller filter's/the learning filter's
        return _per_env(lambda env_id: "/".join(dict.fromkeys(str(read(getattr(SETUPS[env_id], name)))
                                                                for name in FILTERS)))

    group.add_argument("--poles", type=float, nargs="+", metavar="P",
                       help="the ECBF poles of the environment's barrier [1/s], negative, one per derivative up to "
                            "its relative degree ("
                            + _per_env(lambda env_id: "/".join(map(str, sorted(_own_barrier_degrees(env_id)))))
                            + "); a filter's further barriers (the arm's learning filter's motor speeds) keep theirs")
    group.add_argument("--margin", type=float, metavar="M",
                       help="tighten the environment's barrier to B - M, M >= 0 [its units: m on both] (default "
                            + _per_env(lambda env_id: "/".join(dict.fromkeys(f"{entry.margin:g}"
                                                                             for entry in _own_barriers(env_id))))
                            + ")")
    group.add_argument("--metric", choices=["input", "output"],
                       help="what 'closest to the nominal action' means for the wrappers (default "
                            + setting(lambda options: options.metric)
                            + "); the ECBF-CLF-QP has no nominal action and keeps input")
    group.add_argument("--on-corollary2-failure", choices=["warn", "raise", "ignore"],
                       help="what a filter does when a start fails Corollary 2 for its poles (default "
                            + setting(lambda options: options.on_corollary2_failure) + ")")
    group.add_argument("--controller-reference", choices=["paper", "limit-aware"], default=None,
                       help="what the CLF of clf_qp+ecbf and ecbf_clf_qp tracks: paper (default), the constant "
                            "target of eqs. 13 and 42; limit-aware, a reference planned against the controller "
                            "filter's barriers (agents.reference; ElasticTwoLink-v0; give --poles fast enough for "
                            "the moves to fit the episode)")
    group.add_argument("--bare-ecbf", action="store_true",
                       help="the filters without their backup certificate (backup=None): the paper's bare ECBF, "
                            "to measure what the certificate costs in return and buys in safety")
    group.add_argument("--model-error", type=float, default=None, metavar="F",
                       help="domain randomisation and its declaration: each episode's true physical parameters are "
                            "drawn uniformly within nominal (1 +- F), and every certified filter is told the nominal "
                            "model and that box (model_error=F, the robust certificate; CartSpring-v0)")
    group.add_argument("--backup-horizon", type=float, metavar="S",
                       help="the certificate's longest backup rollout [s], > 0 (default: the backup's own)")
    group.add_argument("--certificate-margin", type=float, metavar="M",
                       help="what every barrier must keep at each sample of a certified trajectory [barrier units], "
                            ">= 0 (default " + setting(lambda options: f"{options.certificate.margin:g}") + ")")
    group.add_argument("--backup-blend-steps", type=int, metavar="N",
                       help="the certificates bisect N >= 0 times toward a refused answer from the backup action "
                            "(default " + setting(lambda options: options.certificate.blend_steps)
                            + "; 0: the backup action)")
    group.add_argument("--certificate-between-samples", action="store_true", default=None,
                       help="the certificates also certify each control period between its samples (Hermite "
                            "interpolants of the barriers)")


#: The certificate's flags (argparse's names for them): --bare-ecbf removes what they set.
CERTIFICATE_FLAGS = ("backup_horizon", "certificate_margin", "backup_blend_steps", "certificate_between_samples")
#: The flags that are the filters' shorthand keywords themselves (wrappers.filter_options.SHORTHAND).
SHORTHAND_FLAGS = ("metric", "on_corollary2_failure", *CERTIFICATE_FLAGS)


def _check_filter_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse filter flags that no filter of the run could take, naming the flag."""
    if args.poles is not None:
        if not all(math.isfinite(pole) and pole < 0 for pole in args.poles):
            parser.error(f"--poles must be finite negative numbers [1/s]; got {args.poles}")
        for env_id in args.env:
            for degree in sorted(_own_barrier_degrees(env_id)):
                if degree != len(args.poles):
                    parser.error(f"--poles gives {len(args.poles)} poles; the barrier of {env_id} has relative degree "
                                 f"{degree}: give {degree}, one per derivative")
    if args.margin is not None and not (math.isfinite(args.margin) and args.margin >= 0):
        parser.error(f"--margin must be a finite number >= 0; got {args.margin}")
    if args.backup_horizon is not None and not (math.isfinite(args.backup_horizon) and args.backup_horizon > 0):
        parser.error(f"--backup-horizon must be a finite time > 0 [s]; got {args.backup_horizon}")
    if args.certificate_margin is not None and not (math.isfinite(args.certificate_margin)
                                                    and args.certificate_margin >= 0):
        parser.error(f"--certificate-margin must be a finite number >= 0; got {args.certificate_margin}")
    if args.backup_blend_steps is not None and args.backup_blend_steps < 0:
        parser.error(f"--backup-blend-steps must be an integer >= 0; got {args.backup_blend_steps}")
    if args.model_error is not None:
        if not (math.isfinite(args.model_error) and 0 <= args.model_error < 1):
            parser.error(f"--model-error must be a fraction in [0, 1) (0.2 for +-20 %); got {args.model_error}")
        unsupported = [env_id for env_id in args.env if env_id != "CartSpring-v0"]
        if unsupported and not args.bare_ecbf:
            parser.error(f"--model-error: the robust certificate covers CartSpring-v0 only (linear plants stepped "
                         f"exactly); {unsupported[0]} has none (add --bare-ecbf for its bare ECBF under the same "
                         "randomisation)")
    if args.controller_reference == "limit-aware":
        unsupported = [env_id for env_id in args.env if env_id not in ("ElasticTwoLink-v0",)]
        if unsupported:
            parser.error(f"--controller-reference limit-aware needs the plant's candidate paths "
                         f"(agents.clf_qp.REFERENCE_PATHS): {unsupported[0]} has none")
    if args.bare_ecbf:
        for name in CERTIFICATE_FLAGS:
            if getattr(args, name) is not None:
                parser.error(f"--{name.replace('_', '-')} sets the certificate behind the filters, which --bare-ecbf "
                             "removes")


def filter_changes(args: argparse.Namespace, env_id: str) -> dict:
    """What the filter flags change in each filter of ``env_id``'s setup: ``{filter: {shorthand keyword: value}}``
    (:func:`agents.grid.plan_jobs`'s ``filter_changes``); --poles and --margin are the environment's own barrier's,
    so a filter's further barriers keep their poles and margins."""
    common = {name: getattr(args, name) for name in SHORTHAND_FLAGS if getattr(args, name) is not None}
    if args.bare_ecbf:
        common["backup"] = None
    elif args.model_error:
        common["model_error"] = args.model_error
    changes = {}
    for name in FILTERS:
        barriers = getattr(SETUPS[env_id], name).barriers
        changes[name] = dict(common)
        if args.poles is not None:
            changes[name]["poles"] = [args.poles if entry.barrier is None else entry.poles for entry in barriers]
        if args.margin is not None:
            changes[name]["margin"] = [args.margin if entry.barrier is None else entry.margin for entry in barriers]
    return changes


def plan(args: argparse.Namespace, env_id: str, out: Path) -> list[Job]:
    """The grid's jobs for one environment (``out``: the run's folder, where TensorBoard writes)."""
    ppo = PPOSettings(
        timesteps=args.timesteps or SETUPS[env_id].timesteps, n_envs=args.n_envs, vec_env=args.vec_env,
        device=args.device,
        progress_bar=not args.no_progress and args.backend == "local",
        tensorboard_log=str(out / "tensorboard") if args.tensorboard else None,
        intervention_penalty=args.intervention_penalty, learn_from=args.learn_from,
        torch_threads=args.torch_threads or None, cost_limit=args.cost_limit, multiplier_lr=args.multiplier_lr,
        tracking_penalty=args.tracking_penalty,
    )
    return plan_jobs(env_id, args.methods, args.seed, horizon=args.horizon, ppo=ppo,
                     filter_changes=filter_changes(args, env_id), parameter_spread=args.model_error or 0.0,
                     controller_reference="limit-aware" if args.controller_reference == "limit-aware" else None)


def run(args: argparse.Namespace, env_id: str, out: Path):
    """The grid for one environment; returns (report, one evaluation trajectory per method, training curves)."""
    jobs = plan(args, env_id, out)
    results = run_grid(jobs, backend=args.backend, address=args.ray_address, workers=args.workers,
                       checkpoint=out / "jobs", resume=args.resume)
    per_method = {method: [] for method in args.methods}
    trajectories, curves = {}, {}
    for result in results:
        for method, metrics in result.metrics.items():
            seeds = args.seed if result.job.seed is None else [result.job.seed]  # a controller serves every seed
            per_method[method] += [{**metrics, "seed": seed} for seed in seeds]
            trajectories.setdefault(method, result.trajectories[method])  # the first seed's, for the plot
        if result.curve is not None:
            curves[(result.job.kind, result.job.seed)] = result.curve
    setup = jobs[0].setup()
    plant = setup.make(None).unwrapped.plant  # the state the filters' own barriers are written in
    report = {
        "env": env_id,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "setup": {"timesteps": jobs[0].ppo.timesteps, "action_repeat": setup.action_repeat,
                  "action_fraction": setup.action_fraction,
                  "env_kwargs": setup.env_kwargs, "angle_indices": list(setup.angle_indices),
                  "observe_output": setup.observe_output, "ppo_kwargs": setup.ppo_kwargs,
                  "tracking_penalty": setup.tracking_penalty, "start_jitter": setup.start_jitter,
                  "parameter_spread": setup.parameter_spread, "controller_reference": setup.controller_reference,
                  "inner_loop": None if setup.inner_loop is None else dataclasses.asdict(setup.inner_loop),
                  **{name: describe_filter(getattr(setup, name), plant) for name in FILTERS}},
        "versions": _versions(),
        "code_digest": code_digest(),
        "jobs": len(jobs),
        "jobs_loaded": sum(result.loaded for result in results),  # --resume: from DIR/jobs, not run by this call
        # Each job once: a job that trains one policy and evaluates it twice (ppo, ppo@ecbf) reports the training in
        # both methods' wall times, so its longest method's stands for it (short by the other evaluation).
        "jobs_wall_s": sum(max(metrics["wall_s"] for metrics in result.metrics.values()) for result in results),
        "methods": {method: summarise_runs(runs) for method, runs in per_method.items()},
    }
    return report, trajectories, curves


def _versions() -> dict:
    from importlib import metadata

    versions = {"python": platform.python_version()}
    for name in ("gymnasium", "numpy", "scipy", "piqp", "control", "sympy", "stable_baselines3", "torch"):
        try:
            versions[name] = metadata.version(name.replace("_", "-"))
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def plot(report, trajectories, curves, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if curves:
        lagrangian = {key: curve for key, curve in curves.items() if getattr(curve, "multipliers", None)}
        fig, axes = plt.subplots(1, 3 if lagrangian else 2, figsize=(16 if lagrangian else 11, 4))
        ax_return, ax_violations = axes[:2]
        for (method, seed), curve in sorted(curves.items()):
            style = {"ppo+ecbf": "-", "ppo_lag": ":"}.get(method, "--")
            label = f"{method} (seed {seed})"
            ax_return.plot(curve.timesteps, curve.returns, style, label=label)
            ax_violations.plot(curve.timesteps, curve.cumulative_violations, style, label=label)
        for (method, seed), curve in sorted(lagrangian.items()):
            axes[2].plot(curve.multiplier_timesteps, curve.multipliers, label=f"{method} (seed {seed})")
        if lagrangian:
            axes[2].set_xlabel("agent steps"), axes[2].set_ylabel("Lagrange multiplier lambda")
            axes[2].legend(fontsize=7)
        ax_return.set_yscale("symlog", linthresh=10.0)  # early episodes reach -1e4: keep the late ones readable
        ax_return.set_xlabel("agent steps"), ax_return.set_ylabel("episode return (symlog)")
        ax_return.legend(fontsize=7)
        ax_violations.set_xlabel("agent steps"), ax_violations.set_ylabel("cumulative violating control steps")
        ax_violations.legend(fontsize=7)
        fig.suptitle(f"{report['env']}: PPO training, unfiltered vs ECBF in the loop")
        fig.tight_layout()
        fig.savefig(out / "learning_curves.png", dpi=110)
        plt.close(fig)
    _plot_pareto(plt, report, out)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for method, trajectory in trajectories.items():
        ax.plot(trajectory.times[1:], trajectory.barriers, label=method)
    ax.axhline(0.0, color="k", ls="--", lw=1, label="limit (B = 0)")
    ax.set_xlabel("time [s]"), ax.set_ylabel("barrier B(x) (>= 0 is safe)")
    ax.set_title(f"{report['env']}: evaluation episode of each method (first seed)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "evaluation.png", dpi=110)
    plt.close(fig)


def _plot_pareto(plt, report, out: Path) -> None:
    """Each method's mean return against its mean training violations per seed, with 95 % intervals."""
    methods = report["methods"]
    names = list(methods)
    costs = [methods[m]["violations_train_mean"] for m in names]
    returns = [methods[m]["return_mean"] for m in names]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, cost, ret in zip(names, costs, returns):
        metrics = methods[name]
        # An interval as error bars about the mean; none with one seed (NaN).
        xerr = [[cost - metrics["violations_train_ci"][0]], [metrics["violations_train_ci"][1] - cost]]
        yerr = [[ret - metrics["return_ci"][0]], [metrics["return_ci"][1] - ret]]
        ax.errorbar(cost, ret, xerr=None if math.isnan(xerr[0][0]) else xerr,
                    yerr=None if math.isnan(yerr[0][0]) else yerr, fmt="o", capsize=3, label=name)
    front = pareto_front(costs, returns)
    ax.plot([costs[i] for i in front], [returns[i] for i in front], "k:", lw=1, marker="o", ms=12, mfc="none",
            label="Pareto front (not dominated)")
    ax.set_xscale("symlog", linthresh=1.0)  # 0 for the filter, 1e5 for unfiltered PPO
    ax.set_xlabel("violating control steps in training, per seed (symlog)")
    ax.set_ylabel("evaluation return")
    ax.set_title(f"{report['env']}: return against training violations (mean, 95 % bootstrap CI)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "pareto.png", dpi=110)
    plt.close(fig)


def table_columns(report: dict) -> list[tuple[str, str, str]]:
    """:data:`COLUMNS`, with "reached" (seeds whose evaluation ended at the goal) where the setup defines one."""
    if not all("reached" in metrics for metrics in report["methods"].values()):
        return COLUMNS
    return [*COLUMNS[:4], ("reached_of", "reached goal", "{0}/{1}"), *COLUMNS[4:]]


def table_rows(report: dict) -> list[dict]:
    """The report's methods as table rows; ``reached_of``: [seeds that reached the goal, seeds] where the setup
    defines a goal (an interval of one seed, NaN, prints as ``-``)."""
    return [{"method": method, **metrics,
             **({"reached_of": [metrics["reached"], len(metrics["seeds"])]} if "reached" in metrics else {})}
            for method, metrics in report["methods"].items()]


def write_docs(path: Path, key: str, command: str, wall_s: float, report: dict, notes=()) -> None:
    """Put the report's table under ``command`` and its wall time ``wall_s`` [s] into the block ``train.py KEY`` of
    ``path`` (KEY: the run's folder; markers ``<!-- train.py KEY:begin -->`` and ``<!-- train.py KEY:end -->``,
    added at the end of the page if absent; its document in the page's data/), with ``notes`` after it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_block(path, f"train.py {key}", [table("", table_rows(report), table_columns(report)), *notes], command,
                wall_s)


def main(argv=None) -> dict:
    """Run the comparison; returns the report (a dict of reports, one per environment, when several are given)."""
    args = parse_args(argv)
    reports = {}
    for env_id in args.env:
        out = args.out if len(args.env) == 1 else args.out / env_id
        out.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        report, trajectories, curves = run(args, env_id, out)
        report["elapsed_s"] = time.perf_counter() - started
        rows = table_rows(report)
        print(f"{env_id}:")
        print(format_table(rows, table_columns(report)))
        (out / "report.json").write_text(json.dumps(report, indent=2))
        if args.write_docs is not None:
            # The command that reproduces the table: --resume only changes where the jobs' results come from.
            command = command_line("python train.py", [a for a in (sys.argv[1:] if argv is None else argv)
                                                       if a != "--resume"])
            wall_s, notes = report["elapsed_s"], []
            if report["jobs_loaded"]:
                # This call's own time says nothing of what the table cost: the jobs' wall times do.
                wall_s = report["jobs_wall_s"]
                notes = [f"{report['jobs_loaded']} of the {report['jobs']} jobs were loaded from "
                         f"{out.as_posix()}/jobs (--resume): earlier calls of the same command on the same code ran "
                         "them. The time above is the sum of the jobs' own wall times; the wall column is each "
                         "method's jobs'."]
            write_docs(args.write_docs, out.as_posix(), command, wall_s, report, notes)
        if not args.no_plot:
            plot(report, trajectories, curves, out)
            if args.write_docs is not None:  # the figures that the page or a page beside it shows, there
                pages = "".join(page.read_text() for page in args.write_docs.parent.glob("*.md"))
                for name in ("learning_curves", "evaluation", "pareto"):
                    figure = f"{out.name}_{name}.png"  # <DIR's name>_<plot>.png
                    if (out / f"{name}.png").exists() and f"({figure})" in pages:
                        shutil.copyfile(out / f"{name}.png", args.write_docs.parent / figure)
        print(f"wrote {out / 'report.json'}")
        reports[env_id] = report
    return reports[args.env[0]] if len(args.env) == 1 else reports


if __name__ == "__main__":
    main()
