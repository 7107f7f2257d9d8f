"""CartSpring-v0: registration, Gymnasium conformance, exact stepping, bad input."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import scipy.integrate
from gymnasium.utils.env_checker import check_env

import safe_envs
from safe_envs import CartSpringEnv


def make(**kwargs) -> CartSpringEnv:
    return gym.make("CartSpring-v0", **kwargs).unwrapped


def test_registered_ids_and_string_entry_point():
    assert isinstance(gym.make("CartSpring-v0").unwrapped, CartSpringEnv)
    assert isinstance(gym.make("safe_envs:CartSpring-v0").unwrapped, CartSpringEnv)


def test_check_env_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's advice on unbounded / unnormalised boxes
        check_env(make())


def test_defaults_are_the_papers():
    env = make()
    assert env.params.masses == (1.0, 1.0, 1.0) and env.params.stiffness == (1.0, 1.0)
    assert env.params.x3_max == 3.15 and env.params.x3_target == 3.0
    assert env.dt == 0.005 and env.n_steps == 6000
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, np.zeros(6))
    assert info["barrier"] == pytest.approx(3.15) and info["cost"] == 0.0


@pytest.mark.parametrize("masses, stiffness", [((1.0, 1.0, 1.0), 1.0), ((0.5, 2.0, 1.5), (3.0, 0.7))])
def test_zero_order_hold_step_is_exact(masses, stiffness):
    """One step of the matrix exponential against a tight-tolerance integration of eqs. (43)-(45)."""
    env = make(masses=masses, stiffness=stiffness, dt=0.05)
    rng = np.random.default_rng(1)
    x0 = rng.normal(size=6)
    env.reset(options={"state": x0})
    u = rng.uniform(-2, 2)
    m1, m2, m3 = masses
    k1, k2 = (stiffness, stiffness) if np.ndim(stiffness) == 0 else stiffness

    def rhs(_, s):
        x1, x2, x3, v1, v2, v3 = s
        return [v1, v2, v3, (u + k1 * (x2 - x1)) / m1, (k1 * (x1 - x2) + k2 * (x3 - x2)) / m2, k2 * (x2 - x3) / m3]

    reference = scipy.integrate.solve_ivp(rhs, (0, 0.05), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    obs, *_ = env.step(np.array([u]))
    np.testing.assert_allclose(obs, reference, atol=1e-10)
    np.testing.assert_array_equal(obs, env.state)


def test_reset_with_exact_state_and_bad_state():
    env = make()
    x0 = np.array([0.1, 0.2, 0.3, -0.1, 0.0, 0.5])
    obs, _ = env.reset(options={"state": x0})
    np.testing.assert_array_equal(obs, x0)
    with pytest.raises(ValueError, match=r'options\["state"\] must have shape \(6,\)'):
        env.reset(options={"state": np.zeros(5)})
    with pytest.raises(ValueError, match="must be finite"):
        env.reset(options={"state": [0, 0, np.nan, 0, 0, 0]})
    np.testing.assert_array_equal(env.state, x0)


@pytest.mark.parametrize("action", [np.zeros(2), np.zeros((1, 1)), [np.nan], np.array([np.inf]), "push"])
def test_bad_action_raises_and_leaves_state(action):
    env = make()
    env.reset(options={"state": np.arange(6.0)})
    env.step(np.array([0.5]))
    before, time = env.state.copy(), env.time
    with pytest.raises(ValueError, match="action must"):
        env.step(action)
    np.testing.assert_array_equal(env.state, before)
    assert env.time == time


def test_scalar_action_and_clipping():
    a, b = make(max_force=2.0), make(max_force=2.0)
    a.reset(), b.reset()
    np.testing.assert_array_equal(a.step(1.5)[0], b.step(np.array([1.5]))[0])
    c, d = make(max_force=2.0), make(max_force=2.0)
    c.reset(), d.reset()
    np.testing.assert_array_equal(c.step(np.array([10.0]))[0], d.step(np.array([2.0]))[0])


def test_cost_and_optional_termination():
    outside = np.array([0.0, 0.0, 3.2, 0.0, 0.0, 0.0])
    env = make()
    env.reset(options={"state": outside})
    _, _, terminated, _, info = env.step(np.zeros(1))
    assert info["barrier"] < 0 and info["cost"] == 1.0 and not terminated
    env = make(terminate_on_violation=True)
    env.reset(options={"state": outside})
    assert env.step(np.zeros(1))[2]


def test_truncates_at_horizon():
    env = gym.make("CartSpring-v0", dt=0.1, horizon=1.0)
    env.reset()
    flags = [env.step(np.zeros(1))[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]


def test_reward_is_tracking_error_and_effort():
    env = make(action_cost=0.5)
    env.reset(options={"state": np.array([0, 0, 1.0, 0, 0, 0])})
    _, reward, *_ = env.step(np.array([2.0]))
    assert reward == pytest.approx(-0.005 * ((1.0 - 3.0) ** 2 + 0.5 * 4.0))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"masses": (1.0, -1.0, 1.0)}, "masses must be positive"),
        ({"stiffness": (1.0,)}, "stiffness must have 2 entries"),
        ({"dt": 0.0}, "dt must be a positive"),
        ({"max_force": np.inf}, "max_force must be a positive finite"),
    ],
)
def test_bad_parameters_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CartSpringEnv(**kwargs)


def test_plant_is_revealed():
    plant = make(x3_max=2.5, x3_target=2.0).plant
    assert plant.n_states == 6 and plant.n_inputs == 1
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert plant.evaluate_barrier(x) == pytest.approx(1.5)
    assert [str(s) for s in plant.state_symbols] == ["x1", "x2", "x3", "v1", "v2", "v3"]
    assert safe_envs.ControlAffinePlant is type(plant)


def test_n_carts_builds_a_longer_chain_of_relative_degree_two_n():
    from wrappers.lie_derivatives import lie_derivatives

    env = make(n_carts=5)
    assert env.params.masses == (1.0,) * 5 and env.params.stiffness == (1.0,) * 4
    assert env.plant.n_states == 10 and env.observation_space.shape == (10,)
    assert lie_derivatives(env.plant, env.plant.barrier).relative_degree == 10


def test_n_carts_must_agree_with_masses():
    assert make(n_carts=2, masses=(1.0, 2.0)).params.n_carts == 2
    with pytest.raises(ValueError, match="n_carts is 4 but masses has 3 entries"):
        make(n_carts=4, masses=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="n_carts must be a positive integer"):
        make(n_carts=0)
