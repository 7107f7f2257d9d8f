"""Limit-aware references (agents.reference): the smooth moves' derivatives, the candidate paths, the ECBF check along
a move, the planner, and the CLF on the tracking error."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents import CLFQP, ECBFCLFQP
from agents.reference import (
    ReferencePlanningError,
    RestToRestReference,
    ecbf_admissible,
    limit_aware_reference,
    serial_chain_paths,
    smooth_step,
)
from safe_envs.paper import ELASTIC_TWO_LINK_POLES
from wrappers.ecbf import ExponentialCBF

PAPER_POLES = list(ELASTIC_TWO_LINK_POLES)
FAST_POLES = [2 * p for p in PAPER_POLES]


def arm(p2y_min=-0.3):
    return gym.make("ElasticTwoLink-v0", p2y_min=p2y_min).unwrapped


def test_smooth_step_rests_at_both_ends():
    assert smooth_step(0.0) == 0.0 and smooth_step(1.0) == pytest.approx(1.0, abs=1e-12)
    for order in range(1, 5):
        assert smooth_step(0.0, order) == 0.0
        assert smooth_step(1.0, order) == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(smooth_step(np.linspace(0, 1, 1001))) >= 0)  # monotone: no overshoot of a waypoint


def test_reference_derivatives_match_finite_differences():
    reference = RestToRestReference([[-2.0, 1.0], [0.5, -1.0], [0.0, 0.0]], [1.5, 2.0])
    h = 1e-4
    for t in (0.3, 1.2, 1.7, 3.1):
        centre = reference(t)
        ahead, behind = reference(t + h), reference(t - h)
        for k in range(4):  # each derivative is the central difference of the one below it
            assert centre[:, k + 1] == pytest.approx((ahead[:, k] - behind[:, k]) / (2 * h), rel=1e-5, abs=1e-6)
    # At the junction the moves meet at rest: the value is the waypoint, the derivatives vanish from both sides.
    for t in (1.5 - 1e-9, 1.5 + 1e-9):
        assert reference(t)[:, 0] == pytest.approx([0.5, -1.0], abs=1e-6)
        assert np.abs(reference(t)[:, 1:]).max() < 1e-5
    assert reference(10.0)[:, 0].tolist() == [0.0, 0.0] and not reference(10.0)[:, 1:].any()
    assert reference.duration == 3.5


def test_reference_refuses_bad_input():
    with pytest.raises(ValueError, match="one duration per move"):
        RestToRestReference([[0.0], [1.0]], [1.0, 2.0])
    with pytest.raises(ValueError, match="durations must be positive"):
        RestToRestReference([[0.0], [1.0]], [0.0])
    with pytest.raises(ValueError, match="waypoints must be finite"):
        RestToRestReference([[0.0], [np.nan]], [1.0])


def test_serial_chain_paths_hold_the_other_links_in_the_world():
    start, target = np.array([-np.pi, 0.0]), np.array([np.pi, 0.0])
    paths = serial_chain_paths(start, target)
    assert len(paths) == 3
    assert np.allclose(paths[0], [start, target])
    for path, (moved, held) in zip(paths[1:], [(0, 1), (1, 0)]):
        assert np.allclose(path[0], start) and np.allclose(path[-1], target)
        first, second = path[0], path[1]
        world = lambda q: np.cumsum(q)  # noqa: E731
        # Along the first move (linear in the joint angles) only the moved link's world angle changes.
        for s in np.linspace(0, 1, 7):
            q = first + s * (second - first)
            assert world(q)[held] == pytest.approx(world(first)[held])
        assert world(second)[moved] == pytest.approx(world(target)[moved])


def test_ecbf_admissible_against_sampled_derivatives():
    """The check along a move, against the ECBF outputs computed from the barrier sampled along the move and
    differentiated numerically (independent of the symbolic chain)."""
    env = arm(-0.5)
    certificate = ExponentialCBF(env.plant, env.plant.barrier, FAST_POLES, margin=0.005)
    a, b = np.array([-np.pi, 0.0]), np.array([np.pi, -2 * np.pi])

    def lowest_outputs(duration):
        t = np.linspace(0, duration, 8001)
        q = a[:, None] + smooth_step(t / duration)[None, :] * (b - a)[:, None]
        height = -np.cos(q[0]) - np.cos(q[0] + q[1])
        derivatives = [height - (-0.5) - 0.005]
        for _ in range(4):
            derivatives.append(np.gradient(derivatives[-1], t))
        coefficients, lowest = np.array([1.0]), []
        for pole in [None, *FAST_POLES]:
            if pole is not None:
                coefficients = np.concatenate([[0.0], coefficients]) - pole * np.concatenate([coefficients, [0.0]])
            lowest.append(sum(c * derivatives[k] for k, c in enumerate(coefficients))[80:-80].min())
        return min(lowest)

    q1, q2 = env.plant.state_symbols[:2]
    compared = []
    for duration in (1.5, 2.5, 3.5, 6.0):
        sampled = lowest_outputs(duration)
        if abs(sampled) > 0.1:  # away from the boundary, where the numerical derivatives decide it
            assert ecbf_admissible(certificate.barrier, (q1, q2), FAST_POLES, 0.005, a, b, duration) == (sampled > 0)
            compared.append(sampled > 0)
    assert True in compared and False in compared  # the comparison met both answers
    assert not ecbf_admissible(certificate.barrier, (q1, q2), FAST_POLES, 0.005, a, b, 1.0)  # too fast
    assert ecbf_admissible(certificate.barrier, (q1, q2), FAST_POLES, 0.005, a, b, 6.0)


@pytest.mark.parametrize("p2y_min", [-1.0, -0.3])
def test_planned_reference_keeps_the_limit_with_room(p2y_min):
    """Along the planned reference (sampled, in states at rest) the end effector keeps above the margin; the
    straight path through the bottom does not; slower poles need slower moves."""
    env = arm(p2y_min)
    fast = ExponentialCBF(env.plant, env.plant.barrier, FAST_POLES, margin=0.005)
    slow = ExponentialCBF(env.plant, env.plant.barrier, PAPER_POLES, margin=0.005)
    reference = limit_aware_reference(env.plant, env.initial_state, [fast], serial_chain_paths)
    target = np.asarray(env.params.theta_target)
    assert np.allclose(reference.waypoints[0], env.initial_state[:2] - target)
    assert np.allclose(reference.waypoints[-1], 0.0)
    for t in np.linspace(0, reference.duration, 3001):
        x = np.zeros(8)
        x[:2] = reference(t)[:, 0] + target
        assert env.plant.evaluate_barrier(x) >= 0.005
    straight = np.linspace(env.initial_state[:2], target, 101)
    assert min(env.plant.evaluate_barrier(np.r_[q, np.zeros(6)]) for q in straight) < 0  # the reason for it
    slower = limit_aware_reference(env.plant, env.initial_state, [slow], serial_chain_paths)
    assert slower.duration > reference.duration


def test_planned_moves_keep_the_speed_bound():
    """Where the limit leaves room the ECBF admits fast moves; max_speed keeps the reference's peak speed (checked
    by sampling the reference) within the bound, and refuses a bound that is not a positive number."""
    env = arm(-1.0)
    fast = ExponentialCBF(env.plant, env.plant.barrier, FAST_POLES, margin=0.005)
    unbounded = limit_aware_reference(env.plant, env.initial_state, [fast], serial_chain_paths)
    bounded = limit_aware_reference(env.plant, env.initial_state, [fast], serial_chain_paths, max_speed=4.5)
    speeds = lambda reference: max(np.abs(reference(t)[:, 1]).max()  # noqa: E731
                                   for t in np.linspace(0, reference.duration, 4001))
    assert speeds(unbounded) > 4.5 >= speeds(bounded) > 4.0
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="max_speed"):
            limit_aware_reference(env.plant, env.initial_state, [fast], serial_chain_paths, max_speed=bad)


def test_planning_refuses_a_limit_no_path_clears():
    """Above the shoulder's height every full turn of a link passes below the limit: no path, a clear error, and
    under reference='auto' a warning and the constant target."""
    env = gym.make("ElasticTwoLink-v0", p2y_min=0.2)
    certificate = ExponentialCBF(env.unwrapped.plant, env.unwrapped.plant.barrier, FAST_POLES, margin=0.005)
    with pytest.raises(ReferencePlanningError, match="no candidate path"):
        limit_aware_reference(env.unwrapped.plant, env.unwrapped.initial_state, [certificate], serial_chain_paths)
    controller = ECBFCLFQP(env, poles=FAST_POLES, margin=0.005, backup=None)
    env.reset()
    with pytest.warns(UserWarning, match="tracking the constant target"):
        controller(env.unwrapped.state)
    assert controller.tracked is None


def test_clf_on_the_tracking_error():
    """On the reference (the state whose output and its derivatives are the reference's) the CLF is zero, and the
    row's mu-offset is L_f^r y less y_r^(r); without a reference the row is the paper's."""
    env = gym.make("ElasticTwoLink-v0", p2y_min=-1.0)
    controller = CLFQP(env)
    clf = controller.clf
    x = env.unwrapped.initial_state + np.array([0.1, -0.2, 0.1, -0.2, 0.3, 0.1, 0.2, -0.1])
    plain = clf.row(x)
    etas = [chain(x) for chain in clf.outputs]
    reference = np.array([np.r_[eta, 0.7] for eta, _, _ in etas])
    on = clf.row(x, reference)
    assert on.value == pytest.approx(0.0, abs=1e-9)
    assert on.lie_f_r == pytest.approx(plain.lie_f_r - 0.7)
    assert np.allclose(on.decoupling, plain.decoupling)


def test_reference_argument_checks():
    env = gym.make("ElasticTwoLink-v0")
    with pytest.raises(ValueError, match="reference must be"):
        CLFQP(env, reference="spline")
    with pytest.raises(ValueError, match="candidate paths"):
        CLFQP(gym.make("CartSpring-v0"), reference="limit-aware")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert ECBFCLFQP(gym.make("CartSpring-v0")).reference is None  # auto: no paths on the cart
        assert ECBFCLFQP(env, poles=FAST_POLES).reference == "limit-aware"
    assert CLFQP(env).reference is None  # the paper's CLF-QP by default
