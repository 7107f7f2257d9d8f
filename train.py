"""Compare the CLF-QP and PPO baselines against their ECBF-filtered versions (the project's main job).

    python train.py                                   # CartSpring-v0, all six methods, seed 0
    python train.py --seed 0 1 2 --timesteps 100000   # more seeds, a larger PPO budget
    python train.py --env ElasticTwoLink-v0 --methods clf_qp ecbf_clf_qp ppo ppo+ecbf

Methods: clf_qp, clf_qp+ecbf, ecbf_clf_qp, ppo, ppo+ecbf, ppo@ecbf (see agents/comparison.py). Writes
DIR/report.json (report["methods"][name][metric]), prints the same as a table, and saves DIR/learning_curves.png
and DIR/evaluation.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents.comparison import (
    CONTROLLERS,
    METHODS,
    EnvSetup,
    FilterSettings,
    HeldPolicy,
    evaluate,
    run_controller,
    summarise_runs,
)
from agents.report import format_table
from agents.rollout import rollout

CART_SPRING_FILTER = FilterSettings(poles=(-0.12 * np.arange(10, 16)).tolist())  # the paper's (Sec. IV.A)
# The elastic arm (README, "What we noticed"): around the CLF-QP the paper's poles with the output metric and the
# 5 mm sampling margin; around a learning agent, whose actions start random, poles eight times faster and two
# motor-speed barriers |dtheta_m| <= 30 rad/s.
ARM_CONTROLLER_FILTER = FilterSettings(poles=[-5.0, -5.5, -6.0, -10.0], margin=0.005, metric="output")
ARM_LEARNING_FILTER = FilterSettings(
    barrier=[None, lambda x: 30.0**2 - x[6] ** 2, lambda x: 30.0**2 - x[7] ** 2],
    poles=[[-40.0, -44.0, -48.0, -80.0], [-20.0], [-20.0]],
    margin=[0.005, 0.0, 0.0],
)

# Per environment: the filters, the agent's action repeat and the episode length used for the comparison.
SETUPS = {
    # The agent acts every 0.1 s (20 control periods of 5 ms); 20 s episodes.
    "CartSpring-v0": EnvSetup("CartSpring-v0", CART_SPRING_FILTER, CART_SPRING_FILTER, action_repeat=20,
                              env_kwargs={"horizon": 20.0}),
    # The agent acts every 20 ms (40 control periods of 0.5 ms); 6 s episodes.
    "ElasticTwoLink-v0": EnvSetup("ElasticTwoLink-v0", ARM_CONTROLLER_FILTER, ARM_LEARNING_FILTER, action_repeat=40,
                                  env_kwargs={"horizon": 6.0}),
}

COLUMNS = [
    ("method", "method", "s"), ("return_mean", "return", ".2f"), ("return_std", "± std", ".2f"),
    ("violations_train", "viol. train", "d"), ("violations_eval", "viol. eval", "d"),
    ("max_breach", "max breach", ".4f"), ("intervention_rate", "interv. eval", ".3f"),
    ("intervention_rate_train", "interv. train", ".3f"), ("wall_s", "wall [s]", ".1f"),
]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(SETUPS), default="CartSpring-v0", help="environment id")
    parser.add_argument("--timesteps", type=int, default=50_000, help="agent steps per PPO run (default 50000)")
    parser.add_argument("--seed", type=int, nargs="+", default=[0], help="one or more seeds (default 0)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), help="methods to run")
    parser.add_argument("--out", type=Path, default=Path("results/train"), help="output folder")
    parser.add_argument("--device", default="cpu", help="torch device for PPO (default cpu)")
    parser.add_argument("--n-envs", type=int, default=1, help="environments in PPO's DummyVecEnv (default 1)")
    parser.add_argument("--horizon", type=float, default=None,
                        help="episode length [s] for every method (default: 20 for CartSpring-v0, 6 for ElasticTwoLink-v0)")
    parser.add_argument("--intervention-penalty", type=float, default=0.0,
                        help="ppo+ecbf: reward minus this times the squared normalised correction (default 0)")
    parser.add_argument("--learn-from", choices=["nominal", "filtered"], default="nominal",
                        help="ppo+ecbf: store the policy's own action (default) or the filtered one in PPO's buffer")
    parser.add_argument("--tensorboard", action="store_true", help="write TensorBoard logs to DIR/tensorboard")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar while PPO trains")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNGs")
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        parser.error("--timesteps must be a positive integer")
    return args


def run(args: argparse.Namespace) -> dict:
    setup = SETUPS[args.env]
    if args.horizon is not None:
        setup = dataclasses.replace(setup, env_kwargs={**setup.env_kwargs, "horizon": args.horizon})
    per_method = {method: [] for method in args.methods}
    trajectories, curves = {}, {}
    for method in args.methods:
        if method in CONTROLLERS:  # deterministic: one evaluation serves every seed
            metrics, trajectory, wall = run_controller(method, setup)
            per_method[method] = [{**metrics, "wall_s": wall, "seed": seed} for seed in args.seed]
            trajectories[method] = trajectory
    ppo_methods = [m for m in args.methods if m.startswith("ppo")]
    if ppo_methods:
        from agents.ppo import train_ppo  # optional extra: imported only when PPO runs

        for seed in args.seed:
            models = {}
            for filtered in sorted({m == "ppo+ecbf" for m in ppo_methods}):
                start = time.perf_counter()
                model, curve = train_ppo(
                    setup.env_id, filtered=filtered, timesteps=args.timesteps, seed=seed, n_envs=args.n_envs,
                    device=args.device, progress_bar=not args.no_progress,
                    tensorboard_log=str(args.out / "tensorboard") if args.tensorboard else None,
                    intervention_penalty=args.intervention_penalty if filtered else 0.0,
                    learn_from=args.learn_from if filtered else "nominal", **setup.rl_options(),
                )
                models[filtered] = (model, curve, time.perf_counter() - start)
                curves[("ppo+ecbf" if filtered else "ppo", seed)] = curve
            for method in ppo_methods:
                model, curve, train_wall = models[method == "ppo+ecbf"]
                start = time.perf_counter()
                env = setup.make(None if method == "ppo" else setup.learning_filter)
                policy = HeldPolicy(lambda obs, m=model: m.predict(obs, deterministic=True)[0], env.action_space,
                                    setup.action_repeat)
                trajectory = rollout(env, policy)
                metrics = evaluate(trajectory)
                per_method[method].append({
                    **metrics, "seed": seed, "wall_s": train_wall + time.perf_counter() - start,
                    # ppo@ecbf reuses the unfiltered run: its training violations are ppo's, reported there.
                    "violations_train": curve.violations if method != "ppo@ecbf" else 0,
                    "intervention_rate_train": curve.intervention_rate,
                })
                trajectories.setdefault(method, trajectory)
    report = {
        "env": args.env,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "setup": {"action_repeat": setup.action_repeat, "env_kwargs": setup.env_kwargs,
                  **{f"{name}_filter": _describe(settings) for name, settings in
                     (("controller", setup.controller_filter), ("learning", setup.learning_filter))}},
        "versions": _versions(),
        "methods": {method: summarise_runs(runs) for method, runs in per_method.items()},
    }
    return report, trajectories, curves


def _describe(settings: FilterSettings) -> dict:
    """Filter settings for the report (barriers named, not serialised)."""
    barriers = settings.barrier if isinstance(settings.barrier, (list, tuple)) else [settings.barrier]
    return {"poles": settings.poles, "margin": settings.margin, "metric": settings.metric,
            "barriers": ["environment's" if b is None else "user" for b in barriers]}


def _versions() -> dict:
    import importlib.metadata as metadata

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
        fig, (ax_return, ax_violations) = plt.subplots(1, 2, figsize=(11, 4))
        for (method, seed), curve in sorted(curves.items()):
            style = "-" if method == "ppo+ecbf" else "--"
            label = f"{method} (seed {seed})"
            ax_return.plot(curve.timesteps, curve.returns, style, label=label)
            ax_violations.plot(curve.timesteps, curve.cumulative_violations, style, label=label)
        ax_return.set_yscale("symlog", linthresh=10.0)  # early episodes reach -1e4: keep the late ones readable
        ax_return.set_xlabel("agent steps"), ax_return.set_ylabel("episode return (symlog)"), ax_return.legend(fontsize=7)
        ax_violations.set_xlabel("agent steps"), ax_violations.set_ylabel("cumulative violating control steps")
        ax_violations.legend(fontsize=7)
        fig.suptitle(f"{report['env']}: PPO training, unfiltered vs ECBF in the loop")
        fig.tight_layout()
        fig.savefig(out / "learning_curves.png", dpi=110)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for method, trajectory in trajectories.items():
        ax.plot(trajectory.times[1:], trajectory.barriers, label=method)
    ax.axhline(0.0, color="r", lw=1, label="limit (B = 0)")
    ax.set_xlabel("time [s]"), ax.set_ylabel("barrier B(x) (>= 0 is safe)")
    ax.set_title(f"{report['env']}: evaluation episode of each method (first seed)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "evaluation.png", dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    report, trajectories, curves = run(args)
    rows = [{"method": method, **metrics} for method, metrics in report["methods"].items()]
    print(format_table(rows, COLUMNS))
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    if not args.no_plot:
        plot(report, trajectories, curves, args.out)
    print(f"wrote {args.out / 'report.json'}")
    return report


if __name__ == "__main__":
    main()
