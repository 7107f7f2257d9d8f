"""The comparison as a grid of independent jobs, run in this process or on Ray.

One job is one unit of work that shares nothing with the others:

- ``Job(env_id, "clf_qp", seed=None)`` (and ``"clf_qp+ecbf"``, ``"ecbf_clf_qp"``): evaluate a controller. They are
  deterministic, so one evaluation serves every seed;
- ``Job(env_id, "ppo", seed)``: train PPO without the filter and evaluate it bare (``ppo``) and under the filter
  (``ppo@ecbf``), whichever of the two were asked for;
- ``Job(env_id, "ppo+ecbf", seed)``: train PPO with the filter in the loop and evaluate it filtered;
- ``Job(env_id, "ppo_lag", seed)``: train PPO-Lagrangian (:mod:`agents.ppo_lagrangian`) without the filter and
  evaluate it bare.

:func:`run_grid` runs the jobs one after another here (``backend="local"``, the default), or as Ray tasks
(``backend="ray"``, the ``ray`` extra): on a local Ray of ``workers`` processes, or on the cluster at ``address``.
Either way the results come back as :class:`JobResult` objects in the order of the jobs, so the report is the same.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

from agents.comparison import CONTROLLERS, SETUPS, EnvSetup, evaluate, run_controller
from agents.rollout import Trajectory, rollout

__all__ = ["Job", "JobResult", "PPOSettings", "plan_jobs", "run_grid", "run_job"]


@dataclass(frozen=True)
class PPOSettings:
    """What every PPO job of one grid shares (``train.py``'s options)."""

    timesteps: int = 50_000
    n_envs: int = 1
    vec_env: str = "dummy"  # or "subproc": SB3's SubprocVecEnv, one process per environment
    device: str = "cpu"
    progress_bar: bool = False
    tensorboard_log: str | None = None
    intervention_penalty: float = 0.0  # ppo+ecbf only
    learn_from: str = "nominal"  # ppo+ecbf only
    cost_limit: float = 0.0  # ppo_lag only: the limit on the mean episode cost [control steps per episode]
    multiplier_lr: float = 0.001  # ppo_lag only: the multiplier's ascent step [1 / (control steps per episode)]
    # PPO's 64-unit networks are fastest on one thread: on 2 shared cores torch's default thread pool made training
    # 13 times slower in the benchmarks (benchmarks/ppo_cost.py). None leaves torch's default.
    torch_threads: int | None = 1


@dataclass(frozen=True)
class Job:
    """One cell of the grid; ``serves`` lists the report's methods it produces."""

    env_id: str
    kind: str  # a controller's method name, "ppo", "ppo+ecbf" or "ppo_lag"
    seed: int | None
    serves: tuple[str, ...]
    horizon: float | None = None  # [s], overrides the setup's episode length
    ppo: PPOSettings = field(default_factory=PPOSettings)
    bare_ecbf: bool = False  # the filters without their certificate (backup=None): the paper's bare ECBF
    backup_blend_steps: int = 0  # the certificates' bisection toward a refused answer (wrappers.BackupCertificate)

    def setup(self) -> EnvSetup:
        setup = SETUPS[self.env_id]
        if self.horizon is not None:
            setup = dataclasses.replace(setup, env_kwargs={**setup.env_kwargs, "horizon": self.horizon})
        if self.bare_ecbf:
            setup = dataclasses.replace(
                setup, controller_filter=dataclasses.replace(setup.controller_filter, backup=None),
                learning_filter=dataclasses.replace(setup.learning_filter, backup=None))
        if self.backup_blend_steps:
            setup = dataclasses.replace(
                setup,
                controller_filter=dataclasses.replace(setup.controller_filter,
                                                      backup_blend_steps=self.backup_blend_steps),
                learning_filter=dataclasses.replace(setup.learning_filter, backup_blend_steps=self.backup_blend_steps))
        return setup


@dataclass
class JobResult:
    """Per-method metrics (one dict per method served), their evaluation episodes, the training curve (PPO)."""

    job: Job
    metrics: dict  # method -> metrics of agents.comparison.evaluate, plus wall_s and the training figures
    trajectories: dict  # method -> Trajectory
    curve: object = None  # agents.ppo.TrainingCurve


def plan_jobs(env_id: str, methods, seeds, *, horizon=None, ppo: PPOSettings | None = None,
              bare_ecbf: bool = False, backup_blend_steps: int = 0) -> list[Job]:
    """The jobs that produce ``methods`` for every seed, each trained policy serving all methods that reuse it."""
    ppo = ppo or PPOSettings()
    common = dict(horizon=horizon, ppo=ppo, bare_ecbf=bare_ecbf, backup_blend_steps=backup_blend_steps)
    jobs = [Job(env_id, method, None, (method,), **common) for method in methods if method in CONTROLLERS]
    unfiltered = tuple(m for m in ("ppo", "ppo@ecbf") if m in methods)
    for seed in seeds:
        if unfiltered:
            jobs.append(Job(env_id, "ppo", int(seed), unfiltered, **common))
        if "ppo+ecbf" in methods:
            jobs.append(Job(env_id, "ppo+ecbf", int(seed), ("ppo+ecbf",), **common))
        if "ppo_lag" in methods:
            jobs.append(Job(env_id, "ppo_lag", int(seed), ("ppo_lag",), **common))
    return jobs


def run_job(job: Job) -> JobResult:
    """Run one job in this process."""
    setup = job.setup()
    if job.kind in CONTROLLERS:
        metrics, trajectory, wall = run_controller(job.kind, setup)
        return JobResult(job, {job.kind: {**metrics, "wall_s": wall}}, {job.kind: trajectory})
    from agents.ppo import train_ppo  # the rl extra: imported only when PPO runs

    filtered = job.kind == "ppo+ecbf"
    start = time.perf_counter()
    settings = job.ppo
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    trainer, extra = train_ppo, dict(filtered=filtered)
    if job.kind == "ppo_lag":
        from agents.ppo_lagrangian import train_ppo_lagrangian as trainer

        extra = dict(cost_limit=settings.cost_limit, multiplier_lr=settings.multiplier_lr)
    model, curve = trainer(
        setup.env_id, timesteps=settings.timesteps, seed=job.seed, n_envs=settings.n_envs,
        vec_env=settings.vec_env,
        device=settings.device, progress_bar=settings.progress_bar, tensorboard_log=settings.tensorboard_log,
        intervention_penalty=settings.intervention_penalty if filtered else 0.0,
        learn_from=settings.learn_from if filtered else "nominal", ppo_kwargs=setup.ppo_kwargs,
        **setup.rl_options(), **extra,
    )
    train_wall = time.perf_counter() - start
    metrics, trajectories = {}, {}
    for method in job.serves:
        start = time.perf_counter()
        env = setup.make(setup.learning_filter if method in ("ppo+ecbf", "ppo@ecbf") else None)
        policy = setup.held_policy(lambda obs: model.predict(obs, deterministic=True)[0], env)
        trajectory: Trajectory = rollout(env, policy)
        metrics[method] = {
            **evaluate(trajectory, env.unwrapped.plant, setup.reach_tolerance),
            "wall_s": train_wall + time.perf_counter() - start,
            # ppo@ecbf reuses the unfiltered training run: its training violations are ppo's, reported there.
            "violations_train": 0 if method == "ppo@ecbf" else curve.violations,
            "intervention_rate_train": curve.intervention_rate,
            "infeasible_train": 0 if method == "ppo@ecbf" else curve.infeasible,
            "takeover_rate_train": 0.0 if method == "ppo@ecbf" else curve.takeover_rate,
        }
        if job.kind == "ppo_lag":
            metrics[method]["multiplier_final"] = curve.multipliers[-1] if curve.multipliers else 0.0
        trajectories[method] = trajectory
    return JobResult(job, metrics, trajectories, curve)


def run_grid(jobs: list[Job], backend: str = "local", address: str | None = None, workers: int | None = None):
    """Run ``jobs`` and return their :class:`JobResult` in order.

    Parameters
    ----------
    backend : {"local", "ray"}
        ``"local"`` runs the jobs one after another in this process; ``"ray"`` submits each as a Ray task.
    address : str, optional
        Ray only: the cluster to connect to (``ray.init(address=...)``, e.g. ``"ray://head:10001"`` or
        ``"auto"``). Without one a local Ray is started with ``workers`` CPUs (default: all of this machine's).
    workers : int, optional
        Ray only, local: the number of worker processes (one CPU each; a PPO job uses one core).
    """
    if backend == "local":
        return [run_job(job) for job in jobs]
    if backend != "ray":
        raise ValueError(f"backend must be 'local' or 'ray'; got {backend!r}")
    try:
        import ray
    except ImportError as error:
        raise ImportError('backend="ray" needs Ray: pip install -e ".[ray]"') from error
    started_here = not ray.is_initialized()
    if started_here:
        if address is not None:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote_job = ray.remote(num_cpus=1)(run_job)
        return ray.get([remote_job.remote(job) for job in jobs])
    finally:
        if started_here:
            ray.shutdown()
