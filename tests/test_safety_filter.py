"""ECBFSafetyWrapper on CartSpring-v0: a real wrapper, minimally invasive, and safe under any policy."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import sympy
from gymnasium.utils.env_checker import check_env

import safe_envs  # noqa: F401
from agents import CLFQP, rollout
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import Corollary2Warning, DefaultPolesWarning, ECBFSafetyWrapper, ExponentialCBF, RelativeDegreeError

PAPER_POLES = list(CART_SPRING_POLES)


def wrapped(paper_poles, backup="auto", **env_kwargs):
    return ECBFSafetyWrapper(gym.make("CartSpring-v0", **env_kwargs), poles=paper_poles, backup=backup)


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
    """Each policy breaches every limit unfiltered (the random one in one episode of three at 3.0 and 3.15 m);
    under the filter, never. The deterministic policies repeat one episode: they run once."""
    episodes = 3 if policy_factory is random_policy else 1
    safe = wrapped(paper_poles, x3_max=x3_max, horizon=15.0)
    safe.action_space.seed(1)
    for episode in range(episodes):
        trajectory = rollout(safe, policy_factory(safe), seed=episode)
        assert trajectory.violations == 0
        assert np.all(trajectory.barriers >= 0.0)
        assert np.all(np.isfinite(trajectory.actions))
        assert np.all(np.abs(trajectory.actions) <= safe.action_space.high)
    raw = gym.make("CartSpring-v0", x3_max=x3_max, horizon=15.0)  # the negative control: the same actions
    raw.action_space.seed(1)
    assert sum(rollout(raw, policy_factory(raw), seed=episode).violations for episode in range(episodes)) > 0


@pytest.mark.parametrize("seed", range(4))
def test_safe_from_other_initial_states_and_poles(seed):
    """Random initial states that satisfy Corollary 2 for faster poles, pushed hard toward the limit.

    Faster poles brake later and harder, so the force bound is wide (the guarantee needs a feasible QP: a bound
    too tight for the poles is reported as feasible=False, see docs/reliability.md).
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
    raw = gym.make("CartSpring-v0", max_force=1000.0, horizon=15.0)
    assert rollout(raw, lambda obs: np.array([push]), options={"state": x0}).violations > 0  # unfiltered: breach


def test_ecbf_row_holds_whenever_feasible(paper_poles):
    """Random forces that mostly push, often beyond the box, for 5 s (x3 reaches the limit): where the QP is
    feasible its answer meets the row, and where the nominal breaks the row it lands on it (the closest safe
    force, not merely a safe one). The QP's answer is checked, so the bare ECBF."""
    safe = wrapped(paper_poles, backup=None, horizon=5.0)
    rng = np.random.default_rng(3)
    safe.reset()
    certificate = safe.certificates[0]
    corrected = 0
    for _ in range(1000):
        x = safe.unwrapped.state.copy()
        nominal = rng.uniform(0.0, 10.0, 1)
        _, _, _, truncated, info = safe.step(nominal)
        report = info["safety_filter"]
        row = certificate.row(x)
        if report["feasible"]:
            assert row.a @ report["u_safe"] >= row.b - 1e-7
            if row.a @ np.clip(nominal, -5.0, 5.0) < row.b:  # the nominal, even clipped to the box, breaks it
                corrected += 1
                assert row.a @ report["u_safe"] == pytest.approx(row.b, abs=1e-7)
        if truncated:
            break
    assert corrected > 100


@pytest.mark.slow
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
@pytest.mark.slow
def test_user_barriers_with_the_environments_own(dt):
    """Keep cart 1 below 1 m (relative degree 2) and cart 3 below 3.15 m at once, under a full push.

    The ECBF is a continuous-time condition enforced at the control instants: between them the held input can
    carry cart 1 past its limit by O(dt^2) (about 1e-5 m at 5 ms with these fast poles), shrinking with dt.
    """
    env = gym.make("CartSpring-v0", horizon=5.0, dt=dt)
    safe = ECBFSafetyWrapper(env, barrier=[lambda x: 1.0 - x[0], None],
                             poles=[[-2.0, -2.5], list(CART_SPRING_POLES)])
    assert [c.relative_degree for c in safe.certificates] == [2, 6]
    trajectory = rollout(safe, full_push(safe))
    breach = trajectory.states[:, 0].max() - 1.0
    assert breach <= 2e-5 * (dt / 0.005) ** 2
    assert trajectory.violations == 0
    assert trajectory.states[:, 0].max() > 0.99  # it does push up to the limit
    # Without the filter both limits go within 3.5 s (x3 at 3.11 s).
    unfiltered = rollout(gym.make("CartSpring-v0", horizon=5.0, dt=dt), full_push(safe), max_steps=int(3.5 / dt))
    assert unfiltered.states[:, 0].max() > 1.1 and unfiltered.violations > 0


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
    with pytest.raises(TypeError, match="give the filter your model as plant=.*or use an environment that reveals"):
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
    unfiltered = rollout(gym.make("CartSpring-v0", max_force=1000.0, horizon=10.0), lambda obs: np.array([1.0]),
                         options={"state": fast_toward_limit})
    assert unfiltered.violations > 0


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
    assert rollout(gym.make("CartSpring-v0", horizon=15.0), full_push(safe)).states[:, 2].max() > 3.15  # unfiltered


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
    assert rollout(gym.make("CartSpring-v0", horizon=10.0), full_push(safe)).violations > 0  # unfiltered
    with pytest.raises(ValueError, match="metric must be 'input' or 'output'"):
        ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=paper_poles, metric="torque")


