"""Off the model: the mismatch monitor and the recovery without a plan (:class:`wrappers.BackupCertificate`, Notes).

A plant that is not the certificate's model is detected, reported and met with the backup; the same runs with the
monitor blinded (its tolerance infinite: the certificate as it was, which trusts its model) are the negative
control, and breach while reporting every step certified. On the exact model the monitor never raises the alarm,
across the adversaries, the vector filters and their autoresets.
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import safe_envs  # noqa: F401
from agents.adversaries import ConstantPolicy, EnergyPumpingPolicy, HeldRandomPolicy, SquareWavePolicy
from safe_envs.base import SampledModel
from wrappers import (
    ECBFSafetyVecEnv,
    ECBFSafetyVectorWrapper,
    ECBFSafetyWrapper,
    ModelMismatchWarning,
    RevealedModel,
    SafetyFilter,
)
from wrappers.certificate import BackupWarning

#: Every physical parameter of the arm 1 % off (docs/safety.md: the nominal certificate breaches by about 4 cm).
ARM_ONE_PERCENT_OFF = dict(link_length_1=1.01, link_length_2=1.01, link_mass_1=1.01, link_mass_2=1.01,
                           motor_inertia=0.101, stiffness=101.0, damping=1.01, gravity=9.81 * 1.01)
#: Spring 1 20 % softer, masses 2 and 3 20 % heavier: the cart's worst directions.
CART_OFF = dict(masses=(1.0, 1.2, 1.2), stiffness=(0.8, 1.0))


def off_model_run(env_id, truth, action, steps, *, blind=False, start=None):
    """The filter given the nominal environment's plant and backup, on an environment with the ``truth``'s
    parameters, under a constant ``action``; the monitor blinded with ``blind``."""
    nominal = gym.make(env_id).unwrapped
    safe = ECBFSafetyWrapper(gym.make(env_id, **truth), plant=nominal.plant, backup=nominal.backup)
    if blind:
        safe.backup_certificate.MISMATCH_TOLERANCE = np.inf
    safe.reset(options=None if start is None else {"state": start})
    counts = dict(below=0, mismatch=0, certified=0, backup=0)
    lowest = np.inf
    for _ in range(steps):
        _, _, _, _, info = safe.step(np.asarray(action, dtype=float))
        record = info["safety_filter"]
        lowest = min(lowest, info["barrier"])
        counts["below"] += info["barrier"] < 0
        counts["mismatch"] += record["model_mismatch"]
        counts["certified"] += record["certified"]
        counts["backup"] += record["backup"]
    return lowest, counts


@pytest.mark.parametrize("env_id, truth, action, steps", [
    ("CartSpring-v0", CART_OFF, [5.0], 2500),
    ("ElasticTwoLink-v0", ARM_ONE_PERCENT_OFF, [-600.0, 600.0], 1500),
])
def test_off_the_model_the_monitor_flags_the_mismatch_and_the_backup_keeps_the_limit(env_id, truth, action, steps):
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)  # the blind certificate never warns
        lowest, blind = off_model_run(env_id, truth, action, steps, blind=True)
    # The negative control: trusting its model, the certificate breaches and calls every step certified.
    assert blind["below"] > 0 and lowest < -1e-3, (lowest, blind)
    assert blind["mismatch"] == 0 and blind["certified"] == steps
    with pytest.warns(ModelMismatchWarning, match="not the model's prediction") as caught:
        lowest, watched = off_model_run(env_id, truth, action, steps)
    assert sum(issubclass(w.category, ModelMismatchWarning) for w in caught) == 1  # once
    assert watched["below"] == 0 and lowest > 0, (lowest, watched)
    # Every step after the first is off the prediction, uncertified and met with the backup.
    assert watched["mismatch"] == steps - 1 and watched["certified"] <= 1 and watched["backup"] >= steps - 1


@pytest.mark.parametrize("env_id, policy, horizon", [
    ("CartSpring-v0", ConstantPolicy([5.0]), 20.0),
    ("CartSpring-v0", SquareWavePolicy([5.0], frequency=0.3, dt=0.005), 8.0),
    ("CartSpring-v0", EnergyPumpingPolicy([5.0], (3,)), 8.0),
    ("ElasticTwoLink-v0", ConstantPolicy([600.0, -600.0]), 0.5),
    # the arm's closed loops at 2 kHz take seconds each: the slow tier's
    pytest.param("ElasticTwoLink-v0", HeldRandomPolicy(gym.spaces.Box(-600.0, 600.0, (2,)), hold_steps=50), 0.5,
                 marks=pytest.mark.slow),
    pytest.param("ElasticTwoLink-v0", EnergyPumpingPolicy([600.0, 600.0], (6, 7)), 0.5, marks=pytest.mark.slow),
])
def test_on_the_exact_model_the_monitor_never_flags(env_id, policy, horizon):
    safe = ECBFSafetyWrapper(gym.make(env_id, horizon=horizon))
    backups = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        for episode in range(2):  # a reset between episodes: a new start, nothing predicted it
            obs, _ = safe.reset(seed=episode)
            policy.reset()
            for _ in range(safe.unwrapped.n_steps):
                obs, _, _, _, info = safe.step(policy(obs))
                assert info["safety_filter"]["model_mismatch"] is False
                assert info["safety_filter"]["certified"] is True
                backups += info["safety_filter"]["backup"]
    assert backups > 0  # the adversary is refused: the backup acted, and its steps were predicted too


def test_the_vector_filters_flag_nothing_across_autoresets_on_the_exact_model():
    """Autoreset steps (the next-step mode's, SB3's) start new plans and predictions: no false alarm."""
    make = lambda: gym.make("CartSpring-v0", horizon=0.25)  # noqa: E731  50 steps an episode
    actions = np.full((2, 1), 5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        vector = ECBFSafetyVectorWrapper(gym.vector.SyncVectorEnv([make, make]))
        vector.reset(seed=0)
        sb3 = ECBFSafetyVecEnv(DummyVecEnv([make, make]))
        sb3.reset()
        for _ in range(130):  # two autoresets each
            _, _, _, _, info = vector.step(actions)
            assert not info["safety_filter"]["model_mismatch"].any()
            _, _, _, infos = sb3.step(actions)
            assert not any(entry["safety_filter"]["model_mismatch"] for entry in infos)


def test_a_state_the_model_did_not_predict_is_flagged_and_a_certified_proposal_restores_the_plan():
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"))
    safe.reset(seed=0)
    for _ in range(3):
        _, _, _, _, info = safe.step(np.array([0.5]))
        assert info["safety_filter"]["model_mismatch"] is False
    safe.unwrapped.state = safe.unwrapped.state + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1e-6])  # a nudge
    with pytest.warns(ModelMismatchWarning):
        _, _, _, _, info = safe.step(np.array([0.5]))
    record = info["safety_filter"]
    assert record["model_mismatch"] and record["backup"] and not record["certified"]
    assert record["plant_input"][0] != 0.5
    _, _, _, _, info = safe.step(np.array([0.5]))  # from the measured state the push is certified again
    record = info["safety_filter"]
    assert not record["model_mismatch"] and record["certified"] and not record["backup"]
    # The nudge is seen by the vector filter too, in its environment only.
    make = lambda: gym.make("CartSpring-v0")  # noqa: E731
    vector = ECBFSafetyVectorWrapper(gym.vector.SyncVectorEnv([make, make]))
    vector.reset(seed=0)
    vector.step(np.full((2, 1), 0.5))
    vector.unwrapped.envs[1].unwrapped.state[5] += 1e-6
    with pytest.warns(ModelMismatchWarning, match="environment 1"):
        _, _, _, _, info = vector.step(np.full((2, 1), 0.5))
    np.testing.assert_array_equal(info["safety_filter"]["model_mismatch"], [False, True])
    np.testing.assert_array_equal(info["safety_filter"]["certified"], [True, False])


def test_from_a_start_that_cannot_be_certified_the_backup_acts_and_breaches_less_than_the_bare_ecbf():
    """No plan stands: the backup law from each measured state (reported backup, uncertified) until a proposal is
    certified. Against the bare ECBF from the same start under the same push (the negative control), it goes less
    deep and fewer steps beyond the limit (the breach itself cannot be avoided: full braking breaches too)."""
    fast = np.array([2.7, 2.8, 2.9, 0.4, 0.4, 0.4])

    def run(safe):
        safe.reset(options={"state": fast})
        below, lowest, records = 0, np.inf, []
        for _ in range(1000):
            _, _, _, _, info = safe.step(np.array([5.0]))
            below += info["barrier"] < 0
            lowest = min(lowest, info["barrier"])
            records.append(info["safety_filter"])
        return below, lowest, records

    with pytest.warns(BackupWarning, match="the backup law is applied from each measured state"):
        below, lowest, records = run(ECBFSafetyWrapper(gym.make("CartSpring-v0")))
    bare_below, bare_lowest, _ = run(ECBFSafetyWrapper(gym.make("CartSpring-v0"), backup=None))
    assert bare_below > 1.5 * below and bare_lowest < lowest - 0.1, (below, lowest, bare_below, bare_lowest)
    first_certified = next(k for k, r in enumerate(records) if r["certified"])
    assert first_certified > 0
    assert all(r["backup"] and not r["certified"] for r in records[:first_certified])
    assert all(r["certified"] for r in records[first_certified:])  # once a plan stands it is kept


def test_a_sampled_model_of_another_period_is_refused_and_an_unknown_period_warned():
    with pytest.raises(ValueError, match=r"sampled_model.dt must be ElasticTwoLinkEnv's control period dt = 0.0005"):
        ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), sampled_model=SampledModel("rk4", 0.005))
    with pytest.raises(ValueError, match=r"sampled_model.dt must be .* dt = 0.005 s"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), sampled_model=SampledModel("zoh-linear", 0.01))
    ECBFSafetyWrapper(gym.make("CartSpring-v0"), sampled_model=SampledModel("zoh-linear", 0.005))  # its own: taken
    base = gym.make("CartSpring-v0").unwrapped
    revealed = RevealedModel("a plant of my own", base.backup, SampledModel("zoh-linear", 0.005), dt=None)
    with pytest.warns(BackupWarning, match="does not say its control period"):
        SafetyFilter(base.plant, base.action_space, env=revealed, x0=np.zeros(6))
    with pytest.raises(ValueError, match="sampled_model.dt must be"):  # the workers' period is read too
        ECBFSafetyVectorWrapper(gym.vector.SyncVectorEnv([lambda: gym.make("CartSpring-v0")]),
                                sampled_model=SampledModel("zoh-linear", 0.01))


def test_true_parameters_set_at_reset_are_off_the_filters_model_and_flagged():
    """``reset(options={"parameters": ...})`` changes the truth, not the model of a filter built before it."""
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"))
    model = safe.core.plant
    safe.reset(options={"parameters": {"mass_2": 1.2}})
    assert safe.core.plant is model and safe.unwrapped.plant is not model
    with pytest.warns(ModelMismatchWarning):
        flags = [safe.step(np.array([5.0]))[4]["safety_filter"]["model_mismatch"] for _ in range(3)]
    assert flags == [False, True, True]  # nothing predicted the start; every step after it is off the model
    safe.reset(options={"parameters": {"mass_2": 1.0}})  # the nominal again: the model's
    assert not any(safe.step(np.array([5.0]))[4]["safety_filter"]["model_mismatch"] for _ in range(50))
