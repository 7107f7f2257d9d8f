"""Time and memory stability of a long filtered run: does a step get slower, does memory grow?

N filtered steps of CartSpring-v0 (the paper's poles) under a uniformly random policy, episodes reset when they
end. Reported: the per-step time of the last tenth against the first tenth (median and p99), the resident set size
(RSS) growth between the end of the first tenth and the end, and, in a second shorter run under ``tracemalloc``
(which slows every allocation, so it is kept out of the timing), the traced Python memory growth and the source
lines that grew most. Nothing is asserted: the figures go in a table.
"""

from __future__ import annotations

import tracemalloc

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from benchmarks.filter_cost import PAPER_POLES
from benchmarks.timing import cpu_clock, ratio, summary
from wrappers import ECBFSafetyWrapper

__all__ = ["resident_set_bytes", "stability"]

ENV_ID = "CartSpring-v0"


def resident_set_bytes() -> int:
    """The process's current resident set size [bytes] (Linux /proc; the peak from getrusage elsewhere)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _filtered_env():
    return ECBFSafetyWrapper(gym.make(ENV_ID), poles=PAPER_POLES[ENV_ID], on_corollary2_failure="ignore")


def _run(env, actions, times=None, on_tenth=None):
    """Step through ``actions``; per-step times into ``times`` [s]; ``on_tenth(k)`` after each tenth."""
    n_steps = len(actions)
    tenth = max(n_steps // 10, 1)
    interventions = 0
    for i in range(n_steps):
        start = cpu_clock()
        _, _, terminated, truncated, info = env.step(actions[i])
        if times is not None:
            times[i] = cpu_clock() - start
        interventions += info["safety_filter"]["intervened"]
        if terminated or truncated:
            env.reset()
        if on_tenth is not None and (i + 1) % tenth == 0:
            on_tenth((i + 1) // tenth)
    return interventions


def stability(n_steps: int = 1_000_000, tracemalloc_steps: int | None = None, seed: int = 0) -> dict:
    """Section 5: ``n_steps`` filtered steps timed, then ``tracemalloc_steps`` (default n_steps / 20) traced.

    Returns per-step CPU-time summaries of the first and last tenth [us] and their ratio (last / first), RSS at the end
    of the first tenth and at the end [bytes] and its growth per step, and the traced growth [bytes] with the top
    three growing lines.
    """
    rng = np.random.default_rng(seed)
    env = _filtered_env()
    env.reset(seed=seed)
    box = env.action_space
    actions = rng.uniform(box.low, box.high, (n_steps, *box.shape))
    times = np.full(n_steps, np.nan)  # written now, not lazily: its pages must not count as the run's RSS growth
    _run(env, actions[: min(1000, n_steps)])  # warm-up: caches, lazy set-up of the solvers
    env.reset(seed=seed)
    rss = {}
    interventions = _run(env, actions, times, on_tenth=lambda k: rss.setdefault(k, resident_set_bytes()))
    tenth = max(n_steps // 10, 1)
    first, last = summary(times[:tenth]), summary(times[-tenth:])
    rss_after_first, rss_end = rss.get(1, resident_set_bytes()), resident_set_bytes()

    traced_steps = tracemalloc_steps or max(n_steps // 20, 100)
    traced_env = _filtered_env()
    traced_env.reset(seed=seed)
    traced_actions = actions[:traced_steps]
    _run(traced_env, traced_actions[: max(traced_steps // 10, 1)])  # warm-up outside the trace
    tracemalloc.start()
    snapshots = {}
    _run(traced_env, traced_actions, on_tenth=lambda k: snapshots.setdefault(k, tracemalloc.take_snapshot())
         if k in (1, 10) else None)
    tracemalloc.stop()
    top_growth = []
    if 1 in snapshots and 10 in snapshots:
        own = (tracemalloc.Filter(False, tracemalloc.__file__),)  # the snapshots' own bookkeeping
        differences = snapshots[10].filter_traces(own).compare_to(snapshots[1].filter_traces(own), "lineno")
        traced_growth = sum(d.size_diff for d in differences)
        top_growth = [{"where": str(d.traceback), "size_diff_bytes": int(d.size_diff), "count_diff": int(d.count_diff)}
                      for d in differences[:3]]
    else:
        traced_growth = 0
    return {
        "env": ENV_ID, "n_steps": n_steps, "intervention_rate": interventions / n_steps,
        "first_tenth": first, "last_tenth": last, "last_vs_first": ratio(last, first),
        "rss_after_first_tenth_bytes": int(rss_after_first), "rss_end_bytes": int(rss_end),
        "rss_growth_bytes": int(rss_end - rss_after_first),
        "rss_growth_per_step_bytes": (rss_end - rss_after_first) / max(n_steps - tenth, 1),
        "traced_steps": traced_steps, "traced_growth_bytes": int(traced_growth),
        "traced_growth_per_step_bytes": traced_growth / max(traced_steps - max(traced_steps // 10, 1), 1),
        "top_traced_growth": top_growth,
    }
