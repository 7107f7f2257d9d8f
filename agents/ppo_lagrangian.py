"""PPO-Lagrangian: SB3's PPO with a cost critic and a Lagrange multiplier on the episode cost.

The constrained problem is the CMDP ``max_pi J_r(pi)  s.t.  J_c(pi) <= d``, with ``J_c`` the expected episode cost
(here the number of control steps that end outside the safe set, ``info["cost"]`` summed over an episode) and ``d``
the cost limit. Its Lagrangian ``J_r - lambda (J_c - d)`` is maximised over the policy and minimised over
``lambda >= 0``:

- the policy step is PPO's clipped surrogate on the mixed advantage ``(A_r - lambda A_c) / (1 + lambda)``, where
  ``A_c`` is the GAE(lambda) advantage of the cost under a separate cost critic (the "fuller" PPO-Lagrangian of Ray,
  Achiam and Amodei 2019, rather than the simpler reward shaping ``r - lambda c``); dividing by ``1 + lambda`` keeps
  the advantage's scale bounded as ``lambda`` grows;
- the multiplier step is **projected gradient ascent** on the dual, once per rollout, before the policy update:
  ``lambda <- max(0, lambda + multiplier_lr * (J_c - d))``, with ``J_c`` the mean cost of the episodes that ended
  during the rollout (Stooke, Achiam and Abbeel 2020 call this the integral-only, "I", controller; no PID terms).

The environment stack is :func:`agents.ppo.make_rl_env`'s (ActionRepeat, RescaleAction, and SB3's VecNormalize of
the rewards in :func:`agents.ppo.train_ppo`), so the method differs from ``ppo`` only in the learner. The cost the
critic learns is normalised the way VecNormalize normalises the reward (divided by a running standard deviation of
the discounted cost return), so that ``A_r`` and ``A_c`` have comparable scales; the multiplier's update uses the
raw episode cost in control steps.

References
----------
A. Ray, J. Achiam and D. Amodei, "Benchmarking Safe Exploration in Deep Reinforcement Learning", 2019 (Safety Gym,
"PPO-Lagrangian").
A. Stooke, J. Achiam and P. Abbeel, "Responsive Safety in Reinforcement Learning by PID Lagrangian Methods",
ICML 2020.
E. Altman, *Constrained Markov Decision Processes*, 1999.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents.ppo import TrainingCurve, train_ppo

try:
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.running_mean_std import RunningMeanStd
except ImportError as error:  # pragma: no cover - only without the extra
    raise ImportError('agents.ppo_lagrangian needs stable-baselines3 and torch: pip install -e ".[rl]"') from error

__all__ = ["LagrangianCurve", "PPOLagrangian", "dual_ascent_step", "train_ppo_lagrangian"]


def dual_ascent_step(multiplier: float, episode_cost: float, cost_limit: float, lr: float) -> float:
    """One projected gradient step of the Lagrange multiplier on the dual of the CMDP.

    Parameters
    ----------
    multiplier : float
        The current lambda >= 0 [1 / (control steps per episode)].
    episode_cost : float
        The measured mean episode cost J_c [control steps outside the safe set per episode].
    cost_limit : float
        The limit d on J_c [control steps per episode], >= 0.
    lr : float
        The ascent step size, > 0.

    Returns
    -------
    float
        ``max(0, multiplier + lr * (episode_cost - cost_limit))``: lambda rises while the constraint is violated and
        falls towards 0 while it holds with room to spare.
    """
    if not np.isfinite(episode_cost):
        raise ValueError(f"episode_cost must be finite; got {episode_cost!r}")
    return max(0.0, float(multiplier) + float(lr) * (float(episode_cost) - float(cost_limit)))


@dataclass
class LagrangianCurve(TrainingCurve):
    """:class:`agents.ppo.TrainingCurve` plus the multiplier's trajectory, one entry per dual update."""

    multiplier_timesteps: list = field(default_factory=list)  # agent steps at the update
    multipliers: list = field(default_factory=list)  # lambda after the update
    episode_costs: list = field(default_factory=list)  # the mean episode cost J_c it was updated on [control steps]


class _CostRecorder(BaseCallback):
    """Hands each step's ``infos`` and ``dones`` to :meth:`PPOLagrangian._record_costs` (SB3 calls it per step)."""

    def _on_rollout_start(self) -> None:
        self.model._start_rollout()

    def _on_step(self) -> bool:
        self.model._record_costs(self.locals["infos"], self.locals["dones"])
        return True


