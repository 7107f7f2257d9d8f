"""The plants' physical parameters (``plant.parameters``) and the true parameters set at reset
(``reset(options={"parameters": ...})``), against environments made with the same keywords."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.elastic_two_link_model import ARM_PARAMETER_NAMES


def test_each_plant_names_its_physical_parameters_with_their_values():
    cart = gym.make("CartSpring-v0", masses=(1.0, 2.0, 3.0), stiffness=(4.0, 5.0)).unwrapped
    assert cart.plant.parameters == {"mass_1": 1.0, "mass_2": 2.0, "mass_3": 3.0, "stiffness_1": 4.0,
                                     "stiffness_2": 5.0}
    assert set(gym.make("CartSpring-v0", n_carts=4).unwrapped.plant.parameters) == {
        "mass_1", "mass_2", "mass_3", "mass_4", "stiffness_1", "stiffness_2", "stiffness_3"}
    arm = gym.make("ElasticTwoLink-v0", link_length_2=0.8, link_mass_2=2.0, stiffness=90.0).unwrapped
    parameters = arm.plant.parameters
    assert tuple(parameters) == ARM_PARAMETER_NAMES
    # The uniform rod's centre of mass and inertia, resolved: half the length, m l^2 / 12.
    assert parameters["link_com_2"] == 0.4 and parameters["link_inertia_2"] == pytest.approx(2.0 * 0.64 / 12)
    assert parameters["stiffness"] == 90.0 and parameters["gravity"] == 9.81
    # Every name is a keyword of the environment: made with them all, it is the same plant.
    again = gym.make("ElasticTwoLink-v0", **parameters).unwrapped
    assert again.plant.parameters == parameters and again.plant.drift == arm.plant.drift


@pytest.mark.parametrize("env_id, changes, keywords, action", [
    ("CartSpring-v0", {"mass_2": 1.2, "stiffness_1": 0.8}, {"masses": (1.0, 1.2, 1.0), "stiffness": (0.8, 1.0)},
     [3.0]),
    ("ElasticTwoLink-v0", {"link_mass_2": 1.05, "stiffness": 95.0, "link_com_1": 0.45},
     {"link_mass_2": 1.05, "stiffness": 95.0, "link_com_1": 0.45}, [100.0, -50.0]),
])
def test_parameters_at_reset_give_the_environment_made_with_them(env_id, changes, keywords, action):
    env = gym.make(env_id).unwrapped
    env.reset(options={"parameters": changes})
    reference = gym.make(env_id, **keywords).unwrapped
    reference.reset()
    assert env.plant.parameters == reference.plant.parameters
    for _ in range(200):
        np.testing.assert_array_equal(env.step(action)[0], reference.step(action)[0])  # bit for bit
    assert env.backup.plant is env.plant  # the backup it reveals is the truth's, built again
    env.reset()  # the parameters stay until changed
    assert env.plant.parameters == reference.plant.parameters


@pytest.mark.parametrize("env_id, parameters, match", [
    ("CartSpring-v0", {"mass_9": 1.0}, r"unknown names \['mass_9'\]; CartSpringEnv has \['mass_1'"),
    ("CartSpring-v0", {"mass_1": -1.0}, r'options\["parameters"\]\["mass_1"\] must be positive'),
    ("CartSpring-v0", {"stiffness_2": float("nan")}, r'\["stiffness_2"\] must be a finite number'),
    ("CartSpring-v0", [1.0, 2.0], "must be a mapping from parameter names"),
    ("CartSpring-v0", {"mass_1": True}, r'\["mass_1"\] must be a finite number'),
    ("ElasticTwoLink-v0", {"link_mass_1": "heavy"}, r'\["link_mass_1"\] must be a finite number'),
    ("ElasticTwoLink-v0", {"link_mass_2": 0.0}, "link_mass_2 must be positive"),
    ("ElasticTwoLink-v0", {"link_com_2": 0.0, "link_inertia_2": 0.0}, "singular"),
    ("ElasticTwoLink-v0", {"stiffness": 1e7}, "beyond RK4's stability bound"),
])
def test_bad_parameters_are_refused_and_change_nothing(env_id, parameters, match):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    env.step(env.action_space.high * 0.5)
    state, plant, params = env.state.copy(), env.plant, env.params
    with pytest.raises(ValueError, match=match):
        env.reset(options={"parameters": parameters})
    assert env.plant is plant and env.params is params
    np.testing.assert_array_equal(env.state, state)


def test_random_parameters_draw_within_the_box_reseed_and_keep_given_ones():
    from safe_envs import RandomParameters

    env = RandomParameters(gym.make("CartSpring-v0"), 0.1, seed=3)
    nominal = dict(env.nominal)
    draws = []
    for _ in range(3):
        env.reset()
        draws.append(dict(env.parameters))
        assert env.unwrapped.plant.parameters == pytest.approx(env.parameters)
        assert all(0.9 * nominal[k] <= v <= 1.1 * nominal[k] for k, v in env.parameters.items())
    assert len({tuple(d.values()) for d in draws}) == 3  # a new truth each episode
    env.reset(seed=7)
    first = dict(env.parameters)
    env.reset(seed=7)
    assert env.parameters == first  # reproducible from the reset's seed
    env.reset(options={"parameters": {"mass_2": 1.5}})
    assert env.parameters == {"mass_2": 1.5} and env.unwrapped.plant.parameters["mass_2"] == 1.5
    for bad in (-0.1, 1.0, float("nan"), "0.1"):
        with pytest.raises(ValueError, match="spread must be a fraction in"):
            RandomParameters(gym.make("CartSpring-v0"), bad)
    with pytest.raises(ValueError, match="declares its physical parameters"):
        RandomParameters(gym.make("Pendulum-v1"), 0.1)
