"""The comparison as a grid of independent jobs, run in this process or on Ray.

One job is one unit of work that shares nothing with the others:

- ``Job(env_id, "clf_qp", seed=None)`` (and ``"clf_qp+ecbf"``, ``"ecbf_clf_qp"``): evaluate a controller. They are
  deterministic, so one evaluation serves every seed; where the setup starts each seed's evaluation from its own
  state (``EnvSetup.start_jitter``, the arm) there is one job per seed;
- ``Job(env_id, "ppo", seed)``: train PPO without the filter and evaluate it bare (``ppo``) and under the filter
  (``ppo@ecbf``), whichever of the two were asked for;
- ``Job(env_id, "ppo+ecbf", seed)``: train PPO with the filter in the loop and evaluate it filtered;
- ``Job(env_id, "ppo_lag", seed)``: train PPO-Lagrangian (:mod:`agents.ppo_lagrangian`) without the filter and
  evaluate it bare.

:func:`run_grid` runs the jobs one after another here (``backend="local"``, the default), or as Ray tasks
(``backend="ray"``, the ``ray`` extra): on a local Ray of ``workers`` processes, or on the cluster at ``address``.
Either way the results come back as :class:`JobResult` objects in the order of the jobs, so the report is the same.
With a ``checkpoint`` folder each finished job is kept there as it ends, and a later call loads the jobs it already
holds instead of running them again (``train.py --resume``): a grid of several hours survives an interruption.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.comparison import CONTROLLERS, FILTERS, SETUPS, EnvSetup, evaluate, run_controller
from agents.rollout import Trajectory, rollout
from wrappers.filter_options import SHORTHAND

__all__ = ["Job", "JobResult", "PPOSettings", "code_digest", "plan_jobs", "run_grid", "run_job"]

# The packages whose source decides a job's result: a kept result is reused only if none of them changed.
_RESULT_PACKAGES = ("agents", "safe_envs", "wrappers")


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
    tracking_penalty: float | None = None  # every PPO kind: overrides the setup's training-only penalty on |y|_1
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
    parameter_spread: float = 0.0  # overrides the setup's domain randomisation (EnvSetup.parameter_spread)
    controller_reference: str | None = None  # overrides the setup's (EnvSetup.controller_reference) when given
    ppo: PPOSettings = field(default_factory=PPOSettings)
    # Changes to the setup's filters: {"controller_filter" or "learning_filter": {shorthand keyword: value}}, applied
    # by EnvSetup.with_filter_changes (wrappers.FilterOptions.build). Kept as sorted pairs of plain values (given as
    # a dict), so that the job pickles to its workers and names the same checkpoint in every process.
    filter_changes: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "filter_changes", _frozen_changes(self.filter_changes))
        self.setup()  # a change that does not fit a filter is refused here, not in a worker hours later

    def setup(self) -> EnvSetup:
        setup = SETUPS[self.env_id]
        if self.horizon is not None:
            setup = dataclasses.replace(setup, env_kwargs={**setup.env_kwargs, "horizon": self.horizon})
        if self.parameter_spread:
            setup = dataclasses.replace(setup, parameter_spread=self.parameter_spread)
        if self.controller_reference is not None:
            setup = dataclasses.replace(setup, controller_reference=self.controller_reference)
        if self.ppo.tracking_penalty is not None:
            setup = dataclasses.replace(setup, tracking_penalty=self.ppo.tracking_penalty)
        return setup.with_filter_changes({name: dict(pairs) for name, pairs in self.filter_changes})


def _frozen_changes(changes) -> tuple:
    """``changes`` ({filter: {keyword: value}} or its pairs) as sorted pairs of plain values, empty filters left out.

    Raises
    ------
    ValueError
        If a filter is not one of :data:`agents.comparison.FILTERS`.
    TypeError
        If a keyword is not one of :data:`wrappers.filter_options.SHORTHAND`, or a value is not plain (a number, a
        string, None, or a sequence of them): a callable or an object has no repr that is the same in every process.
    """
    changes = dict(changes)
    frozen = []
    for name in sorted(changes):
        if name not in FILTERS:
            raise ValueError(f"filter_changes are for the filters {list(FILTERS)}; got {name!r}")
        shorthand = dict(changes[name])
        unknown = sorted(set(shorthand) - set(SHORTHAND))
        if unknown:
            raise TypeError(f"filter_changes[{name!r}] has {unknown}: the keywords are {sorted(SHORTHAND)}")
        if shorthand:
            frozen.append((name, tuple((keyword, _plain(shorthand[keyword], f"filter_changes[{name!r}][{keyword!r}]"))
                                       for keyword in sorted(shorthand))))
    return tuple(frozen)


def _plain(value, where: str):
    """``value`` as Python scalars and tuples (numpy's too), or a TypeError naming ``where``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (np.bool_, np.integer, np.floating, int, float)):
        return value.item() if isinstance(value, np.generic) else value
    if isinstance(value, (list, tuple, np.ndarray)):
        return tuple(_plain(entry, where) for entry in value)
    raise TypeError(f"{where} must be a number, a string, None or a sequence of them (a job pickles to its workers "
                    f"and keys its checkpoint by its repr); got {type(value).__name__}: build filters with callables "
                    "or objects into an agents.comparison.EnvSetup")


@dataclass
class JobResult:
    """Per-method metrics (one dict per method served), their evaluation episodes, the training curve (PPO)."""

    job: Job
    metrics: dict  # method -> metrics of agents.comparison.evaluate, plus wall_s and the training figures
    trajectories: dict  # method -> Trajectory
    curve: object = None  # agents.ppo.TrainingCurve
    loaded: bool = False  # True if run_grid loaded it from its checkpoint folder rather than running it


def plan_jobs(env_id: str, methods, seeds, *, horizon=None, ppo: PPOSettings | None = None,
              filter_changes: Mapping[str, Mapping[str, object]] | None = None,
              parameter_spread: float = 0.0, controller_reference: str | None = None) -> list[Job]:
    """The jobs that produce ``methods`` for every seed, each trained policy serving all methods that reuse it.

    ``horizon`` [s] overrides the setup's episode length; ``filter_changes`` ({"controller_filter" or
    "learning_filter": {keyword of wrappers.filter_options.SHORTHAND: value}}) changes the setup's filters
    (:meth:`agents.comparison.EnvSetup.with_filter_changes`), e.g. ``{name: {"backup": None} for name in FILTERS}``
    for the bare ECBF everywhere; ``parameter_spread`` draws each episode's true parameters within nominal
    (1 +- spread) (:attr:`agents.comparison.EnvSetup.parameter_spread`); ``controller_reference`` sets what the
    controllers' CLF tracks (:attr:`agents.comparison.EnvSetup.controller_reference`).
    """
    ppo = ppo or PPOSettings()
    common = {"horizon": horizon, "parameter_spread": parameter_spread, "ppo": ppo,
              "controller_reference": controller_reference,
              "filter_changes": _frozen_changes(filter_changes or {})}
    controller_seeds = [int(seed) for seed in seeds] if SETUPS[env_id].start_jitter else [None]
    jobs = [Job(env_id, method, seed, (method,), **common)
            for method in methods if method in CONTROLLERS for seed in controller_seeds]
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
        metrics, trajectory, wall = run_controller(job.kind, setup, job.seed)
        return JobResult(job, {job.kind: {**metrics, "wall_s": wall}}, {job.kind: trajectory})
    from agents.ppo import train_ppo  # the rl extra: imported only when PPO runs

    filtered = job.kind == "ppo+ecbf"
    start, cpu_start = time.perf_counter(), time.process_time()
    settings = job.ppo
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    trainer, extra = train_ppo, {"filtered": filtered}
    if job.kind == "ppo_lag":
        from agents.ppo_lagrangian import train_ppo_lagrangian as trainer

        extra = {"cost_limit": settings.cost_limit, "multiplier_lr": settings.multiplier_lr}
    model, curve = trainer(
        setup.env_id, timesteps=settings.timesteps, seed=job.seed, n_envs=settings.n_envs,
        vec_env=settings.vec_env,
        device=settings.device, progress_bar=settings.progress_bar, tensorboard_log=settings.tensorboard_log,
        intervention_penalty=settings.intervention_penalty if filtered else 0.0,
        learn_from=settings.learn_from if filtered else "nominal", ppo_kwargs=setup.ppo_kwargs,
        **setup.rl_options(), **extra,
    )
    train_wall, train_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    metrics, trajectories = {}, {}
    for method in job.serves:
        start, cpu_start = time.perf_counter(), time.process_time()
        env = setup.make(setup.learning_filter if method in ("ppo+ecbf", "ppo@ecbf") else None)
        policy = setup.held_policy(lambda obs: model.predict(obs, deterministic=True)[0], env)
        trajectory: Trajectory = rollout(env, policy, options=setup.evaluation_options(env, job.seed))
        metrics[method] = {
            **evaluate(trajectory, env.unwrapped.plant, setup.reach_tolerance),
            "wall_s": train_wall + time.perf_counter() - start,
            # the job's processor time: unlike the wall time, not inflated by other work on shared cores
            "cpu_s": train_cpu + time.process_time() - cpu_start,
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


def code_digest() -> str:
    """A digest of the source of the packages that compute a job's result (agents, safe_envs, wrappers)."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for package in _RESULT_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _what_decides(job: Job) -> Job:
    """The job without the settings that do not change its result (the progress bar, where TensorBoard writes)."""
    return dataclasses.replace(job, ppo=dataclasses.replace(job.ppo, progress_bar=False, tensorboard_log=None))


def _checkpoint_path(folder: Path, job: Job, code: str) -> Path:
    # repr of the frozen dataclasses names every setting; the code digest ties the result to the source that made it
    key = hashlib.sha256(f"{_what_decides(job)!r}\0{code}".encode()).hexdigest()[:20]
    return folder / f"{job.kind.replace('+', '_').replace('@', '_at_')}-seed{job.seed}-{key}.pkl"


def _load(path: Path, job: Job) -> JobResult | None:
    try:
        with path.open("rb") as file:
            result = pickle.load(file)
    except FileNotFoundError:
        return None
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as error:
        raise RuntimeError(f"checkpoint {path} cannot be read ({error}); delete it to run its job again") from error
    if not isinstance(result, JobResult) or _what_decides(result.job) != _what_decides(job):
        raise RuntimeError(f"checkpoint {path} holds another job's result; delete it to run its job again")
    return dataclasses.replace(result, job=job, loaded=True)


def _keep(path: Path, result: JobResult) -> None:
    temporary = path.with_suffix(".tmp")
    with temporary.open("wb") as file:
        pickle.dump(result, file)
    temporary.replace(path)  # atomic: an interruption leaves no half-written result


def run_grid(jobs: list[Job], backend: str = "local", address: str | None = None, workers: int | None = None,
             checkpoint: str | Path | None = None, resume: bool = True):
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
    checkpoint : path-like, optional
        A folder that keeps each job's result as soon as the job ends (one pickle per job). Jobs whose result it
        already holds are loaded, not run (their ``JobResult.loaded`` is True). A result is reused only for the same
        job (every setting that can change its result, the seed included: not the progress bar or the TensorBoard
        folder) computed by the same source of agents/, safe_envs/ and wrappers/ (:func:`code_digest`); after any
        other change the job runs again.
    resume : bool
        With ``checkpoint``: load the results it already holds (default). False runs every job and overwrites them.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray'; got {backend!r}")
    results: list[JobResult | None] = [None] * len(jobs)
    paths: list[Path | None] = [None] * len(jobs)
    if checkpoint is not None:
        folder = Path(checkpoint)
        folder.mkdir(parents=True, exist_ok=True)
        code = code_digest()
        paths = [_checkpoint_path(folder, job, code) for job in jobs]
        if resume:
            results = [_load(path, job) for path, job in zip(paths, jobs)]
    pending = [index for index, result in enumerate(results) if result is None]

    def finish(index: int, result: JobResult) -> None:
        results[index] = result
        if paths[index] is not None:
            _keep(paths[index], result)

    if backend == "local" or not pending:
        for index in pending:
            finish(index, run_job(jobs[index]))
        return results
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
        running = {remote_job.remote(jobs[index]): index for index in pending}
        while running:  # each result is kept as its job ends: an interruption loses only the jobs still running
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                finish(running.pop(ref), ray.get(ref))
        return results
    finally:
        if started_here:
            ray.shutdown()
