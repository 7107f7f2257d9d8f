"""PPO-Lagrangian: the dual update, the multiplier's direction on a real rollout, the cost advantage, the grid's job."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import safe_envs  # noqa: E402,F401
from agents.ppo_lagrangian import PPOLagrangian, dual_ascent_step, train_ppo_lagrangian  # noqa: E402

# Tiny runs: 1 s episodes (10 agent steps of 20 control periods), two rollouts of 64 agent steps.
TINY = dict(timesteps=128, seed=0, action_repeat=20, env_kwargs={"horizon": 1.0},
            ppo_kwargs={"n_steps": 64, "batch_size": 64, "n_epochs": 1})


def test_dual_step_rises_above_the_limit_falls_below_and_stays_non_negative():
    assert dual_ascent_step(0.0, episode_cost=30.0, cost_limit=10.0, lr=0.01) == pytest.approx(0.2)
    assert dual_ascent_step(1.0, episode_cost=0.0, cost_limit=10.0, lr=0.01) == pytest.approx(0.9)
    assert dual_ascent_step(0.05, episode_cost=0.0, cost_limit=10.0, lr=0.01) == 0.0  # projected onto lambda >= 0
    assert dual_ascent_step(0.5, episode_cost=10.0, cost_limit=10.0, lr=0.01) == 0.5  # on the limit: no change
    with pytest.raises(ValueError, match="episode_cost must be finite"):
        dual_ascent_step(0.0, float("nan"), 0.0, 0.01)


def test_dual_ascent_on_synthetic_costs_settles_where_the_constraint_binds():
    """A cost that falls as lambda grows, J_c(lambda) = 100 / (1 + lambda): the iteration finds J_c = d."""
    multiplier, limit = 0.0, 20.0
    for _ in range(2000):
        multiplier = dual_ascent_step(multiplier, 100.0 / (1.0 + multiplier), limit, lr=0.01)
    assert multiplier == pytest.approx(100.0 / limit - 1.0, rel=1e-3)  # J_c(4) = 20 = d


def test_multiplier_rises_when_episodes_cost_more_than_the_limit():
    """From rest in the unsafe set (x3 = 3.2 m > 3.15 m), every control step costs: lambda must grow."""
    model, curve = train_ppo_lagrangian("CartSpring-v0", cost_limit=0.0, multiplier_lr=0.01,
                                        **{**TINY, "env_kwargs": {"horizon": 1.0, "x3_max": -1.0}})
    assert len(curve.multipliers) == 2 and curve.episode_costs[0] == pytest.approx(20.0 * 10)  # all 200 steps
    assert curve.multipliers[0] == pytest.approx(0.01 * 200.0) and curve.multipliers[1] > curve.multipliers[0]
    assert model.multiplier == curve.multipliers[-1] and curve.violations == 2 * 64 * 20


def test_multiplier_stays_at_zero_under_a_limit_no_episode_reaches():
    model, curve = train_ppo_lagrangian("CartSpring-v0", cost_limit=1e9, multiplier_lr=0.01,
                                        **{**TINY, "env_kwargs": {"horizon": 1.0, "x3_max": -1.0}})
    assert curve.episode_costs[0] == pytest.approx(200.0)  # the same costly episodes as above
    assert curve.multipliers == [0.0, 0.0]


def test_multiplier_falls_once_the_cost_is_below_the_limit():
    """Start at lambda = 3 on the safe default chain (the cart starts at rest, 1 s episodes cannot reach 3.15 m)."""
    model, curve = train_ppo_lagrangian("CartSpring-v0", cost_limit=5.0, multiplier_lr=0.1,
                                        **{**TINY, "ppo_kwargs": {**TINY["ppo_kwargs"], "initial_multiplier": 3.0}})
    assert curve.episode_costs == [0.0, 0.0] and curve.multipliers == pytest.approx([2.5, 2.0])


def test_mixed_advantage_is_the_rewards_minus_lambda_times_the_costs():
    """The advantage PPO trains on is (A_r - lambda A_c) / (1 + lambda), A_c the GAE of the recorded costs."""
    from stable_baselines3.common.env_util import make_vec_env

    from agents.ppo import make_rl_env

    class Spy(PPOLagrangian):
        def train(self):
            self.reward_advantages = self.rollout_buffer.advantages.copy()  # SB3's GAE of the rewards
            super().train()

    env = make_vec_env(lambda: make_rl_env("CartSpring-v0", filtered=False, action_repeat=20,
                                           env_kwargs={"horizon": 1.0, "x3_max": -1.0}), n_envs=1, seed=0)
    model = Spy("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, initial_multiplier=0.5,
                multiplier_lr=1e-3, normalize_cost=False)
    model.learn(total_timesteps=32)
    multiplier = model.multiplier  # updated before the mixing, on 3 episodes of 200 costly control steps
    assert multiplier == pytest.approx(0.5 + 1e-3 * 200.0)
    # Unnormalised, every agent step costs its 20 control steps; the time-limit steps add the critic's bootstrap.
    buffer = model.cost_buffer
    dones = np.append(buffer.episode_starts[1:, 0], model._last_episode_starts[0]).astype(bool)
    assert dones.sum() == 3
    np.testing.assert_array_equal(buffer.rewards[~dones, 0], 20.0)
    assert not np.allclose(buffer.rewards[dones, 0], 20.0)
    expected = (model.reward_advantages - multiplier * buffer.advantages) / (1.0 + multiplier)
    np.testing.assert_allclose(model.rollout_buffer.advantages.reshape(-1), expected.reshape(-1), rtol=1e-6)


def test_arguments_are_checked_by_name():
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("CartSpring-v0", n_envs=1)
    with pytest.raises(ValueError, match="cost_limit must be a finite number >= 0"):
        PPOLagrangian("MlpPolicy", env, cost_limit=-1.0)
    with pytest.raises(ValueError, match="multiplier_lr must be a finite number > 0"):
        PPOLagrangian("MlpPolicy", env, multiplier_lr=0.0)
    with pytest.raises(ValueError, match="filtered must be False"):
        train_ppo_lagrangian("CartSpring-v0", filtered=True, timesteps=1, seed=0)


@pytest.mark.slow
def test_the_grid_runs_ppo_lag_as_train_py_does():
    """train.py's code path (plan_jobs -> run_job) at a tiny budget: metrics, the multiplier, no filter."""
    from agents.grid import PPOSettings, plan_jobs, run_job

    settings = PPOSettings(timesteps=64, cost_limit=0.0, multiplier_lr=0.01)
    jobs = plan_jobs("CartSpring-v0", ["ppo_lag"], [0], horizon=1.0, ppo=settings)
    assert [(job.kind, job.seed, job.serves) for job in jobs] == [("ppo_lag", 0, ("ppo_lag",))]
    result = run_job(jobs[0])
    metrics = result.metrics["ppo_lag"]
    assert metrics["intervention_rate"] == 0.0 and metrics["intervention_rate_train"] == 0.0  # no filter
    assert metrics["multiplier_final"] == result.curve.multipliers[-1] >= 0.0
    assert metrics["violations_train"] == result.curve.violations


