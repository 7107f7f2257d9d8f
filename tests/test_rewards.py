"""TrackingErrorPenalty: PPO's training-only penalty on |y|_1, checked against the output computed by hand."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents.rewards import TrackingErrorPenalty


def _by_hand(state, theta_target=(np.pi, 0.0)):
    return np.abs(np.asarray(state[:2]) - np.asarray(theta_target)).sum()  # y = theta - theta_d on the arm


@pytest.mark.parametrize("repeat", [1, 40])
def test_the_penalty_is_the_weighted_l1_error_over_the_held_steps(repeat):
    pytest.importorskip("stable_baselines3")
    from agents.ppo import ActionRepeat

    inner = ActionRepeat(gym.make("ElasticTwoLink-v0", horizon=1.0), repeat)
    env = TrackingErrorPenalty(inner, 2.5)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(4):
        _, reward, _, _, info = env.step(rng.uniform(-50.0, 50.0, 2))
        expected = info["task_reward"] - 2.5 * repeat * 0.0005 * _by_hand(env.unwrapped.state)
        assert reward == pytest.approx(expected, rel=1e-12)
        assert info["task_reward"] < 0.0 and reward < info["task_reward"]  # the arm starts one turn from theta_d


def test_the_penalty_vanishes_at_the_goal_and_the_minimiser_is_the_tasks():
    env = TrackingErrorPenalty(gym.make("ElasticTwoLink-v0"), 1.0)
    goal = np.array([np.pi, 0.0, np.pi, 0.0, 0.0, 0.0, 0.0, 0.0])
    env.reset(options={"state": goal})
    _, reward, _, _, info = env.step(np.zeros(2))
    assert reward - info["task_reward"] == pytest.approx(-0.0005 * _by_hand(env.unwrapped.state), abs=1e-15)
    assert abs(reward - info["task_reward"]) < 1e-9  # a step from rest at theta_d: gravity barely moves it


def test_bad_weights_and_environments_without_an_output_are_refused():
    for weight in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="weight must be a finite number > 0"):
            TrackingErrorPenalty(gym.make("ElasticTwoLink-v0"), weight)
    with pytest.raises(ValueError, match="needs env.unwrapped.plant with a tracking output"):
        TrackingErrorPenalty(gym.make("Pendulum-v1"), 1.0)


def test_the_training_curve_records_the_task_reward_not_the_penalised_one():
    """PPO learns from the penalised reward (Monitor sees it); the curve keeps the environment's own."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from agents.ppo import SafetyStatsCallback, make_rl_env

    class Recording(SafetyStatsCallback):
        def _on_step(self):
            self.monitored += [info["episode"]["r"] for info in self.locals["infos"] if "episode" in info]
            self.task += [info["task_reward"] for info in self.locals["infos"]]
            self.learnt += list(self.locals["rewards"])  # no VecNormalize here: the penalised rewards as they are
            return super()._on_step()

    env = make_vec_env(lambda: make_rl_env("ElasticTwoLink-v0", filtered=False, action_repeat=40,
                                           env_kwargs={"horizon": 0.1}, tracking_penalty=1.0), n_envs=1, seed=0)
    model = PPO("MlpPolicy", env, n_steps=20, batch_size=20, n_epochs=1, seed=0)
    callback = Recording()
    callback.monitored, callback.task, callback.learnt = [], [], []
    model.learn(total_timesteps=20, callback=callback)
    assert len(callback.curve.returns) == 4  # 20 agent steps of 20 ms, 0.1 s episodes
    np.testing.assert_allclose(callback.curve.returns, np.reshape(callback.task, (4, 5)).sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(callback.monitored, np.reshape(callback.learnt, (4, 5)).sum(axis=1), rtol=1e-5)
    # Monitor's returns carry the penalty: about 2 pi rad of error for 0.1 s below the task's
    assert np.all(np.subtract(callback.curve.returns, callback.monitored) > 0.5)


def test_train_py_sets_the_penalty_of_every_ppo_job_and_refuses_a_negative_one(capsys):
    from agents.grid import PPOSettings, plan_jobs
    from train import parse_args

    args = parse_args(["--env", "ElasticTwoLink-v0", "--tracking-penalty", "2"])
    jobs = plan_jobs("ElasticTwoLink-v0", ["ppo", "ppo+ecbf", "ppo_lag"], [0],
                     ppo=PPOSettings(tracking_penalty=args.tracking_penalty))
    assert [job.setup().tracking_penalty for job in jobs] == [2.0, 2.0, 2.0]
    assert plan_jobs("CartSpring-v0", ["ppo"], [0])[0].setup().tracking_penalty == 0.0  # the setup's own
    for bad in ("-1", "nan"):
        with pytest.raises(SystemExit):
            parse_args(["--tracking-penalty", bad])
        assert "--tracking-penalty must be a finite number >= 0" in capsys.readouterr().err