# --------------------------------------------------------------------------------------------------------------
# Faults the filter must survive (issue 6): each ends in a bounded, finite action, flagged, never the nominal
# passed through unexamined.


def test_bounds_too_tight_give_full_braking_flagged(paper_poles):
    """Full push from rest under the paper's poles and the 5 N bound: the ECBF asks for more braking than 5 N.
    Unfiltered, the push breaches the limit after 3.11 s: 3.5 s episodes."""
    safe = wrapped(paper_poles, horizon=3.5)
    assert rollout(gym.make("CartSpring-v0", horizon=3.5), full_push(safe)).violations > 0
    trajectory = rollout(safe, full_push(safe))
    infeasible = ~trajectory.feasible
    assert infeasible.sum() > 10
    np.testing.assert_allclose(trajectory.actions[infeasible, 0], -5.0, atol=1e-7)  # least violating: all brake
    safe.reset()
    for _ in range(int(np.flatnonzero(infeasible)[0])):
        safe.step(np.array([5.0]))
    _, report = safe.filter(np.array([5.0]))
    assert not report["feasible"] and report["status"] == "relaxed" and report["intervened"]
    assert report["barrier_slack"][0] > 0
    assert trajectory.violations == 0


@pytest.mark.parametrize("state", [[2.0, 2.5, 3.3, 1.0, 1.0, 1.0], [2.5, 2.8, 3.1, 0.5, 0.5, 0.5]],
                         ids=["outside-the-safe-set", "inside-but-too-fast"])
def test_state_outside_the_viable_set(paper_poles, state):
    """All carts moving toward the limit: no bounded input meets the ECBF row; the filter brakes fully, says so.

    (Cart 3 alone past the limit with the others at rest is not such a state: the springs pull it back and the
    row is met.) The QP's answer, so the bare ECBF."""
    safe = wrapped(paper_poles, backup=None)
    with pytest.warns(Corollary2Warning, match="y_0" if state[2] > 3.15 else "y_1"):
        safe.reset(options={"state": np.array(state)})
    _, _, _, _, info = safe.step(np.array([5.0]))
    report = info["safety_filter"]
    assert not report["feasible"] and report["intervened"]
    assert report["u_safe"][0] == pytest.approx(-5.0, abs=1e-7) and report["barrier_slack"][0] > 0


def test_conflicting_barriers():
    """Cart 1 below 1 m while moving at 3 m/s, and its speed kept above 2.9 m/s: no input meets both rows."""
    env = gym.make("CartSpring-v0", max_force=1000.0)
    safe = ECBFSafetyWrapper(env, barrier=[lambda x: 1.0 - x[0], lambda x: x[3] - 2.9],
                             poles=[[-2.0, -2.5], [-1.0]], on_corollary2_failure="ignore", backup=None)
    safe.reset(options={"state": np.array([0.95, 0.0, 0.0, 3.0, 0.0, 0.0])})
    nominal = np.array([1.0])
    u_safe, report = safe.filter(nominal)
    assert not report["feasible"] and report["status"] == "relaxed" and report["intervened"]
    assert np.all(np.isfinite(u_safe)) and abs(u_safe[0]) <= 1000.0
    assert report["barrier_slack"].shape == (2,) and report["barrier_slack"].sum() > 1.0
    rows = [c.row(safe.unwrapped.state) for c in safe.certificates]
    # least violating: the total violation, in unit-norm rows, is the distance between the two half-lines
    violations = [max(row.b - row.a @ u_safe, 0.0) / np.linalg.norm(row.a) for row in rows]
    ratios = [row.b / row.a[0] for row in rows[:2]]
    gap = max(ratios) - min(ratios)
    assert sum(violations) == pytest.approx(gap, rel=1e-6)


