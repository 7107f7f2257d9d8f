"""Where the filter runs on process-based vector environments, what unpickling a filter costs, and import times.

Three measurements, each reported against a baseline taken in the same run:

- :func:`vector_filter_placement`: the filter's cost per environment on Gymnasium's ``SyncVectorEnv`` (the batched
  filter, in process) and ``AsyncVectorEnv`` (the batched filter here on the states the workers send back, or an
  ``ECBFSafetyWrapper`` inside each worker), each against the same vector environment unfiltered.
- :func:`unpickle_cost`: loading a pickled filtered environment in a fresh process (the plant and the Lie
  derivatives are compiled again) and a second time there (compiled once per process), against building it anew.
- :func:`import_times`: ``import gymnasium``, ``import safe_envs`` and ``import wrappers`` in fresh processes.
"""

from __future__ import annotations

import functools
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from benchmarks.timing import REPO_ROOT, ratio, summary
from wrappers import ECBFSafetyVectorWrapper, ECBFSafetyWrapper

__all__ = ["PAPER_POLES", "import_times", "unpickle_cost", "vector_filter_placement"]

PAPER_POLES = [-1.2, -1.32, -1.44, -1.56, -1.68, -1.8]
# Placements of the filter on N CartSpring-v0 copies: (vectorization mode, where the filter runs).
PLACEMENTS = (("sync", "none"), ("sync", "batched"), ("async", "none"), ("async", "batched"), ("async", "in worker"))


def _vector_env(mode: str, placement: str, n_envs: int):
    kwargs = dict(num_envs=n_envs, vectorization_mode=mode, horizon=1e6)  # no resets inside the timing
    if placement == "in worker":
        filtered = functools.partial(ECBFSafetyWrapper, poles=PAPER_POLES, on_corollary2_failure="ignore")
        return gym.make_vec("CartSpring-v0", wrappers=[filtered], **kwargs)
    envs = gym.make_vec("CartSpring-v0", **kwargs)
    if placement == "batched":
        return ECBFSafetyVectorWrapper(envs, poles=PAPER_POLES, on_corollary2_failure="ignore")
    return envs


def _step_times(envs, actions) -> list[float]:
    """Wall time [s] of each ``step`` (the workers' time counts: they run in other processes)."""
    envs.reset(seed=0)
    times = []
    for u in actions:
        start = time.perf_counter()
        envs.step(u)
        times.append(time.perf_counter() - start)
    return times


def vector_filter_placement(n_envs_list=(4, 16, 64), n_steps: int = 300, seed: int = 0) -> dict:
    """Time per environment of one vector step of N CartSpring-v0 copies, for each placement of the filter.

    Every placement steps the same pre-drawn forces, uniform over [-8, 8] N (beyond the 5 N bound: the filter
    clips, and projects near the limit); the async vector environments use Gymnasium's default start method.
    Per N and placement: the median and p99 wall time per environment [us]; the filter's cost per environment
    (filtered minus unfiltered median, same vectorization); and the ratios of each filtered placement to its
    unfiltered vector environment and of the async placements' filter costs to the sync one's.
    """
    rows = []
    for n_envs in n_envs_list:
        actions = np.random.default_rng(seed).uniform(-8.0, 8.0, (n_steps, n_envs, 1))
        stats = {}
        for mode, placement in PLACEMENTS:
            envs = _vector_env(mode, placement, n_envs)
            try:
                stats[mode, placement] = summary(np.asarray(_step_times(envs, actions)) / n_envs)
            finally:
                envs.close()
        for mode, placement in PLACEMENTS:
            if placement == "none":
                continue
            bare = stats[mode, "none"]
            filtered = stats[mode, placement]
            rows.append({
                "n_envs": n_envs, "mode": mode, "placement": placement,
                "bare_per_env_us": bare["median_us"], "filtered_per_env_us": filtered["median_us"],
                "filtered_p99_us": filtered["p99_us"],
                "filter_per_env_us": filtered["median_us"] - bare["median_us"],
                "filtered_vs_bare": ratio(filtered, bare),
            })
        sync_cost = next(row["filter_per_env_us"] for row in rows if row["n_envs"] == n_envs and row["mode"] == "sync")
        for row in rows:
            if row["n_envs"] == n_envs:
                row["filter_vs_sync"] = row["filter_per_env_us"] / sync_cost if sync_cost > 0 else float("nan")
    return {"rows": rows, "n_steps": n_steps}


