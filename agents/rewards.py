"""What a learning agent is rewarded for in training, where it differs from the environment's own reward.

ElasticTwoLink-v0 rewards ``-dt (|theta - theta_d|^2 + c |tau|^2)`` per control period (the paper's task, reach
theta_d and stay there). The quadratic's slope vanishes at the goal: an arm at rest 0.15 rad from theta_d loses
0.02 per second of its episode, against a return of about -15 for the swing, and PPO's policies settle there
(docs/rl_comparison.md). :class:`TrackingErrorPenalty` adds ``-w |y|_1`` per second, y = h(x) the plant's tracking
output (paper eq. 2, here theta - theta_d): a penalty with the same minimiser (y = 0) but a slope ``w`` at every
y != 0, so the last tenths of a radian are worth learning.

It is a training signal only. Evaluations score the environment's own reward, and the wrapper hands it on in
``info["task_reward"]``, which :class:`agents.ppo.SafetyStatsCallback` records in the training curve.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["TrackingErrorPenalty"]


class TrackingErrorPenalty(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Subtract ``weight * duration * |h(x)|_1`` from each step's reward, x the state the step ended in.

    Parameters
    ----------
    env : gymnasium.Env
        An environment whose unwrapped environment reveals its plant with a tracking output
        (``env.unwrapped.plant.output``) and its control period ``env.unwrapped.dt`` [s]; the wrapper reads the
        state from ``env.unwrapped.state``.
    weight : float
        w > 0 [reward per (output unit s)]; on ElasticTwoLink-v0 [1 / (rad s)].

    A step's duration is ``info["control_steps"]`` control periods when the step holds its action for several
    (:class:`agents.ppo.ActionRepeat`), else one: the penalty is the rectangle rule of ``w |y|_1`` over the step,
    with y at its end. ``info["task_reward"]`` is the reward before the penalty.
    """

    def __init__(self, env: gym.Env, weight: float):
        weight = float(weight)
        if not (np.isfinite(weight) and weight > 0):
            raise ValueError(f"weight must be a finite number > 0; got {weight!r}")
        plant = getattr(env.unwrapped, "plant", None)
        if plant is None or plant.output is None:
            raise ValueError("TrackingErrorPenalty needs env.unwrapped.plant with a tracking output; "
                             f"{env.unwrapped!r} has none")
        gym.utils.RecordConstructorArgs.__init__(self, weight=weight)
        gym.Wrapper.__init__(self, env)
        self.weight = weight
        self._plant = plant

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        base = self.env.unwrapped
        duration = int(info.get("control_steps", 1)) * float(base.dt)
        error = float(np.abs(self._plant.evaluate_output(np.asarray(base.state, dtype=float))).sum())
        info = {**info, "task_reward": float(reward)}
        return obs, float(reward) - self.weight * duration * error, terminated, truncated, info