def braking_state(paper_poles):
    """A state on the full-push trajectory where the ECBF row asks for braking that the 5 N bound allows."""
    safe = wrapped(paper_poles)
    safe.reset()
    while True:
        u_safe, report = safe.filter(np.array([5.0]))
        if report["feasible"] and -4.9 < u_safe[0] < -0.1:
            return safe.unwrapped.state.copy()
        safe.step(np.array([5.0]))


@pytest.mark.parametrize("failing", ["first", "both"])
def test_solver_failure_takes_the_documented_fallback(paper_poles, monkeypatch, failing):
    """piqp reporting anything but solved: the relaxed problem (first fails) or the best bound vertex (both fail)."""
    import piqp

    from wrappers.qp import SafetyQP

    safe = wrapped(paper_poles)
    safe.core._qp.closed_form = False  # one row in the input metric has a closed form that never calls piqp
    safe.reset(options={"state": braking_state(paper_poles)})
    real_run = SafetyQP._run

    def failing_run(self, solver, flag, *args):
        if failing == "both" or flag == "_is_set_up":
            return piqp.PIQP_MAX_ITER_REACHED, np.full(args[0].shape[0], np.nan), 200
        return real_run(self, solver, flag, *args)

    monkeypatch.setattr(SafetyQP, "_run", failing_run)
    nominal = np.array([5.0])
    u_safe, report = safe.filter(nominal)
    assert np.all(np.isfinite(u_safe)) and -5.0 <= u_safe[0] <= 5.0
    assert report["intervened"] and u_safe[0] != nominal[0]
    row = safe.certificates[0].row(safe.unwrapped.state)
    if failing == "first":  # the relaxed problem is still solved: its answer, feasible here, is the projection
        assert report["feasible"] and report["status"] == "solved"
        assert row.a @ u_safe >= row.b - 1e-7
    else:
        assert not report["feasible"] and report["status"].startswith("fallback: ")
        assert "MAX_ITER" in report["status"] or str(int(piqp.PIQP_MAX_ITER_REACHED)) in report["status"]
        assert u_safe[0] == -5.0  # the vertex that violates the row least: full braking
        _, _, _, _, info = safe.step(nominal)
        assert info["safety_filter"]["status"].startswith("fallback: ")


@pytest.mark.parametrize("action", [[np.nan], [np.inf], [-np.inf]])
def test_non_finite_nominal_is_filtered_from_zero(paper_poles, action):
    """The substitute nominal (0) is filtered too: next to the limit it becomes a braking action."""
    safe = wrapped(paper_poles)
    safe.reset(options={"state": braking_state(paper_poles)})
    with pytest.warns(RuntimeWarning, match="not finite"):
        u_safe, report = safe.filter(np.array(action))
    assert report["nominal_invalid"] and report["feasible"] and np.isfinite(u_safe).all() and u_safe[0] < 0
    row = safe.certificates[0].row(safe.unwrapped.state)
    assert row.a @ u_safe >= row.b - 1e-7


def half_defined_barrier(x):
    """Cart 1 below 1 m, with a term whose derivatives are not real where x2 < -1 m: there the ECBF row's input
    entry (-1 / m_1) is finite and its bound NaN."""
    return 1.0 - x[0] - 0.01 * sympy.sqrt(x[1] + 1.0)


def test_non_finite_row_is_handled_as_an_infeasible_one():
    """A rollout through states where the row is not finite goes on: there the least-violating action (full
    braking, along the row's finite input entry), flagged; where the row is finite again, the usual filter."""
    env = gym.make("CartSpring-v0", horizon=1.0)
    safe = ECBFSafetyWrapper(env, barrier=half_defined_barrier, poles=[-2.0, -2.5], backup=None,
                             on_corollary2_failure="ignore")
    start = np.array([0.0, -1.5, 0.0, 0.0, 0.0, 0.0])  # the springs pull cart 2 back past -1 m within the second
    safe.reset(options={"state": start})
    statuses, actions = [], []
    for step in range(200):
        nominal = np.array([np.nan if step == 0 else 3.0])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the NaN nominal's warning
            _, _, _, _, info = safe.step(nominal)
        report = info["safety_filter"]
        statuses.append(report["status"])
        actions.append(report["u_safe"][0])
        if report["status"] == "non-finite":
            assert not report["feasible"] and report["intervened"] and report["barrier_slack"][0] == np.inf
            assert report["u_safe"][0] == pytest.approx(-5.0, abs=1e-7)  # a = -1 / m_1 < 0: brake fully
    assert np.isfinite(actions).all() and np.isfinite(safe.unwrapped.state).all()
    assert statuses[0] == "non-finite" and statuses[-1] != "non-finite"
    assert safe.unwrapped.state[1] > -1.0


def test_wrong_shape_names_the_expected_shape(paper_poles):
    safe = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=list(ELASTIC_TWO_LINK_POLES))
    safe.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(2,\); got shape \(3,\)"):
        safe.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"action must be a real array of shape \(2,\)"):
        safe.step("push")