class PPOLagrangian(PPO):
    """SB3's PPO with a cost critic, the mixed advantage and a dual-ascent multiplier (see the module docstring).

    Parameters
    ----------
    policy, env, **ppo_kwargs
        As for :class:`stable_baselines3.PPO`.
    cost_limit : float, default 0
        The limit d on the mean episode cost [control steps outside the safe set per episode].
    multiplier_lr : float, default 0.001
        Step size of the dual ascent [1 / (control steps per episode)] per rollout. An exploring policy on
        CartSpring-v0 spends of the order of 1000 of an episode's 4000 control steps beyond the limit, so one
        update raises lambda by about 1, to equal weights on the reward's and the cost's advantage. Chosen on seed
        100 (not one of the comparison's seeds) from 0.001 and 0.005 (docs/rl_comparison.md).
    initial_multiplier : float, default 0
        lambda before the first update, >= 0.
    cost_critic_arch : tuple of int, default (64, 64)
        Hidden layers of the cost critic (tanh), SB3's default for the reward critic.
    normalize_cost : bool, default True
        Divide the costs the critic learns from by a running standard deviation of the discounted cost return.

    Notes
    -----
    Logged through SB3's logger each update: ``lagrangian/multiplier``, ``lagrangian/episode_cost``,
    ``lagrangian/cost_value_loss``. The history is ``self.multiplier_history`` (agent steps, lambda, J_c).
    The cost critic and its optimiser are saved and loaded with the policy.
    """

    def __init__(self, policy, env, *, cost_limit: float = 0.0, multiplier_lr: float = 0.001,
                 initial_multiplier: float = 0.0, cost_critic_arch=(64, 64), normalize_cost: bool = True,
                 _init_setup_model: bool = True, **ppo_kwargs):
        for name, value in (("cost_limit", cost_limit), ("initial_multiplier", initial_multiplier)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0; got {value!r}")
        if not (np.isfinite(multiplier_lr) and multiplier_lr > 0):
            raise ValueError(f"multiplier_lr must be a finite number > 0; got {multiplier_lr!r}")
        self.cost_limit = float(cost_limit)
        self.multiplier_lr = float(multiplier_lr)
        self.multiplier = float(initial_multiplier)
        self.cost_critic_arch = tuple(int(n) for n in cost_critic_arch)
        self.normalize_cost = bool(normalize_cost)
        self.multiplier_history: list[tuple[int, float, float]] = []
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **ppo_kwargs)

    # -- set-up ---------------------------------------------------------------------------------------------------

    def _setup_model(self) -> None:
        super()._setup_model()
        n_inputs = int(np.prod(self.observation_space.shape))
        layers, width = [], n_inputs
        # The critic draws from its own random streams, so that PPO's (its initialisation, its action samples) are
        # those of plain PPO with the same seed: with lambda held at 0 the policy learns exactly as ppo's does.
        seed = 0 if self.seed is None else int(self.seed)
        with th.random.fork_rng(devices=[]):
            th.manual_seed(seed)
            for hidden in self.cost_critic_arch:
                layers += [th.nn.Linear(width, hidden), th.nn.Tanh()]
                width = hidden
            self.cost_critic = th.nn.Sequential(*layers, th.nn.Linear(width, 1)).to(self.device)
        self._critic_batches = th.Generator().manual_seed(seed)
        self.cost_optimizer = th.optim.Adam(self.cost_critic.parameters(), lr=self.lr_schedule(1.0))
        # A second SB3 buffer only for its GAE(lambda): costs as rewards, the cost critic's values as values.
        self.cost_buffer = RolloutBuffer(self.n_steps, self.observation_space, self.action_space, device=self.device,
                                         gamma=self.gamma, gae_lambda=self.gae_lambda, n_envs=self.n_envs)
        self._cost_return_rms = RunningMeanStd(shape=())
        self._discounted_cost = np.zeros(self.n_envs)
        self._running_episode_cost = np.zeros(self.n_envs)
        self._finished_episode_costs: list[float] = []
        self._rollout_costs: list[np.ndarray] = []

    def _init_callback(self, callback, progress_bar: bool = False):
        callbacks = [] if callback is None else list(callback) if isinstance(callback, list) else [callback]
        return super()._init_callback([_CostRecorder(), *callbacks], progress_bar)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "cost_critic", "cost_optimizer", "cost_buffer",
                "_critic_batches"]

    def _get_torch_save_params(self):
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "cost_critic", "cost_optimizer"], variables

    # -- collection -----------------------------------------------------------------------------------------------

    def _cost_values(self, observations: np.ndarray) -> np.ndarray:
        with th.no_grad():
            inputs = th.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
            return self.cost_critic(inputs.reshape(-1, self.cost_critic[0].in_features)).cpu().numpy().reshape(-1)

    def _start_rollout(self) -> None:
        self._rollout_costs = []

    def _record_costs(self, infos, dones) -> None:
        costs = np.array([float(info.get("cost", 0.0)) for info in infos])
        self._running_episode_cost += costs
        if self.normalize_cost:  # VecNormalize's reward scaling, on the cost
            self._discounted_cost = self._discounted_cost * self.gamma + costs
            self._cost_return_rms.update(self._discounted_cost)
            scaled = costs / np.sqrt(self._cost_return_rms.var + 1e-8)
        else:
            scaled = costs.copy()
        for i, done in enumerate(dones):
            if not done:
                continue
            self._finished_episode_costs.append(float(self._running_episode_cost[i]))
            self._running_episode_cost[i] = 0.0
            self._discounted_cost[i] = 0.0
            # A time limit is not the end of the cost stream: bootstrap it, as SB3 does for the reward (its #633).
            terminal = infos[i].get("terminal_observation")
            if terminal is not None and infos[i].get("TimeLimit.truncated", False):
                scaled[i] += self.gamma * self._cost_values(terminal[None])[0]
        self._rollout_costs.append(scaled)

    # -- update ---------------------------------------------------------------------------------------------------

    def _update_multiplier(self) -> None:
        if not self._finished_episode_costs:  # no episode ended in this rollout: keep lambda, wait for one
            return
        episode_cost = float(np.mean(self._finished_episode_costs))
        self._finished_episode_costs = []
        self.multiplier = dual_ascent_step(self.multiplier, episode_cost, self.cost_limit, self.multiplier_lr)
        self.multiplier_history.append((int(self.num_timesteps), self.multiplier, episode_cost))
        self.logger.record("lagrangian/episode_cost", episode_cost)

    def _cost_advantages(self) -> None:
        buffer, costs = self.cost_buffer, np.array(self._rollout_costs)
        buffer.reset()
        n = len(costs)
        buffer.rewards[:n] = costs
        buffer.episode_starts[:n] = self.rollout_buffer.episode_starts[:n]
        buffer.values[:n] = self._cost_values(self.rollout_buffer.observations[:n]).reshape(n, self.n_envs)
        buffer.observations[:n] = self.rollout_buffer.observations[:n]
        last_values = th.as_tensor(self._cost_values(self._last_obs))
        buffer.compute_returns_and_advantage(last_values=last_values, dones=self._last_episode_starts)

    def _train_cost_critic(self) -> float:
        observations = th.as_tensor(self.cost_buffer.observations.reshape(-1, self.cost_critic[0].in_features),
                                    dtype=th.float32, device=self.device)
        returns = th.as_tensor(self.cost_buffer.returns.reshape(-1), dtype=th.float32, device=self.device)
        losses = []
        for _ in range(self.n_epochs):
            order = th.randperm(len(returns), generator=self._critic_batches).to(self.device)
            for batch in order.split(self.batch_size):
                loss = th.nn.functional.mse_loss(self.cost_critic(observations[batch]).squeeze(-1), returns[batch])
                self.cost_optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.cost_critic.parameters(), self.max_grad_norm)
                self.cost_optimizer.step()
                losses.append(loss.item())
        return float(np.mean(losses))

    def train(self) -> None:
        """Dual step on this rollout's episodes, then PPO's update on the mixed advantage, then the cost critic."""
        self._update_multiplier()
        self._cost_advantages()
        # SB3's buffer has not yet flattened its arrays (it does in its first get()): mix them in place.
        self.rollout_buffer.advantages[...] = (
            (self.rollout_buffer.advantages - self.multiplier * self.cost_buffer.advantages) / (1.0 + self.multiplier)
        )
        super().train()
        self.logger.record("lagrangian/cost_value_loss", self._train_cost_critic())
        self.logger.record("lagrangian/multiplier", self.multiplier)


