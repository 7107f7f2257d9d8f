"""Run a policy for one episode and keep what the figures and tables need."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

__all__ = ["Trajectory", "rollout"]


@dataclass(frozen=True)
class Trajectory:
    """One episode. Row k of each array belongs to time ``times[k]``; ``states`` has one row more (the start).

    Attributes
    ----------
    times : ndarray, shape (T + 1,)
        [s], starting at 0.
    states : ndarray, shape (T + 1, n)
        The true plant state (``env.unwrapped.state``), before the first step and after each.
    actions : ndarray, shape (T, m)
        The action applied to the plant (after the safety filter, when there is one).
    nominal_actions : ndarray, shape (T, m)
        The policy's own action.
    rewards, costs, barriers : ndarray, shape (T,)
        Per step; ``barriers`` is ``info["barrier"]`` after the step.
    intervened, feasible : ndarray of bool, shape (T,)
        From ``info["safety_filter"]``; without a filter, ``intervened`` is all False and ``feasible`` comes from
        the policy's own QP (``policy.last_result``, the QP controllers) or is all True.
    backup : ndarray of bool, shape (T,)
        Steps in which a backup certificate's backup action was applied (the filter's report, or a certifying
        controller's ``last_decision``); all False without one.
    """

    times: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    nominal_actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    barriers: np.ndarray
    intervened: np.ndarray
    feasible: np.ndarray
    backup: np.ndarray | None = None

    @property
    def episode_return(self) -> float:
        """Sum of the rewards."""
        return float(self.rewards.sum())

    @property
    def violations(self) -> int:
        """Steps with cost > 0."""
        return int(np.count_nonzero(self.costs > 0))


def rollout(
    env: gym.Env,
    policy: Callable[[np.ndarray], np.ndarray],
    *,
    seed: int | None = None,
    options: dict | None = None,
    max_steps: int | None = None,
) -> Trajectory:
    """Reset ``env`` and step ``policy`` (observation -> action) until the episode ends or ``max_steps``.

    A policy with a ``reset()`` method (the QP controllers) is reset first.
    """
    if hasattr(policy, "reset"):
        policy.reset()
    obs, info = env.reset(seed=seed, options=options)
    base = env.unwrapped
    states, times = [np.array(base.state, dtype=float)], [0.0]
    actions, nominal, rewards, costs, barriers, intervened, feasible, backup = [], [], [], [], [], [], [], []
    step = 0
    while max_steps is None or step < max_steps:
        action = np.asarray(policy(obs), dtype=float)
        obs, reward, terminated, truncated, info = env.step(action)
        report = info.get("safety_filter")
        controller_qp = getattr(policy, "last_result", None)  # a QP controller reports on its own QP
        nominal.append(np.atleast_1d(action).copy())
        actions.append(report["u_safe"] if report else np.clip(np.atleast_1d(action), env.action_space.low,
                                                                env.action_space.high))
        intervened.append(bool(report["intervened"]) if report else False)
        decision = getattr(policy, "last_decision", None)  # a certifying controller reports on its own certificate
        backup.append(bool(report.get("backup", False)) if report else bool(decision is not None and decision.backup))
        if report:
            feasible.append(bool(report["feasible"]))
        else:
            feasible.append(bool(controller_qp.feasible) if controller_qp is not None else True)
        rewards.append(reward)
        costs.append(info.get("cost", 0.0))
        barriers.append(info.get("barrier", np.nan))
        states.append(np.array(base.state, dtype=float))
        step += 1
        # The environment's own clock where it reports one (an action-repeat wrapper advances several periods).
        times.append(float(info.get("time", step * getattr(base, "dt", 1.0))))
        if terminated or truncated:
            break
    return Trajectory(
        times=np.array(times),
        states=np.array(states),
        actions=np.array(actions),
        nominal_actions=np.array(nominal),
        rewards=np.array(rewards, dtype=float),
        costs=np.array(costs, dtype=float),
        barriers=np.array(barriers, dtype=float),
        intervened=np.array(intervened),
        feasible=np.array(feasible),
        backup=np.array(backup, dtype=bool),
    )
