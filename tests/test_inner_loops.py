"""The arm's PPO setup: MotorPositionLoop's PD gains by pole placement, the same torques in training and in
evaluation, why the agent commands motor targets rather than torques, and the comparison's "reached" figure."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents.comparison import SETUPS
from agents.inner_loops import MotorPositionLoop

ARM = SETUPS["ElasticTwoLink-v0"]


def test_placed_gains_put_both_motor_poles_at_minus_the_bandwidth():
    loop = MotorPositionLoop.placed(motor_inertia=0.1, bandwidth=50.0, max_offset=1.0, angle_indices=(2, 3),
                                    velocity_indices=(6, 7))
    assert loop.kp == pytest.approx(0.1 * 50.0**2) and loop.kd == pytest.approx(2 * 0.1 * 50.0)  # by hand
    # J theta'' = -kp theta - kd theta': the closed loop's poles, computed apart from control.acker
    poles = np.linalg.eigvals(np.array([[0.0, 1.0], [-loop.kp / 0.1, -loop.kd / 0.1]]))
    np.testing.assert_allclose(poles, [-50.0, -50.0], atol=1e-5)
    assert ARM.inner_loop == loop  # the comparison's arm setup uses exactly these gains


def test_torque_is_the_clipped_pd_law_towards_the_target_set_at_the_decision():
    loop = ARM.inner_loop
    state = np.array([0.1, 0.2, 0.3, -0.4, 1.0, 2.0, 3.0, -4.0])
    reference = loop.reference(state, [0.5, 7.0])  # the second offset beyond max_offset: clipped to 1
    np.testing.assert_allclose(reference, [0.8, 0.6])
    tau = loop.torque(state, reference, np.full(2, -150.0), np.full(2, 150.0))
    np.testing.assert_allclose(tau, [250.0 * 0.5 - 10.0 * 3.0, min(150.0, 250.0 * 1.0 + 10.0 * 4.0)])


@pytest.mark.parametrize("field, value", [("kp", 0.0), ("kd", np.nan), ("max_offset", -1.0)])
def test_bad_gains_are_rejected_by_name(field, value):
    arguments = {**dict(kp=1.0, kd=1.0, max_offset=1.0, angle_indices=(0,), velocity_indices=(1,)), field: value}
    with pytest.raises(ValueError, match=field):
        MotorPositionLoop(**arguments)
    with pytest.raises(ValueError, match="one motor each"):
        MotorPositionLoop(1.0, 1.0, 1.0, (0, 1), (2,))


def test_training_and_evaluation_send_the_same_torques():
    """make_rl_env's ActionRepeat and the evaluation's HeldPolicy, fed the same agent actions, step the plant
    through the same states (the loop's target set once per agent period from the state at the decision)."""
    pytest.importorskip("stable_baselines3")
    from agents.ppo import make_rl_env
    from agents.rollout import rollout

    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(12, 2))
    training = make_rl_env(ARM.env_id, filtered=False, **ARM.rl_options())
    assert training.action_space.shape == (2,) and training.observation_space.shape == (14,)
    obs, _ = training.reset(seed=0)
    states, seen = [], []
    for action in actions:
        seen.append(obs)
        obs, _, _, _, info = training.step(action)
        states.append(training.unwrapped.state.copy())
        assert info["control_steps"] == ARM.action_repeat

    evaluation = ARM.make(None)
    calls = iter(actions)
    observed = []
    policy = ARM.held_policy(lambda o: observed.append(o) or next(calls), evaluation)
    trajectory = rollout(evaluation, policy, max_steps=len(actions) * ARM.action_repeat)
    np.testing.assert_array_equal(trajectory.states[ARM.action_repeat::ARM.action_repeat], np.array(states))
    np.testing.assert_allclose(np.array(observed), np.array(seen), rtol=1e-6)  # float32 in training
    assert np.all(np.abs(trajectory.actions) <= 150.0)  # the loop's torques: the agent's quarter of the box


def test_random_targets_keep_the_motors_slow_where_random_torques_spin_them_up():
    """The reason for the loop: the same random agent through the PD loop and as torques (2 s)."""
    pytest.importorskip("stable_baselines3")
    from agents.ppo import make_rl_env

    def peak_motor_speed(options):
        env = make_rl_env(ARM.env_id, filtered=False, **options)
        env.reset(seed=1)
        rng, peak = np.random.default_rng(1), 0.0
        for _ in range(100):
            env.step(np.clip(rng.normal(0.0, np.exp(-1.0), 2), -1.0, 1.0))  # PPO's initial exploration
            peak = max(peak, float(np.max(np.abs(env.unwrapped.state[6:]))))
        return peak

    through_the_loop = peak_motor_speed(ARM.rl_options())
    assert through_the_loop < 25.0  # [rad/s]; 17 measured
    assert peak_motor_speed({**ARM.rl_options(), "inner_loop": None}) > 3.0 * through_the_loop  # 171: torques add up


def test_learning_from_the_filtered_torque_is_refused_with_an_inner_loop():
    pytest.importorskip("stable_baselines3")
    from agents.ppo import train_ppo

    with pytest.raises(ValueError, match="learn_from='filtered'"):
        train_ppo(ARM.env_id, filtered=True, timesteps=1, seed=0, learn_from="filtered", **ARM.rl_options())


def test_reached_is_the_largest_tracking_error_over_the_last_second():
    """agents.comparison.evaluate's goal figures on a hand-made episode: theta1 closing on theta_d."""
    from agents.comparison import evaluate, tracking_error_final
    from agents.rollout import Trajectory

    times = np.linspace(0.0, 3.0, 301)  # 10 ms apart
    errors = 0.3 * np.exp(-times)  # theta1 - pi; theta2 = 0.02 throughout
    states = np.zeros((times.size, 8))
    states[:, 0], states[:, 1] = np.pi + errors, 0.02
    steps = times.size - 1
    trajectory = Trajectory(times, states, np.zeros((steps, 2)), np.zeros((steps, 2)), np.zeros(steps),
                            np.zeros(steps), np.ones(steps), np.zeros(steps, bool), np.ones(steps, bool))
    plant = gym.make("ElasticTwoLink-v0").unwrapped.plant
    by_hand = 0.3 * np.exp(-2.0)  # the largest |y| from t = 2 s on
    assert tracking_error_final(trajectory, plant) == pytest.approx(by_hand, rel=1e-12)
    assert evaluate(trajectory, plant, tolerance=0.05)["reached"] is True  # 0.041 <= 0.05
    assert evaluate(trajectory, plant, tolerance=0.04)["reached"] is False
    assert "reached" not in evaluate(trajectory)  # without a plant and a tolerance: no goal figures