def train_ppo_lagrangian(env_id: str, *, cost_limit: float = 0.0, multiplier_lr: float = 0.001,
                         ppo_kwargs: dict | None = None, **train_options):
    """Train :class:`PPOLagrangian` on :func:`agents.ppo.make_rl_env` without the filter; returns (model, curve).

    Parameters
    ----------
    env_id : str
    cost_limit : float
        The limit on the mean episode cost [control steps outside the safe set per episode].
    multiplier_lr : float
        The multiplier's ascent step [1 / (control steps per episode)].
    ppo_kwargs : dict, optional
        Further :class:`PPOLagrangian` / PPO arguments.
    **train_options
        :func:`agents.ppo.train_ppo`'s (``timesteps``, ``seed``, ``n_envs``, the environment options, ...).

    Returns
    -------
    model : PPOLagrangian
    curve : LagrangianCurve
    """
    if train_options.pop("filtered", False):
        raise ValueError("filtered must be False: PPO-Lagrangian learns the constraint without the filter")
    kwargs = {**(ppo_kwargs or {}), "cost_limit": cost_limit, "multiplier_lr": multiplier_lr}
    model, curve = train_ppo(env_id, filtered=False, algorithm=PPOLagrangian, ppo_kwargs=kwargs, **train_options)
    steps, multipliers, costs = zip(*model.multiplier_history) if model.multiplier_history else ((), (), ())
    curve = LagrangianCurve(**vars(curve), multiplier_timesteps=list(steps), multipliers=list(multipliers),
                            episode_costs=list(costs))
    return model, curve
