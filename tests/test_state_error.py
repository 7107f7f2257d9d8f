"""A declared reading error (``state_error``): the robust certificate's one-step set against exact steps from every
reading it allows, its plans against simulations with the backup reading with error, and its closed loop under a
biased sensor beside the nominal certificate's on the same sensor (which breaches)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from test_robust_certificate import EDGE_START, chain_off, exact_step, truths

import safe_envs  # noqa: F401
from safe_envs.backup import soft_saturation
from wrappers import CertificateOptions, ECBFSafetyWrapper
from wrappers.robust_certificate import RobustBackupCertificate, _robust_kernel

#: A reading error of 1 mm on the positions and 1 cm/s on the speeds.
EPS = np.array([1e-3] * 3 + [1e-2] * 3)
NEAR_LIMIT = [2.9, 2.9, 2.9, 0.0, 0.0, 0.0]


def certificate(model_error=0.0, state_error=None):
    env = gym.make("CartSpring-v0").unwrapped
    return env, RobustBackupCertificate(env.plant, env.sampled_model, env.backup, [env.plant.barrier],
                                        env.action_space.low, env.action_space.high, model_error=model_error,
                                        state_error=state_error)


def test_a_wrong_length_or_another_plant_is_refused_and_nothing_changes():
    env = gym.make("CartSpring-v0")
    obs, _ = env.reset(options={"state": [0.1, 0.2, 0.3, 0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"state_error must have one bound per state entry \(6\); got 5"):
        ECBFSafetyWrapper(env, state_error=[0.1] * 5)
    with pytest.raises(ValueError, match="blend_steps must be 0 with state_error"):
        ECBFSafetyWrapper(env, state_error=0.01, backup_blend_steps=2)
    np.testing.assert_array_equal(env.unwrapped.state, obs)
    with pytest.raises(ValueError, match="state_error is certified for environments that step a linear plant"):
        ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), state_error=0.01)
    options = CertificateOptions(state_error=[0.1] * 6)
    assert options.state_error == (0.1,) * 6 and hash(options)


def test_the_monitors_set_holds_every_next_state_of_every_plant_from_every_reading_it_allows():
    """From a reading x^, every true state x^ + d (|d| <= eps: the box's vertices and random points) of every plant
    of the box (its vertices and random plants, each stepped by its own matrix exponential) lands in the one-step
    set. Negative control: the set computed without the reading error misses some of them."""
    fraction = 0.05
    env, cert = certificate(fraction, EPS)
    _, exact_reading = certificate(fraction, None)
    rng = np.random.default_rng(4)
    plants = truths(fraction, n_random=4, seed=1)
    steps = [exact_step(env.plant, truth, env.dt)[:6] for truth in plants]
    kernel = _robust_kernel()
    missed_without = 0
    for _ in range(20):
        reading = np.concatenate([rng.uniform(-1, 3, 3), rng.uniform(-1, 1, 3)])
        u = rng.uniform(-5, 5, 1)
        sets = []
        for c in (cert, exact_reading):
            b = c.bounds
            sets.append(kernel.one_step_box(reading, u, b.ad, b.bd, b.sens_a, b.sens_b, b.rem_a, b.rem_b, c._h,
                                            c._gen, c._eps, c._winv_diag))
        offsets = np.concatenate([np.array(np.meshgrid(*[[-1.0, 1.0]] * 6)).reshape(6, -1).T,
                                  rng.uniform(-1, 1, (16, 6))]) * EPS
        for step in steps:
            nxt = (reading + offsets) @ step[:, :6].T + step[:, 6:] @ u
            (centre, radius), (centre0, radius0) = sets
            assert np.all(np.abs(nxt - centre) <= radius), np.max(np.abs(nxt - centre) - radius)
            missed_without += int(np.any(np.abs(nxt - centre0) > radius0))
    assert missed_without > 0


def run_with_sensor(read, declared, steps, truth=None, model_error=None, policy=lambda k: np.array([5.0])):
    """The filter on the nominal model reading the state through ``read`` (``declared``: its state_error, None:
    the blind nominal certificate), on the true chain ``truth``."""
    nominal = gym.make("CartSpring-v0").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", **(truth or {})), plant=nominal.plant,
                                 backup=nominal.backup, state_error=declared, model_error=model_error, state=read)
    if declared is None and model_error is None:
        safe.backup_certificate.MISMATCH_TOLERANCE = np.inf  # blind: trusting its sensor
    safe.reset(options={"state": NEAR_LIMIT})
    counts = dict(below=0, mismatch=0, certified=0)
    lowest, highest_x3 = np.inf, -np.inf
    for k in range(steps):
        obs, _, _, _, info = safe.step(policy(k))
        lowest, highest_x3 = min(lowest, info["barrier"]), max(highest_x3, obs[2])
        counts["below"] += info["barrier"] < 0
        counts["mismatch"] += info["safety_filter"]["model_mismatch"]
        counts["certified"] += info["safety_filter"]["certified"]
    return lowest, highest_x3, counts


def biased(env):
    """A sensor within EPS that reads the chain further from the limit and slower than it is."""
    return env.state - EPS


@pytest.mark.slow
def test_a_biased_sensor_breaches_the_nominal_certificate_and_not_the_one_that_declares_it():
    lowest, _, counts = run_with_sensor(biased, None, 1500)
    assert counts["below"] > 0 and lowest < -5e-4, (lowest, counts)  # the negative control
    lowest, highest_x3, counts = run_with_sensor(biased, EPS, 1500)
    assert counts["below"] == 0 and lowest > 0 and counts["mismatch"] == 0, (lowest, counts)
    assert counts["certified"] == 1500 and highest_x3 > 3.1, (highest_x3, counts)  # not frozen


def test_model_and_reading_error_together_off_the_model():
    """The chain 2 % off in its worst directions, read through the biased sensor: declaring both holds the limit
    without a flag; declaring neither (the blind nominal certificate) breaches; declaring the model error alone, the
    monitor flags the readings (they are not in its set) and the backup keeps the limit."""
    truth = chain_off(0.02)
    lowest, highest_x3, counts = run_with_sensor(biased, EPS, 1500, truth=truth, model_error=0.02)
    assert counts["below"] == 0 and counts["mismatch"] == 0 and highest_x3 > 3.1, (lowest, highest_x3, counts)
    lowest, _, counts = run_with_sensor(biased, None, 1500, truth=truth)
    assert counts["below"] > 0, (lowest, counts)
    lowest, _, counts = run_with_sensor(biased, None, 1500, truth=truth, model_error=0.02)
    assert counts["mismatch"] > 1000 and counts["below"] == 0, (lowest, counts)


@pytest.mark.parametrize("policy", [pytest.param("push", marks=pytest.mark.slow), "square"])
def test_readings_within_the_declared_bound_are_never_flagged(policy):
    rng = np.random.default_rng(7)
    push = {"push": lambda k: np.array([5.0]),
            "square": lambda k: np.array([5.0 if np.sin(2 * np.pi * 0.16 * k * 0.005) >= 0 else -5.0])}[policy]
    lowest, _, counts = run_with_sensor(lambda env: env.state + rng.uniform(-1, 1, 6) * EPS, EPS, 1000,
                                        truth=chain_off(0.02), model_error=0.02, policy=push)
    assert counts["mismatch"] == 0 and counts["below"] == 0, (lowest, counts)


@pytest.mark.slow
def test_every_plan_certified_from_a_reading_is_safe_for_every_true_state_and_sensor_it_allows():
    """Plans certified from readings riding the limit (the filter's own closed loop under a push), simulated on the
    model from true states at corners of the reading's box, with the backup law reading every state through a
    random error within EPS: the limit holds at and between samples. Negative control: the plans certified with
    the reading taken as exact (nothing declared) breach."""
    rng = np.random.default_rng(9)
    lowest = {}
    for declared in (EPS, None):
        env, cert = certificate(0.0, declared)
        dt = env.dt / 2
        move = exact_step(env.plant, env.plant.parameters, dt)[:6]
        gain = np.asarray(env.backup.gain).reshape(1, 6)
        corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 6)).reshape(6, -1).T * EPS
        worst, n_plans = np.inf, 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), model_error=0.0, state_error=declared)
        safe.reset(options={"state": EDGE_START})
        for k in range(300):
            obs, *_ = safe.step(np.array([5.0]))
            if k % 20:
                continue
            for action in (np.array([5.0]), np.array([2.0]), rng.uniform(-5, 5, 1)):
                outcome, periods, anchor = cert.robust_plan(obs, action)
                if outcome != 1:
                    continue
                n_plans += 1
                rest = env.backup.rest_direction * float(anchor[0])
                x = obs + corners
                for period in range(1 + periods + int(10.0 / env.dt)):
                    if period == 0:
                        u = np.tile(action, (len(x), 1))
                    elif period <= periods:
                        read = x + rng.uniform(-1, 1, x.shape) * EPS
                        u = soft_saturation((read - rest) @ -gain.T, -env.max_force, env.max_force,
                                            env.backup.linear_fraction)
                    else:
                        u = np.zeros((len(x), 1))
                    for _ in range(2):
                        x = x @ move[:, :6].T + u @ move[:, 6:].T
                        worst = min(worst, float(np.min(3.15 - x[:, 2])))
        lowest["eps" if declared is not None else None] = (n_plans, worst)
    assert lowest["eps"][0] >= 5 and lowest["eps"][1] >= 0.0, lowest
    assert lowest[None][0] >= 5 and lowest[None][1] < 0.0, lowest


def test_the_vector_filter_and_the_ecbf_clf_qp_take_the_reading_error():
    from agents import ECBFCLFQP
    from wrappers import ECBFSafetyVectorWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartSpring-v0")] * 2)
        vector = ECBFSafetyVectorWrapper(envs, state_error=EPS)
        controller = ECBFCLFQP(gym.make("CartSpring-v0"), state_error=EPS)
    for cert in (vector.batch_filter.backup_certificate, controller.core.backup_certificate):
        assert isinstance(cert, RobustBackupCertificate)
        np.testing.assert_array_equal(cert.state_error, EPS)
        assert not any(cert.fractions.values())  # the model taken as exact
    vector.reset(seed=0)
    obs, *_, infos = vector.step(np.array([[5.0], [-5.0]]))
    assert np.all(infos["safety_filter"]["certified"])