def _fresh_process(code: str) -> str:
    """The standard output of ``python -c code`` in a new process that imports this checkout."""
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                               cwd=REPO_ROOT)
    return completed.stdout


def import_times(modules=("gymnasium", "safe_envs", "wrappers"), repeats: int = 5) -> dict:
    """Median wall time [s] of ``import <module>`` in ``repeats`` fresh processes each, and its ratio to the first
    module's (the baseline, ``gymnasium``: what every user of the environments imports anyway)."""
    rows = []
    for module in modules:
        code = f"import time; start = time.perf_counter(); import {module}; print(time.perf_counter() - start)"
        samples = [float(_fresh_process(code)) for _ in range(repeats)]
        rows.append({"module": module, "median_s": float(np.median(samples)), "max_s": float(np.max(samples))})
    for row in rows:
        row["vs_baseline"] = row["median_s"] / rows[0]["median_s"]
    return {"rows": rows, "baseline": modules[0], "repeats": repeats}


_UNPICKLE = """
import pickle, sys, time
data = open(sys.argv[1], "rb").read()
start = time.perf_counter(); import safe_envs, wrappers; imported = time.perf_counter() - start
start = time.perf_counter(); pickle.loads(data); first = time.perf_counter() - start
start = time.perf_counter(); pickle.loads(data); second = time.perf_counter() - start
print(imported, first, second)
"""

_BUILD = """
import time
import safe_envs, wrappers, gymnasium as gym
from benchmarks.portability import filtered_env
start = time.perf_counter(); filtered_env({env_id!r}); print(time.perf_counter() - start)
"""


def filtered_env(env_id: str) -> gym.Env:
    """The filtered environment :func:`unpickle_cost` pickles: CartSpring-v0 under the paper's poles; the arm
    under train.py's learning filter (three barriers, two of them lambdas)."""
    if env_id == "CartSpring-v0":
        return ECBFSafetyWrapper(gym.make(env_id), poles=PAPER_POLES)
    motor_speed_limits = [lambda x: 30.0**2 - x[6] ** 2, lambda x: 30.0**2 - x[7] ** 2]
    return ECBFSafetyWrapper(gym.make(env_id), barrier=[None, *motor_speed_limits],
                             poles=[[-40.0, -44.0, -48.0, -80.0], [-20.0], [-20.0]], margin=[0.005, 0.0, 0.0])


def unpickle_cost(env_ids=("CartSpring-v0", "ElasticTwoLink-v0"), repeats: int = 3) -> dict:
    """Loading a pickled filtered environment in a fresh process, first and second time [s] (medians over
    ``repeats`` processes), against building it there with ``gym.make`` and the wrapper (the baseline)."""
    rows = []
    with tempfile.TemporaryDirectory() as directory:
        for env_id in env_ids:
            path = Path(directory) / "env.pkl"
            path.write_bytes(pickle.dumps(filtered_env(env_id)))
            loads = np.array([_fresh_process(_UNPICKLE.replace("sys.argv[1]", repr(str(path)))).split()
                              for _ in range(repeats)], dtype=float)
            build = np.median([float(_fresh_process(_BUILD.format(env_id=env_id))) for _ in range(repeats)])
            first, second = np.median(loads[:, 1]), np.median(loads[:, 2])
            rows.append({"env": env_id, "pickle_bytes": path.stat().st_size, "first_load_s": float(first),
                         "second_load_s": float(second), "build_s": float(build),
                         "first_vs_build": float(first / build), "second_vs_build": float(second / build)})
    return {"rows": rows, "repeats": repeats}
