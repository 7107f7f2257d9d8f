"""PPO (stable-baselines3) on the revealed plants, with or without the ECBF filter in the loop.

The environment an agent sees is built in one place, :func:`make_rl_env`, in this order::

    gym.make(env_id)  ->  ECBFSafetyWrapper (optional)  ->  ActionRange (optional)  ->  ActionRepeat
                      ->  RescaleAction([-1, 1])

so the filter acts every control period in physical units, while the agent acts every ``action_repeat`` periods on
a normalised action (PPO's Gaussian policy wants [-1, 1]).

What PPO learns from when the filter changes its action (``learn_from``):

- ``"nominal"`` (default): SB3 stores the policy's own (pre-filter) action with that action's log-probability. The
  pair is consistent, so the PPO ratio is exact, and the filter is simply part of the environment's dynamics from
  the agent's point of view. The agent can be told about interventions through ``intervention_penalty`` (reward
  minus the penalty times the squared correction, normalised by the action range), default 0.
- ``"filtered"``: the buffer gets the action the plant received instead (the mean of the filtered actions over
  the held control periods, normalised), with its log-probability recomputed under the same policy, so the agent
  learns from what was applied. Off the policy's own samples, the PPO ratio then starts away from 1 where the
  filter intervened.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from agents.comparison import narrowed_box
from agents.observations import AngleFeatures, OutputFeatures
from agents.rewards import TrackingErrorPenalty
from safe_envs.randomisation import RandomParameters
from wrappers import ECBFSafetyWrapper, FilterOptions

try:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize
except ImportError as error:  # pragma: no cover - only without the extra
    raise ImportError('agents.ppo needs stable-baselines3 and torch: pip install -e ".[rl]"') from error

__all__ = ["ActionRange", "ActionRepeat", "InterventionPenalty", "SafetyStatsCallback", "TrainingCurve", "make_rl_env",
           "train_ppo"]


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Hold each action for ``repeat`` steps of the wrapped environment.

    The reward is the sum over the held steps; ``info["cost"]`` is the number of held steps that ended outside the
    safe set, ``info["control_steps"]`` the number of steps taken, ``info["interventions"]`` how many of them the
    safety filter changed (0 without a filter), ``info["infeasible"]`` how many it reported infeasible,
    ``info["takeovers"]`` how many the certificate's backup acted in, and
    ``info["applied_action"]`` the mean action the plant received. ``info["barrier"]`` is the smallest barrier value
    seen, and ``info["safety_filter"]`` the last step's report, when there is one.

    With an ``inner_loop`` (:class:`agents.inner_loops.MotorPositionLoop`) the action is the loop's (a motor-angle
    offset, ``inner_loop.action_space``): the loop's target is set from the state at the decision and held, and
    every step sends the loop's torque towards it, clipped to the wrapped action box (narrowed by
    :class:`ActionRange` below, when there is one).
    """

    def __init__(self, env: gym.Env, repeat: int, inner_loop=None):
        if int(repeat) != repeat or repeat < 1:
            raise ValueError(f"repeat must be a positive integer; got {repeat!r}")
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat, inner_loop=inner_loop)
        gym.Wrapper.__init__(self, env)
        self.repeat = int(repeat)
        self.inner_loop = inner_loop
        if inner_loop is not None:
            self.action_space = inner_loop.action_space

    def step(self, action):
        total_reward, cost, interventions, infeasible, takeovers, lowest_barrier = 0.0, 0.0, 0, 0, 0, np.inf
        box = self.env.action_space
        applied = np.zeros(box.shape)
        loop, plant_action = self.inner_loop, action
        if loop is not None:
            reference = loop.reference(self.env.unwrapped.state, action)
        for steps in range(1, self.repeat + 1):
            if loop is not None:
                plant_action = loop.torque(self.env.unwrapped.state, reference, box.low, box.high)
            obs, reward, terminated, truncated, info = self.env.step(plant_action)
            total_reward += float(reward)
            cost += float(info.get("cost", 0.0))
            lowest_barrier = min(lowest_barrier, float(info.get("barrier", np.inf)))
            report = info.get("safety_filter")
            interventions += int(bool(report and report["intervened"]))
            infeasible += int(bool(report and not report["feasible"]))
            takeovers += int(bool(report and report.get("backup", False)))
            applied += report["u_safe"] if report else np.clip(plant_action, box.low, box.high)
            if terminated or truncated:
                break
        info = dict(info)
        info.update(cost=cost, control_steps=steps, interventions=interventions, infeasible=infeasible,
                    takeovers=takeovers,
                    barrier=lowest_barrier,
                    applied_action=applied / steps)
        return obs, total_reward, terminated, truncated, info


