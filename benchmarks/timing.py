"""Timing helpers shared by the benchmarks: per-call samples, their median and 99th percentile, ratios, profiles.

Every figure the suite reports is a ratio of two sets of samples taken in the same process, interleaved in short
blocks, so that a slower or busier machine moves numerator and denominator together.
"""

from __future__ import annotations

import cProfile
import pstats
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]  # stripped from profiled file names
# The thread's CPU time: on a shared machine wall time also counts other processes' scheduler slices (4 ms each),
# which would make every 99th percentile a slice. It costs about 0.3 us a call against 0.05 us for perf_counter, so
# the few-microsecond environment steps are timed with perf_counter (their medians are not affected by the slices).
cpu_clock = time.thread_time

__all__ = ["StepTimer", "cpu_clock", "cumulative_times", "interleaved_samples", "profile_top", "ratio", "summary"]


def summary(samples_s: Sequence[float]) -> dict:
    """Median and 99th percentile of per-call times, in microseconds, and the number of samples."""
    samples = np.asarray(samples_s, dtype=float)
    return {
        "median_us": float(np.median(samples) * 1e6),
        "p99_us": float(np.percentile(samples, 99) * 1e6),
        "n": int(samples.size),
    }


def ratio(numerator: dict, denominator: dict) -> dict:
    """The ratio of two :func:`summary` results, median to median and 99th percentile to 99th percentile."""
    return {
        "median": numerator["median_us"] / denominator["median_us"],
        "p99": numerator["p99_us"] / denominator["p99_us"],
    }


class StepTimer:
    """Time one ``env.step`` per call on pre-drawn actions; episodes that end are reset outside the timing.

    Parameters
    ----------
    env : gymnasium.Env
    actions : sequence
        Actions used in turn (cycled).
    seed : int
        Seed of the first reset.
    """

    def __init__(self, env, actions: Sequence, seed: int = 0):
        self.env = env
        self.actions = list(actions)
        self._index = 0
        env.reset(seed=seed)

    def __call__(self) -> float:
        """Step once; the wall time of the step alone [s]."""
        action = self.actions[self._index % len(self.actions)]
        self._index += 1
        start = time.perf_counter()
        _, _, terminated, truncated, _ = self.env.step(action)
        elapsed = time.perf_counter() - start
        if terminated or truncated:
            self.env.reset()
        return elapsed


def interleaved_samples(timers: dict[str, Callable[[], float]], n_samples: int, block: int = 50) -> dict:
    """``n_samples`` per-call times [s] from each timer, taken in alternating blocks of ``block`` calls.

    Alternating keeps a change of machine load from landing on one candidate only. One untimed block of each
    first warms caches and lazy set-up.
    """
    for timer in timers.values():
        for _ in range(min(block, n_samples)):
            timer()
    samples = {name: [] for name in timers}
    while any(len(s) < n_samples for s in samples.values()):
        for name, timer in timers.items():
            for _ in range(min(block, n_samples - len(samples[name]))):
                samples[name].append(timer())
    return {name: np.asarray(s) for name, s in samples.items()}


def profile_top(function: Callable[[], object], top: int = 12, sort: str = "tottime") -> dict:
    """Run ``function`` under cProfile; its ``top`` most expensive functions and the total [s].

    Returns ``{"total_s": ..., "functions": [{"function", "calls", "tottime_s", "cumtime_s", "share"}]}`` with
    ``share`` the function's ``sort`` time over the total.
    """
    stats = _profiled(function)
    total = stats.total_tt
    index = {"tottime": 2, "cumtime": 3}[sort]
    rows = sorted(stats.stats.items(), key=lambda item: item[1][index], reverse=True)[:top]
    functions = []
    for (filename, line, name), (_, calls, tottime, cumtime, _) in rows:
        where = filename.split("site-packages/")[-1].replace(f"{REPO_ROOT}/", "")
        functions.append({
            "function": f"{where}:{line}({name})",
            "calls": int(calls),
            "tottime_s": float(tottime),
            "cumtime_s": float(cumtime),
            "share": float((tottime if sort == "tottime" else cumtime) / total) if total else 0.0,
        })
    return {"total_s": float(total), "functions": functions}


def cumulative_times(function: Callable[[], object], names: dict[str, tuple[str, str]]) -> dict:
    """Run ``function`` under cProfile; the cumulative time [s] and share of each named function.

    ``names`` maps a label to (file name ending, function name), for example
    ``{"filter": ("safety_filter.py", "filter")}``. Recursion is counted once (cProfile's cumtime).
    """
    stats = _profiled(function)
    total = stats.total_tt
    found = {label: 0.0 for label in names}
    for (filename, _, name), (_, _, _, cumtime, _) in stats.stats.items():
        for label, (suffix, function_name) in names.items():
            if filename.endswith(suffix) and name == function_name:
                found[label] += cumtime
    return {"total_s": float(total),
            "parts": [{"part": label, "cumtime_s": float(t), "share": float(t / total) if total else 0.0}
                      for label, t in found.items()]}


def _profiled(function: Callable[[], object]) -> pstats.Stats:
    profiler = cProfile.Profile()
    profiler.enable()
    function()
    profiler.disable()
    return pstats.Stats(profiler)
