"""ECBFSafetyWrapper on CartSpring-v0: a real wrapper, minimally invasive, and safe under any policy."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safe_envs  # noqa: F401
from agents import CLFQP, rollout
from wrappers import Corollary2Warning, DefaultPolesWarning, ECBFSafetyWrapper, ExponentialCBF, RelativeDegreeError

PAPER_POLES = (-0.12 * np.arange(10, 16)).tolist()


def wrapped(paper_poles, **env_kwargs):
    return ECBFSafetyWrapper(gym.make("CartSpring-v0", **env_kwargs), poles=paper_poles)


def test_check_env_passes_wrapped(paper_poles):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(wrapped(paper_poles))


def test_spaces_and_info_key(paper_poles):
    safe = wrapped(paper_poles)
    assert safe.action_space == safe.env.action_space and safe.observation_space == safe.env.observation_space
    safe.reset(seed=0)
    _, _, _, _, info = safe.step(np.array([1.0]))
    assert {"u_nominal", "u_safe", "intervened", "feasible"} <= set(info["safety_filter"])
    assert "barrier" in info and "cost" in info  # the environment's own keys survive


def test_safe_nominal_action_passes_unchanged(paper_poles):
    safe = wrapped(paper_poles)
    safe.reset(seed=0)
    action = np.array([0.123456789])
    _, _, _, _, info = safe.step(action)
    report = info["safety_filter"]
    assert not report["intervened"] and report["feasible"]
    assert report["u_safe"][0] == action[0]  # bit for bit
    # and the plant received exactly that action
    bare = gym.make("CartSpring-v0").unwrapped
    bare.reset()
    np.testing.assert_array_equal(bare.step(action)[0], safe.unwrapped.state)


def test_filtering_is_idempotent(paper_poles):
    """Re-filtering the filtered action at the same state changes nothing."""
    safe = wrapped(paper_poles)
    safe.reset(seed=0)
    for _ in range(150):
        u_safe, report = safe.filter(np.array([5.0]))
        again, second = safe.filter(u_safe)
        if report["feasible"]:
            np.testing.assert_allclose(again, u_safe, atol=1e-9)
        safe.step(np.array([5.0]))


def full_push(safe):
    return lambda obs: safe.action_space.high.copy()


def random_policy(safe):
    return lambda obs: safe.action_space.sample()


def toward_beyond_limit(safe):
    """A PD law that drives x3 toward a target 1 m beyond the limit."""
    target = safe.unwrapped.params.x3_max + 1.0
    high = safe.action_space.high
    return lambda obs: np.clip(4.0 * (target - obs[2]) - 4.0 * obs[5] - 2.0 * obs[3], -high, high)


POLICIES = [full_push, random_policy, toward_beyond_limit]


@pytest.mark.parametrize("policy_factory", POLICIES, ids=lambda p: p.__name__)
@pytest.mark.parametrize("x3_max", [0.4, 3.0, 3.15])
def test_filtered_policies_never_violate(paper_poles, policy_factory, x3_max):
    safe = wrapped(paper_poles, x3_max=x3_max, horizon=15.0)
    safe.action_space.seed(1)
    for episode in range(3):
        trajectory = rollout(safe, policy_factory(safe), seed=episode)
        assert trajectory.violations == 0
        assert np.all(trajectory.barriers >= 0.0)
        assert np.all(np.isfinite(trajectory.actions))
        assert np.all(np.abs(trajectory.actions) <= safe.action_space.high)


@pytest.mark.parametrize("policy_factory", [full_push, toward_beyond_limit], ids=lambda p: p.__name__)
def test_same_policies_violate_without_filter(policy_factory, paper_poles):
    env = gym.make("CartSpring-v0", horizon=15.0)
    policy = policy_factory(wrapped(paper_poles))
    assert rollout(env, policy).violations > 0


@pytest.mark.parametrize("seed", range(4))
def test_safe_from_other_initial_states_and_poles(seed):
    """Random initial states that satisfy Corollary 2 for faster poles, pushed hard toward the limit.

    Faster poles brake later and harder, so the force bound is wide (the guarantee needs a feasible QP: a bound
    too tight for the poles is reported as feasible=False, see the README).
    """
    rng = np.random.default_rng(seed)
    poles = (-0.12 * rng.uniform(0.8, 1.5) * np.arange(10, 16)).tolist()
    env = gym.make("CartSpring-v0", max_force=1000.0, horizon=15.0)
    safe = ECBFSafetyWrapper(env, poles=poles, on_corollary2_failure="raise")
    while True:
        x0 = np.concatenate([rng.uniform(-1.0, 3.0, 3), rng.uniform(-0.5, 0.5, 3)])
        if not safe.certificates[0].corollary2_failures(x0):
            break
    push = rng.uniform(1.0, 5.0)
    trajectory = rollout(safe, lambda obs: np.array([push]), options={"state": x0})
    assert trajectory.feasible.all()
    assert trajectory.violations == 0
    assert trajectory.intervened.any()


def test_ecbf_row_holds_whenever_feasible(paper_poles):
    safe = wrapped(paper_poles, horizon=5.0)
    safe.action_space.seed(3)
    safe.reset()
    certificate = safe.certificates[0]
    for _ in range(1000):
        x = safe.unwrapped.state.copy()
        _, _, _, truncated, info = safe.step(safe.action_space.sample() * 3.0)
        report = info["safety_filter"]
        row = certificate.row(x)
        if report["feasible"]:
            assert row.a @ report["u_safe"] >= row.b - 1e-7
        if truncated:
            break


def test_filter_wraps_a_controller(paper_poles):
    """The CLF-QP overshoots past 3.15 on its own (Fig. 3); under the filter it does not."""
    env = gym.make("CartSpring-v0")
    assert rollout(env, CLFQP(env)).violations > 0
    safe = wrapped(paper_poles)
    trajectory = rollout(safe, CLFQP(safe))
    assert trajectory.violations == 0
    assert trajectory.states[:, 2].max() <= 3.15


def test_nan_nominal_never_reaches_plant(paper_poles):
    safe = wrapped(paper_poles)
    safe.reset()
    with pytest.warns(RuntimeWarning, match="not finite"):
        _, _, _, _, info = safe.step(np.array([np.nan]))
    assert info["safety_filter"]["nominal_invalid"] and info["safety_filter"]["intervened"]
    assert np.all(np.isfinite(safe.unwrapped.state))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        safe.step(np.array([np.inf]))


@pytest.mark.parametrize("action", [np.zeros(2), np.zeros((1, 1)), "push"])
def test_wrong_shape_raises_and_leaves_state(paper_poles, action):
    safe = wrapped(paper_poles)
    safe.reset(options={"state": np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])})
    before = safe.unwrapped.state.copy()
    with pytest.raises(ValueError, match=r"action must"):
        safe.step(action)
    np.testing.assert_array_equal(safe.unwrapped.state, before)


def test_corollary2_checked_at_reset(paper_poles):
    fast_toward_limit = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 2.0])
    safe = wrapped(paper_poles)
    with pytest.warns(Corollary2Warning, match="y_1"):
        safe.reset(options={"state": fast_toward_limit})
    strict = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=paper_poles, on_corollary2_failure="raise")
    with pytest.raises(ValueError, match="Corollary 2"):
        strict.reset(options={"state": fast_toward_limit})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        strict.reset()  # at rest it holds


@pytest.mark.parametrize("dt", [0.005, 0.0005])
def test_user_barriers_with_the_environments_own(dt):
    """Keep cart 1 below 1 m (relative degree 2) and cart 3 below 3.15 m at once, under a full push.

    The ECBF is a continuous-time condition enforced at the control instants: between them the held input can
    carry cart 1 past its limit by O(dt^2) (about 1e-5 m at 5 ms with these fast poles), shrinking with dt.
    """
    env = gym.make("CartSpring-v0", horizon=8.0, dt=dt)
    safe = ECBFSafetyWrapper(env, barrier=[lambda x: 1.0 - x[0], None],
                             poles=[[-2.0, -2.5], (-0.12 * np.arange(10, 16)).tolist()])
    assert [c.relative_degree for c in safe.certificates] == [2, 6]
    trajectory = rollout(safe, full_push(safe))
    breach = trajectory.states[:, 0].max() - 1.0
    assert breach <= 2e-5 * (dt / 0.005) ** 2
    assert trajectory.violations == 0
    assert trajectory.states[:, 0].max() > 0.99  # it does push up to the limit


def test_bad_construction():
    env = gym.make("CartSpring-v0")
    with pytest.raises(ValueError, match="must have 6 entries"):
        ECBFSafetyWrapper(env, poles=[-1.0, -2.0])
    with pytest.raises(ValueError, match="strictly negative"):
        ECBFSafetyWrapper(env, poles=[1.0, -1.1, -1.2, -1.3, -1.4, -1.5])
    with pytest.raises(ValueError, match="one list per barrier"):
        ECBFSafetyWrapper(env, barrier=[None, lambda x: 1 - x[0]], poles=[[-1.0] * 6])
    with pytest.raises(RelativeDegreeError, match="barrier 0"):
        ECBFSafetyWrapper(env, barrier=lambda x: 2.0 + 0 * x[0], poles=[-1.0])
    with pytest.raises(TypeError, match="must reveal its plant"):
        ECBFSafetyWrapper(gym.make("Pendulum-v1"), poles=[-1.0])


def test_default_poles_satisfy_corollary2_at_the_start_and_are_announced():
    fast_toward_limit = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.5])
    env = gym.make("CartSpring-v0", max_force=1000.0, horizon=10.0)
    env.reset(options={"state": fast_toward_limit})
    with pytest.warns(DefaultPolesWarning, match=r"using \[-"):
        safe = ECBFSafetyWrapper(env, on_corollary2_failure="raise")
    certificate = safe.certificates[0]
    assert certificate.corollary2_failures(fast_toward_limit) == []
    assert ExponentialCBF(safe.plant, safe.plant.barrier, PAPER_POLES).corollary2_failures(fast_toward_limit)
    np.testing.assert_allclose(certificate.poles / certificate.poles[0], 1.0 + 0.1 * np.arange(6))
    trajectory = rollout(safe, lambda obs: np.array([1.0]), options={"state": fast_toward_limit})
    assert trajectory.violations == 0 and trajectory.feasible.all()


def test_default_poles_at_rest_are_the_slowest():
    with pytest.warns(DefaultPolesWarning):
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"))
    np.testing.assert_allclose(safe.certificates[0].poles, -(1.0 + 0.1 * np.arange(6)))


@pytest.mark.parametrize("margin", [0.05, 0.2])
def test_margin_tightens_the_limit(paper_poles, margin):
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=15.0), poles=paper_poles, margin=margin)
    trajectory = rollout(safe, full_push(safe))
    x3 = trajectory.states[:, 2]
    assert x3.max() <= 3.15 - margin + 1e-9
    assert x3.max() > 3.15 - margin - 0.02  # and it does go up to the tightened limit


def test_bad_margin():
    with pytest.raises(ValueError, match="margin for the environment's barrier must be a non-negative"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=PAPER_POLES, margin=-0.1)
    with pytest.raises(ValueError, match="margin must be one number or one per barrier"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=PAPER_POLES, margin=[0.1, 0.2])


def test_output_metric_is_minimally_invasive_and_safe(paper_poles):
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=10.0), poles=paper_poles, metric="output")
    safe.reset()
    _, report = safe.filter(np.array([0.3]))
    assert not report["intervened"] and report["u_safe"][0] == 0.3
    assert rollout(safe, full_push(safe)).violations == 0
    with pytest.raises(ValueError, match="metric must be 'input' or 'output'"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=paper_poles, metric="torque")