class ActionRange(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Narrow the action space the agent sees to ``fraction`` of the plant's box, about its centre.

    Under :class:`gymnasium.wrappers.RescaleAction` the agent's [-1, 1] then spans this sub-box, while the safety
    filter below keeps the whole box for its corrections. On ElasticTwoLink-v0 a random policy holding torques of
    up to 600 N m for 20 ms puts the arm where no bounded torque can keep the end effector above the limit; a
    quarter of the range (150 N m, above the ECBF-CLF-QP's peak) keeps exploration inside what the filter can
    catch (docs/guide.md, "train.py").
    """

    def __init__(self, env: gym.Env, fraction: float):
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1]; got {fraction!r}")
        gym.utils.RecordConstructorArgs.__init__(self, fraction=fraction)
        gym.ActionWrapper.__init__(self, env)
        self.action_space = narrowed_box(env.action_space, fraction)

    def action(self, action):
        return np.clip(action, self.action_space.low, self.action_space.high)


class InterventionPenalty(gym.Wrapper):
    """Subtract ``penalty * ||(u_safe - u_nominal) / half-range||^2`` from each step's reward."""

    def __init__(self, env: gym.Env, penalty: float):
        super().__init__(env)
        self.penalty = float(penalty)
        self._half_range = (env.action_space.high - env.action_space.low) / 2.0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        report = info.get("safety_filter")
        if report is not None and self.penalty:
            correction = (report["u_safe"] - np.nan_to_num(report["u_nominal"])) / self._half_range
            reward = float(reward) - self.penalty * float(correction @ correction)
        return obs, reward, terminated, truncated, info


def make_rl_env(
    env_id: str,
    *,
    filtered: bool,
    filter_options: FilterOptions | None = None,
    action_repeat: int = 1,
    action_fraction: float = 1.0,
    intervention_penalty: float = 0.0,
    env_kwargs: dict | None = None,
    angle_indices=(),
    observe_output: bool = False,
    inner_loop=None,
    tracking_penalty: float = 0.0,
    parameter_spread: float = 0.0,
    **shorthand,
) -> gym.Env:
    """The environment a learning agent sees (see the module docstring for the order of the wrappers).

    With ``filtered``, :class:`wrappers.ECBFSafetyWrapper` with ``filter_options`` (a :class:`wrappers.FilterOptions`;
    default ``FilterOptions(on_corollary2_failure="ignore")``: an agent resets thousands of times, and a warning at
    every start that fails Corollary 2 would bury the run's output) and the filter's flat keywords ``**shorthand``
    (:data:`wrappers.filter_options.SHORTHAND`: ``poles``, ``barrier``, ``backup``, ...) applied over them.
    ``action_fraction`` < 1 narrows the plant's torques (:class:`ActionRange`) below the action repeat.
    ``angle_indices`` (state entries in radians) are observed as their sine and cosine
    (:class:`agents.observations.AngleFeatures`, outermost), and ``observe_output`` appends the plant's tracking
    output y = h(x) (:class:`agents.observations.OutputFeatures`, inside the angle features); the filter still
    reads the true state. With an ``inner_loop`` (:class:`agents.inner_loops.MotorPositionLoop`) the agent commands
    the loop's targets (:class:`ActionRepeat`), whose torques ``action_fraction`` narrows. ``tracking_penalty`` > 0 adds
    ``-tracking_penalty |y|_1`` per second to the reward PPO learns from (:class:`agents.rewards.TrackingErrorPenalty`,
    above the action repeat); ``info["task_reward"]`` keeps the environment's own. ``parameter_spread`` > 0 draws
    each episode's true parameters within nominal (1 +- spread) (:class:`safe_envs.RandomParameters`, innermost:
    the filter keeps the nominal model).
    """
    # Built whether or not it filters: a misspelt keyword is refused by name, not dropped with the filter.
    if filter_options is None:
        filter_options = FilterOptions(on_corollary2_failure="ignore")
    filter_options = FilterOptions.build(filter_options, **shorthand)
    env = gym.make(env_id, **(env_kwargs or {}))
    if parameter_spread:
        env = RandomParameters(env, parameter_spread)
    if filtered:
        env = ECBFSafetyWrapper(env, filter_options)
        if intervention_penalty:
            env = InterventionPenalty(env, intervention_penalty)
    if action_fraction != 1.0:
        env = ActionRange(env, action_fraction)
    env = ActionRepeat(env, action_repeat, inner_loop=inner_loop)
    if tracking_penalty:
        env = TrackingErrorPenalty(env, tracking_penalty)
    env = gym.wrappers.RescaleAction(env, -1.0, 1.0)
    if observe_output:
        env = OutputFeatures(env)
    return AngleFeatures(env, angle_indices) if len(angle_indices) else env


@dataclass
class TrainingCurve:
    """What the callback saw, one entry per finished episode (all environments together)."""

    timesteps: list = field(default_factory=list)  # agent steps when the episode ended
    returns: list = field(default_factory=list)
    cumulative_violations: list = field(default_factory=list)  # control steps with cost > 0, so far
    violations: int = 0
    control_steps: int = 0
    interventions: int = 0
    infeasible: int = 0  # control steps the filter reported infeasible (it applied the least-violating action)
    takeovers: int = 0  # control steps in which the certificate's backup action replaced the QP's answer

    @property
    def takeover_rate(self) -> float:
        """Share of control steps in which the backup acted."""
        return self.takeovers / self.control_steps if self.control_steps else 0.0

    @property
    def intervention_rate(self) -> float:
        """Share of control steps in which the filter changed the action."""
        return self.interventions / self.control_steps if self.control_steps else 0.0


class SafetyStatsCallback(BaseCallback):
    """Counts violations and interventions during training from ``self.locals["infos"]`` and logs them.

    Logged each rollout: ``safety/violations`` (cumulative control steps with cost > 0) and
    ``safety/intervention_rate``. The :class:`TrainingCurve` is ``self.curve``. With ``learn_from="filtered"``
    it also swaps the stored actions for the applied ones (see the module docstring); ``physical_box`` is then the
    (low, high) of the plant's action space behind the [-1, 1] rescaling.
    """

    def __init__(self, learn_from: str = "nominal", physical_box=None, verbose: int = 0):
        super().__init__(verbose)
        if learn_from not in ("nominal", "filtered"):
            raise ValueError(f"learn_from must be 'nominal' or 'filtered'; got {learn_from!r}")
        if learn_from == "filtered" and physical_box is None:
            raise ValueError("learn_from='filtered' needs physical_box=(low, high) of the plant's action space")
        self.learn_from = learn_from
        self._box = None if physical_box is None else tuple(np.asarray(b, dtype=float) for b in physical_box)
        self.curve = TrainingCurve()
        self._episode_returns = None

    def _on_training_start(self) -> None:
        self._episode_returns = np.zeros(self.training_env.num_envs)

    def _on_step(self) -> bool:
        dones = self.locals["dones"]
        normaliser = self.model.get_vec_normalize_env()  # the curve keeps the environment's own rewards
        rewards = self.locals["rewards"] if normaliser is None else normaliser.get_original_reward()
        if all("task_reward" in info for info in self.locals["infos"]):  # before a training-only penalty
            rewards = np.array([info["task_reward"] for info in self.locals["infos"]])
        self._episode_returns += rewards
        for i, info in enumerate(self.locals["infos"]):
            self.curve.violations += round(info.get("cost", 0.0))
            self.curve.control_steps += int(info.get("control_steps", 1))
            self.curve.interventions += int(info.get("interventions", 0))
            self.curve.infeasible += int(info.get("infeasible", 0))
            self.curve.takeovers += int(info.get("takeovers", 0))
            if dones[i]:
                self.curve.timesteps.append(int(self.num_timesteps))
                self.curve.returns.append(float(self._episode_returns[i]))
                self.curve.cumulative_violations.append(self.curve.violations)
                self._episode_returns[i] = 0.0
        if self.learn_from == "filtered":
            self._store_applied_actions()
        return True

    def _store_applied_actions(self) -> None:
        import torch

        low, high = self._box
        applied = np.array([info["applied_action"] for info in self.locals["infos"]])
        normalised = np.clip(2.0 * (applied - low) / (high - low) - 1.0, -1.0, 1.0)
        actions = self.locals["actions"]
        normalised = normalised.reshape(actions.shape).astype(actions.dtype)
        with torch.no_grad():
            _, log_prob, _ = self.model.policy.evaluate_actions(
                self.locals["obs_tensor"], torch.as_tensor(normalised, device=self.model.device)
            )
        actions[...] = normalised  # the arrays SB3 adds to its rollout buffer right after this callback
        self.locals["log_probs"].copy_(log_prob.reshape(self.locals["log_probs"].shape))

    def _on_rollout_end(self) -> None:
        self.logger.record("safety/violations", self.curve.violations)
        self.logger.record("safety/intervention_rate", self.curve.intervention_rate)
        self.logger.record("safety/infeasible_steps", self.curve.infeasible)
        self.logger.record("safety/takeover_rate", self.curve.takeover_rate)


def train_ppo(
    env_id: str,
    *,
    filtered: bool,
    timesteps: int,
    seed: int,
    n_envs: int = 1,
    device: str = "cpu",
    tensorboard_log: str | None = None,
    progress_bar: bool = False,
    ppo_kwargs: dict | None = None,
    learn_from: str = "nominal",
    normalize_reward: bool = True,
    vec_env: str = "dummy",
    algorithm=PPO,
    **env_options,
):
    """Train PPO on :func:`make_rl_env` (``n_envs`` copies); returns ``(model, curve)``.

    ``vec_env`` is ``"dummy"`` (SB3's DummyVecEnv: the copies stepped in turn in this process) or ``"subproc"``
    (SubprocVecEnv: one process per copy, each building its own plant and filter: the filter acts every control
    period, below the action repeat, and inside each worker it was measured cheaper than one batched filter here,
    docs/portability.md).

    ``normalize_reward`` (default) divides the rewards PPO learns from by a running estimate of the discounted
    return's standard deviation (SB3's ``VecNormalize(norm_obs=False)``). Exploring PPO on the undamped cart chain
    pushes the carts metres away, with episode returns down to -1e4 against -33 for the CLF-QP; unscaled, the value
    loss then dominates the gradient that SB3 clips to norm 0.5, and the policy barely learns (docs/guide.md, train.py).
    Observations are left as they are, so the policy is a function of the plant's state, as the filter is. The
    training curve records the environment's own rewards.

    ``algorithm`` is the learner, :class:`stable_baselines3.PPO` or a subclass taking its arguments (such as
    :class:`agents.ppo_lagrangian.PPOLagrangian`, whose own arguments go in ``ppo_kwargs``).
    """
    if vec_env not in ("dummy", "subproc"):
        raise ValueError(f"vec_env must be 'dummy' or 'subproc'; got {vec_env!r}")
    if learn_from == "filtered" and env_options.get("inner_loop") is not None:
        raise ValueError("learn_from='filtered' stores the applied torque as the agent's action; with an inner_loop "
                         "the agent's action is the loop's target: use learn_from='nominal'")
    envs = make_vec_env(
        lambda: make_rl_env(env_id, filtered=filtered, **env_options), n_envs=n_envs, seed=seed,
        vec_env_cls=SubprocVecEnv if vec_env == "subproc" else DummyVecEnv,
    )
    if normalize_reward:
        envs = VecNormalize(envs, norm_obs=False, norm_reward=True,
                               gamma=(ppo_kwargs or {}).get("gamma", 0.99))
    model = algorithm("MlpPolicy", envs, seed=seed, device=device, tensorboard_log=tensorboard_log, verbose=0,
                    **(ppo_kwargs or {}))
    # The box the agent's [-1, 1] spans: the plant's, narrowed when the setup narrows it.
    physical = narrowed_box(gym.make(env_id, **(env_options.get("env_kwargs") or {})).action_space,
                            env_options.get("action_fraction", 1.0))
    callback = SafetyStatsCallback(learn_from=learn_from, physical_box=(physical.low, physical.high))
    model.learn(total_timesteps=timesteps, callback=callback, progress_bar=progress_bar)
    return model, callback.curve