def test_bad_construction_of_poles_and_plant(paper_poles):
    env = gym.make("CartSpring-v0")
    with pytest.raises(ValueError, match="must be real"):
        ECBFSafetyWrapper(env, poles=[-1 + 1j, -1 - 1j, -1.2, -1.3, -1.4, -1.5])
    with pytest.raises(ValueError, match="strictly negative"):
        ECBFSafetyWrapper(env, poles=[0.0, -1.1, -1.2, -1.3, -1.4, -1.5])
    arm_plant = gym.make("ElasticTwoLink-v0").unwrapped.plant
    with pytest.raises(ValueError, match="plant must have the environment's 6 states and 1 inputs"):
        ECBFSafetyWrapper(env, poles=paper_poles, plant=arm_plant)
    with pytest.raises(ValueError, match="plant must be a ControlAffinePlant; got dict"):
        ECBFSafetyWrapper(env, poles=paper_poles, plant={"f": None})


# --------------------------------------------------------------------------------------------------------------
# Model mismatch: plant= builds the rows from a model, the environment keeps its true parameters.


def test_exact_model_gives_the_same_filter(paper_poles):
    from safe_envs import CartSpringParams, cart_spring_plant

    model = cart_spring_plant(CartSpringParams())
    default, explicit = wrapped(paper_poles, horizon=3.0), ECBFSafetyWrapper(
        gym.make("CartSpring-v0", horizon=3.0), poles=paper_poles, plant=model)
    assert explicit.plant is model and explicit.certificates[0].plant is model
    np.testing.assert_array_equal(rollout(default, full_push(default)).actions,
                                  rollout(explicit, full_push(explicit)).actions)


def test_wrong_model_rows_and_true_dynamics(paper_poles):
    """A model with springs 20 % too soft: the rows differ, the environment steps as the true plant does."""
    from safe_envs import CartSpringParams, cart_spring_plant

    model = cart_spring_plant(CartSpringParams(stiffness=(0.8, 0.8)))
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=paper_poles, plant=model)
    true = wrapped(paper_poles)
    state = np.array([1.0, 2.0, 2.9, 0.1, 0.1, 0.1])
    for wrapper in (safe, true):
        wrapper.reset(options={"state": state})
    assert safe.certificates[0].row(state).b != true.certificates[0].row(state).b
    _, _, _, _, info = safe.step(np.array([0.0]))
    bare = gym.make("CartSpring-v0").unwrapped
    bare.reset(options={"state": state})
    np.testing.assert_allclose(bare.step(info["safety_filter"]["u_safe"])[0], safe.unwrapped.state, atol=1e-12)


@pytest.mark.slow
def test_several_barriers_take_the_float_test_and_change_nothing(monkeypatch):
    """The arm with three barriers (the end-effector height and both motor speeds, as around a learning agent):
    on the steps where the nominal meets every row the filter answers from SafetyQP.unconstrained, on floats. The
    same episode with that shortcut switched off (every step through solve()) is identical, state for state and
    report for report; and the shortcut did answer most steps, while others needed the QP."""
    from wrappers import SafetyQP

    def episode():
        safe = ECBFSafetyWrapper(
            gym.make("ElasticTwoLink-v0"), barrier=[None, lambda x: 30.0**2 - x[6] ** 2, lambda x: 30.0**2 - x[7] ** 2],
            poles=[[-40.0, -44.0, -48.0, -80.0], [-20.0], [-20.0]], margin=[0.005, 0.0, 0.0])
        safe.reset(seed=0)
        rng = np.random.default_rng(3)
        states, reports = [], []
        for k in range(1500):
            torque = rng.uniform(-1.0, 1.0, 2) * (150.0 if (k // 100) % 2 else 600.0)  # calm, then violent
            safe.step(torque)
            states.append(safe.unwrapped.state.copy())
            reports.append(safe.filter(torque)[1])
        return np.array(states), reports

    answers = []  # what each call of the shortcut returned (None: it handed over to solve())
    original = SafetyQP.unconstrained

    def recorded(self, *args):
        answers.append(original(self, *args))
        return answers[-1]

    monkeypatch.setattr(SafetyQP, "unconstrained", recorded)
    states, reports = episode()
    monkeypatch.setattr(SafetyQP, "unconstrained", lambda self, *args: None)
    states_off, reports_off = episode()
    assert np.array_equal(states, states_off)
    for report, report_off in zip(reports, reports_off):
        assert report.keys() == report_off.keys()
        for key in report:
            assert np.array_equal(report[key], report_off[key]), key
    answered = sum(answer is not None for answer in answers)
    assert len(answers) == 3000 and 1000 < answered < 2800  # the shortcut answered, and the QP was needed too
