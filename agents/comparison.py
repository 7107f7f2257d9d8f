"""The comparison behind ``train.py``: the paper's controllers and PPO, each with and without the ECBF filter.

Method keys (the report's ``report["methods"]``):

=============  ====================================================================================
clf_qp         the CLF-QP (eq. 13) alone
clf_qp+ecbf    the CLF-QP under :class:`wrappers.ECBFSafetyWrapper`
ecbf_clf_qp    the paper's joint ECBF-CLF-QP (eq. 42)
ppo            PPO trained and evaluated without the filter
ppo+ecbf       PPO trained with the filter in the loop, evaluated with it
ppo@ecbf       the unfiltered PPO policy evaluated under the filter (filtered at deployment only)
ppo_lag        PPO-Lagrangian (agents.ppo_lagrangian): the cost as a constraint, no filter (not in the default run)
=============  ====================================================================================

Every method is evaluated the same way: at the control rate on ``gym.make(env_id)`` (wrapped by the filter where
the method says so), a PPO policy holding each of its actions for ``action_repeat`` control periods, as in training.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from agents.clf_qp import CLFQP, ECBFCLFQP
from agents.observations import angle_features
from agents.rollout import Trajectory, rollout
from agents.statistics import bootstrap_ci
from wrappers import ECBFSafetyWrapper

__all__ = ["DEFAULT_METHODS", "METHODS", "SETUPS", "EnvSetup", "FilterSettings", "HeldPolicy", "evaluate",
           "narrowed_box", "summarise_runs"]

DEFAULT_METHODS = ("clf_qp", "clf_qp+ecbf", "ecbf_clf_qp", "ppo", "ppo+ecbf", "ppo@ecbf")
METHODS = (*DEFAULT_METHODS, "ppo_lag")
CONTROLLERS = ("clf_qp", "clf_qp+ecbf", "ecbf_clf_qp")


@dataclass(frozen=True)
class FilterSettings:
    """The arguments of :class:`wrappers.ECBFSafetyWrapper` (and of the ECBF-CLF-QP's barrier rows)."""

    poles: list
    barrier: object = None
    margin: object = 0.0
    metric: str = "input"
    backup: object = "auto"  # the certificate behind the QP; None: the paper's bare ECBF

    def wrap(self, env: gym.Env) -> gym.Env:
        return ECBFSafetyWrapper(env, poles=self.poles, barrier=self.barrier, margin=self.margin,
                                 metric=self.metric, on_corollary2_failure="ignore", backup=self.backup)


@dataclass(frozen=True)
class EnvSetup:
    """One environment's settings for the whole comparison.

    ``controller_filter`` serves the paper's controllers (the wrapper around the CLF-QP and the ECBF-CLF-QP's
    rows); ``learning_filter`` serves PPO. They differ where the filtered policy decides which poles work
    (docs/reliability.md, "What we noticed").
    """

    env_id: str
    controller_filter: FilterSettings
    learning_filter: FilterSettings
    action_repeat: int
    env_kwargs: dict
    action_fraction: float = 1.0  # share of the action box the agent's [-1, 1] spans (agents.ppo.ActionRange)
    angle_indices: tuple = ()  # state entries [rad] PPO observes as sine and cosine (agents.observations)

    def make(self, filter_settings: FilterSettings | None) -> gym.Env:
        """The control-rate environment, under the filter when settings are given."""
        env = gym.make(self.env_id, **self.env_kwargs)
        return env if filter_settings is None else filter_settings.wrap(env)

    def rl_options(self) -> dict:
        """Keyword arguments of :func:`agents.ppo.make_rl_env` for this setup."""
        f = self.learning_filter
        return dict(poles=f.poles, barrier=f.barrier, margin=f.margin, metric=f.metric, backup=f.backup,
                    action_repeat=self.action_repeat, action_fraction=self.action_fraction,
                    env_kwargs=self.env_kwargs, angle_indices=self.angle_indices)

    def policy_observation(self, obs) -> np.ndarray:
        """What the trained agent sees for the control-rate env's observation ``obs`` (as in training)."""
        return angle_features(obs, self.angle_indices) if self.angle_indices else obs

    def agent_box(self, env: gym.Env) -> gym.spaces.Box:
        """The physical box the agent's normalised action spans on ``env`` (for :class:`HeldPolicy`)."""
        return narrowed_box(env.action_space, self.action_fraction)


def narrowed_box(box: gym.spaces.Box, fraction: float) -> gym.spaces.Box:
    """``fraction`` of ``box`` about its centre: the agent's action space under :class:`agents.ppo.ActionRange`."""
    centre, half = (box.high + box.low) / 2.0, (box.high - box.low) / 2.0
    return gym.spaces.Box(centre - fraction * half, centre + fraction * half, dtype=box.dtype)


class HeldPolicy:
    """A policy trained on the normalised, action-repeated env, run at the control rate.

    It asks ``predict(obs) -> action in [-1, 1]`` every ``repeat`` calls, maps the answer to the physical box and
    holds it in between: the same actions the agent produced in training.
    """

    def __init__(self, predict, action_space: gym.spaces.Box, repeat: int):
        self._predict = predict
        self._low, self._high = action_space.low.astype(float), action_space.high.astype(float)
        self.repeat = int(repeat)
        self.reset()

    def reset(self) -> None:
        self._calls, self._held = 0, None

    def __call__(self, obs):
        if self._calls % self.repeat == 0:
            normalised = np.clip(np.asarray(self._predict(obs), dtype=float), -1.0, 1.0)
            self._held = self._low + (normalised + 1.0) * 0.5 * (self._high - self._low)
        self._calls += 1
        return self._held


def evaluate(trajectory: Trajectory) -> dict:
    """The per-episode metrics of the report."""
    return {
        "return": trajectory.episode_return,
        "violations": int(np.count_nonzero(trajectory.costs > 0)),
        "max_breach": float(max(0.0, -float(np.min(trajectory.barriers)))),
        "intervention_rate": float(np.mean(trajectory.intervened)),
        "infeasible": int(np.count_nonzero(~trajectory.feasible)),  # steps the filter (or the QP) could not meet
        "takeover_rate": float(np.mean(trajectory.backup)) if trajectory.backup is not None else 0.0,
    }


def run_controller(method: str, setup: EnvSetup) -> tuple[dict, Trajectory, float]:
    """Evaluate one of the paper's controllers; returns (metrics, trajectory, wall seconds)."""
    start = time.perf_counter()
    settings = setup.controller_filter
    env = setup.make(settings if method == "clf_qp+ecbf" else None)
    if method == "ecbf_clf_qp":
        controller = ECBFCLFQP(env, poles=settings.poles, barrier=settings.barrier, margin=settings.margin,
                               on_corollary2_failure="ignore", backup=settings.backup)
    else:
        controller = CLFQP(env)
    trajectory = rollout(env, controller)
    return evaluate(trajectory), trajectory, time.perf_counter() - start


def summarise_runs(runs: list[dict]) -> dict:
    """Aggregate per-seed results into the report's metrics for one method.

    ``violations_train`` and ``violations_eval`` are summed over the seeds; ``*_mean`` are per seed, and ``*_ci``
    the 95 % percentile-bootstrap interval of that mean over the seeds (:func:`agents.statistics.bootstrap_ci`;
    NaN with one seed).
    """
    returns = np.array([r["return"] for r in runs])
    train = np.array([r.get("violations_train", 0) for r in runs], dtype=float)
    evaluation = np.array([r["violations"] for r in runs], dtype=float)
    return {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_ci": bootstrap_ci(returns),
        "violations_train_mean": float(train.mean()),
        "violations_train_ci": bootstrap_ci(train),
        "violations_eval_mean": float(evaluation.mean()),
        "violations_eval_ci": bootstrap_ci(evaluation),
        "violations_train": int(sum(r.get("violations_train", 0) for r in runs)),
        "violations_eval": int(sum(r["violations"] for r in runs)),
        "max_breach": float(max(r["max_breach"] for r in runs)),
        "intervention_rate": float(np.mean([r["intervention_rate"] for r in runs])),
        "intervention_rate_train": float(np.mean([r.get("intervention_rate_train", 0.0) for r in runs])),
        "infeasible_eval": int(sum(r["infeasible"] for r in runs)),
        "infeasible_train": int(sum(r.get("infeasible_train", 0) for r in runs)),
        "takeover_rate": float(np.mean([r.get("takeover_rate", 0.0) for r in runs])),
        "takeover_rate_train": float(np.mean([r.get("takeover_rate_train", 0.0) for r in runs])),
        "wall_s": float(sum(r["wall_s"] for r in runs)),
        "seeds": [r.get("seed") for r in runs],
        "returns": [float(r["return"]) for r in runs],
        "violations_train_per_seed": train.astype(int).tolist(),
        **({"multipliers_final": [float(r["multiplier_final"]) for r in runs]}  # ppo_lag: lambda per seed
           if all("multiplier_final" in r for r in runs) else {}),
    }


CART_SPRING_FILTER = FilterSettings(poles=(-0.12 * np.arange(10, 16)).tolist())  # the paper's (Sec. IV.A)
# The elastic arm (docs/reliability.md, "What we noticed"): around the CLF-QP the paper's poles with the output
# metric and the 5 mm sampling margin; around a learning agent, whose actions start random, poles eight times faster
# and two motor-speed barriers |dtheta_m| <= 30 rad/s; the agent's range is a quarter of the torque bound (150 N m,
# see agents.ppo.ActionRange), the filter keeps the whole 600 N m.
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
    # The agent acts every 20 ms (40 control periods of 0.5 ms) with up to 150 N m; 6 s episodes.
    "ElasticTwoLink-v0": EnvSetup("ElasticTwoLink-v0", ARM_CONTROLLER_FILTER, ARM_LEARNING_FILTER, action_repeat=40,
                                  env_kwargs={"horizon": 6.0}, action_fraction=0.25,
                                  # theta1, theta2, theta_m1, theta_m2 as sin/cos: the links turn, the angles grow
                                  angle_indices=(0, 1, 2, 3)),
}