def test_the_multiplier_and_episode_cost_go_to_sb3s_logger(tmp_path):
    """What TensorBoard shows (--tensorboard): the same records, here through SB3's CSV output."""
    import csv

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    from agents.ppo import make_rl_env

    env = make_vec_env(lambda: make_rl_env("CartSpring-v0", filtered=False, action_repeat=20,
                                           env_kwargs={"horizon": 1.0, "x3_max": -1.0}), n_envs=1, seed=0)
    model = PPOLagrangian("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, multiplier_lr=0.01)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(total_timesteps=96, log_interval=1)
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    logged = [float(row["lagrangian/multiplier"]) for row in rows if row.get("lagrangian/multiplier")]
    # SB3 writes a rollout's records at the next dump, so the last update is still in memory.
    assert logged == pytest.approx([h[1] for h in model.multiplier_history][: len(logged)]) and len(logged) >= 2
    assert all(float(row["lagrangian/episode_cost"]) == pytest.approx(200.0) for row in rows
               if row.get("lagrangian/episode_cost"))


def test_save_and_load_keep_the_multiplier_and_the_cost_critic(tmp_path):
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    from agents.ppo import make_rl_env

    env = make_vec_env(lambda: make_rl_env("CartSpring-v0", filtered=False, action_repeat=20,
                                           env_kwargs={"horizon": 1.0, "x3_max": -1.0}), n_envs=1, seed=0)
    model = PPOLagrangian("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, multiplier_lr=0.01)
    model.learn(total_timesteps=64)
    model.save(tmp_path / "lag")
    loaded = PPOLagrangian.load(tmp_path / "lag", env=env)
    assert loaded.multiplier == model.multiplier > 0 and loaded.cost_limit == 0.0
    states = torch.randn(5, 6)
    torch.testing.assert_close(loaded.cost_critic(states), model.cost_critic(states))


def test_with_the_multiplier_held_at_zero_the_policy_learns_exactly_as_ppo():
    """Under a limit no episode reaches lambda stays 0, the mixed advantage is A_r: the same policy as ppo's."""
    from agents.ppo import train_ppo

    options = {**TINY, "env_kwargs": {"horizon": 1.0, "x3_max": -1.0}}  # every step costs; ignored
    ppo, ppo_curve = train_ppo("CartSpring-v0", filtered=False, **options)
    lag, lag_curve = train_ppo_lagrangian("CartSpring-v0", cost_limit=1e9, **options)
    assert lag_curve.multipliers == [0.0, 0.0] and lag_curve.violations == ppo_curve.violations > 0
    for name, value in ppo.policy.state_dict().items():
        assert np.array_equal(value.numpy(), lag.policy.state_dict()[name].numpy()), name
    assert lag_curve.returns == ppo_curve.returns
