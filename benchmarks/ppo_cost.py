"""PPO training wall time with the ECBF filter in the loop against without it, on the same budget.

Both runs use :func:`agents.ppo.train_ppo` with train.py's settings for CartSpring-v0 (``agents.comparison.SETUPS``:
the filter's poles, the action repeat of 20 control periods, 20 s episodes) and the same seed; only ``filtered``
differs. A cProfile of the filtered environment's step (the agent's view: filter, action repeat, rescaling) says
where the time goes.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.timing import StepTimer, cumulative_times, interleaved_samples, profile_top, ratio, summary

__all__ = ["FILTERED_STEP_PARTS", "ppo_cost", "profile_filtered_step"]

ENV_ID = "CartSpring-v0"
TARGET_RATIO = 1.15  # filtered training at most 15 % slower (issue 5)
# (file name ending, function name) of the parts of one agent step, for the cumulative-time breakdown.
FILTERED_STEP_PARTS = {
    "agent step (ActionRepeat.step)": ("agents/ppo.py", "step"),
    "ECBFSafetyWrapper.step": ("wrappers/safety_filter.py", "step"),
    "ECBFSafetyWrapper.filter": ("wrappers/safety_filter.py", "filter"),
    "ExponentialCBF.row_values (Lie derivatives + row)": ("wrappers/ecbf.py", "row_values"),
    "LieDerivatives.values (compiled chain)": ("wrappers/lie_derivatives.py", "values"),
    "SafetyQP.project_one_row (closed form)": ("wrappers/qp.py", "project_one_row"),
    "SafetyQP.solve (scaling, checks, piqp)": ("wrappers/qp.py", "solve"),
    "SafetyQP._relaxed (second QP)": ("wrappers/qp.py", "_relaxed"),
    "PlantEnv.step (the plant)": ("safe_envs/base.py", "step"),
}


def _setup():
    from agents.comparison import SETUPS  # train.py's settings, so the benchmark trains what the project trains

    return SETUPS[ENV_ID]


def ppo_cost(timesteps: int = 20000, seed: int = 0, ppo_kwargs: dict | None = None, torch_threads: int | None = 1,
             env_agent_steps: int = 500, repeats: int = 2) -> dict:
    """Wall time [s] of PPO training unfiltered and filtered on ``timesteps`` agent steps, and their ratio.

    Each is trained ``repeats`` times, in the order unfiltered, filtered, filtered, unfiltered, ... (so a slow drift
    of the machine's speed falls on both alike); the ratio is of their mean wall times, and each run's time is
    reported too.

    ``ppo_kwargs`` (default none: train.py's PPO, which collects 2048 agent steps per update) is for tiny test
    runs only. ``torch_threads`` (default 1) is set with ``torch.set_num_threads`` for the whole section: on a
    small shared machine torch's default of one thread per core spends the PPO update waiting for cores other
    processes hold, which swamps the filter's share (None keeps torch's default). Also reported: the environment
    alone, filtered over unfiltered, per agent step (``env_agent_steps`` random agent actions, interleaved), the
    part of training the filter can change.
    """
    import torch

    from agents.ppo import train_ppo

    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    setup = _setup()
    # One tiny untimed run first: torch's and SB3's one-time set-up would otherwise land on the first timed run.
    train_ppo(setup.env_id, filtered=False, timesteps=32, seed=seed,
              ppo_kwargs={"n_steps": 32, "batch_size": 32, "n_epochs": 1}, **setup.rl_options())
    if int(repeats) != repeats or repeats < 1:
        raise ValueError(f"repeats must be a positive integer; got {repeats!r}")
    walls = {False: [], True: []}
    order = [(False, True) if index % 2 == 0 else (True, False) for index in range(int(repeats))]
    for filtered in (flag for pair in order for flag in pair):
        start = time.perf_counter()
        _, curve = train_ppo(setup.env_id, filtered=filtered, timesteps=timesteps, seed=seed, ppo_kwargs=ppo_kwargs,
                             **setup.rl_options())
        walls[filtered].append(time.perf_counter() - start)
        if filtered:
            intervention_rate = curve.intervention_rate  # the same every repeat: same seed, same run
    env_step = _agent_step_cost(env_agent_steps, seed)
    unfiltered, filtered = float(np.mean(walls[False])), float(np.mean(walls[True]))
    return {
        "env": ENV_ID, "timesteps": timesteps, "control_steps": timesteps * setup.action_repeat,
        "torch_threads": torch.get_num_threads(), "repeats": int(repeats), **env_step,
        "unfiltered_s": unfiltered, "filtered_s": filtered, "ratio": filtered / unfiltered,
        "unfiltered_runs_s": walls[False], "filtered_runs_s": walls[True],
        "target": TARGET_RATIO, "meets_target": bool(filtered / unfiltered <= TARGET_RATIO),
        "intervention_rate": float(intervention_rate),
    }


def _agent_step_cost(agent_steps: int, seed: int) -> dict:
    """Per agent step of the training environment [us], filtered and unfiltered, interleaved; and the ratio."""
    from agents.ppo import make_rl_env

    timers = {}
    for filtered in (False, True):
        env = make_rl_env(ENV_ID, filtered=filtered, **_setup().rl_options())
        env.action_space.seed(seed)
        timers[filtered] = StepTimer(env, [env.action_space.sample() for _ in range(agent_steps)], seed=seed)
    samples = interleaved_samples(timers, agent_steps, block=20)
    unfiltered, filtered = summary(samples[False]), summary(samples[True])
    return {"agent_step_unfiltered_us": unfiltered["median_us"], "agent_step_filtered_us": filtered["median_us"],
            "agent_step_ratio": ratio(filtered, unfiltered)}


def profile_filtered_step(agent_steps: int = 500, top: int = 12, seed: int = 0) -> dict:
    """cProfile of ``agent_steps`` steps of the filtered training environment under random agent actions.

    Returns the cumulative time and share of each of :data:`FILTERED_STEP_PARTS` and the ``top`` functions by own
    time.
    """
    from agents.ppo import make_rl_env

    env = make_rl_env(ENV_ID, filtered=True, **_setup().rl_options())
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, (agent_steps, *env.action_space.shape))

    def steps():
        env.reset(seed=seed)
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()

    steps()  # warm-up outside the profile
    return {"parts": cumulative_times(steps, FILTERED_STEP_PARTS), "top": profile_top(steps, top=top)}
