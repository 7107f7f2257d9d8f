"""AngleFeatures: sin/cos of the arm's angles for PPO, the filter unaffected, the comparison's arm setup."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents.comparison import SETUPS
from agents.observations import AngleFeatures, angle_features


def test_angle_features_are_periodic_and_keep_the_velocities():
    env = AngleFeatures(gym.make("ElasticTwoLink-v0"), (0, 1, 2, 3))
    obs, _ = env.reset(seed=0)
    state = env.unwrapped.state
    assert obs.shape == (12,) and env.observation_space.shape == (12,)
    np.testing.assert_allclose(obs[:4], np.sin(state[:4]))
    np.testing.assert_allclose(obs[4:8], np.cos(state[:4]))
    np.testing.assert_array_equal(obs[8:], state[4:])  # velocities as they are
    turned = state.copy()
    turned[:4] += 2.0 * np.pi * np.array([1, -3, 2, 5])
    np.testing.assert_allclose(angle_features(turned, (0, 1, 2, 3)), obs, atol=1e-12)  # one turn, one observation
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(env.observation_space.low[:8], -1.0)


def test_angle_features_check_their_indices():
    with pytest.raises(ValueError, match=r"angle_indices must be distinct indices in \[0, 8\)"):
        AngleFeatures(gym.make("ElasticTwoLink-v0"), (0, 8))
    with pytest.raises(ValueError, match="angle_indices must be distinct"):
        AngleFeatures(gym.make("ElasticTwoLink-v0"), (1, 1))


@pytest.mark.slow
def test_the_arm_setup_gives_ppo_angle_features_and_leaves_the_filter_on_the_state():
    pytest.importorskip("stable_baselines3")
    from agents.ppo import make_rl_env

    setup = SETUPS["ElasticTwoLink-v0"]
    assert setup.angle_indices == (0, 1, 2, 3) and SETUPS["CartSpring-v0"].angle_indices == ()
    filtered = make_rl_env("ElasticTwoLink-v0", filtered=True, **setup.rl_options())
    bare = make_rl_env("ElasticTwoLink-v0", filtered=True,
                       **{**setup.rl_options(), "angle_indices": (), "observe_output": False})
    obs, _ = filtered.reset(seed=0)
    bare.reset(seed=0)
    assert obs.shape == (14,)  # 4 sines, 4 cosines, 4 velocities, y = theta - theta_d
    for _ in range(5):  # the same actions, filtered the same: the wrapper changes what the agent sees only
        action = np.full(2, 0.9)
        obs, _, _, _, info = filtered.step(action)
        _, _, _, _, bare_info = bare.step(action)
        np.testing.assert_array_equal(filtered.unwrapped.state, bare.unwrapped.state)
        np.testing.assert_array_equal(info["safety_filter"]["u_safe"], bare_info["safety_filter"]["u_safe"])
    state = filtered.unwrapped.state  # as evaluation sees it
    np.testing.assert_allclose(obs, setup.policy_observation(state, filtered.unwrapped.plant), rtol=1e-6)


def test_output_features_tell_the_start_from_the_goal_one_turn_on():
    from agents.observations import OutputFeatures

    env = AngleFeatures(OutputFeatures(gym.make("ElasticTwoLink-v0")), (0, 1, 2, 3))
    start, _ = env.reset(seed=0)
    goal, _ = env.reset(options={"state": np.array([np.pi, 0, np.pi, 0, 0, 0, 0, 0])})
    assert start.shape == goal.shape == (14,) and env.observation_space.contains(start)
    np.testing.assert_allclose(start[:12], goal[:12], atol=1e-12)  # the angle features alone cannot tell them apart
    np.testing.assert_allclose(start[12:], [-2.0 * np.pi, 0.0])  # y = theta - theta_d, by hand
    np.testing.assert_allclose(goal[12:], [0.0, 0.0], atol=1e-12)
    state = np.random.default_rng(3).normal(size=8)
    np.testing.assert_allclose(env.unwrapped.plant.evaluate_output(state), state[:2] - [np.pi, 0.0])
    with pytest.raises(ValueError, match="the plant's state as observation"):
        OutputFeatures(AngleFeatures(gym.make("ElasticTwoLink-v0"), (0,)))
