"""Pole choice (Corollary 2 at a state or over a box) and the pre-run feasibility check against the action bounds."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents import rollout
from safe_envs.paper import CART_SPRING_POLES
from wrappers import DefaultPolesWarning, ECBFSafetyWrapper, ExponentialCBF
from wrappers.pole_choice import PoleChoiceError, box_states, choose_poles, feasibility_report, pole_shape

PAPER_POLES = list(CART_SPRING_POLES)
LOWS = [-0.5, -0.5, -0.5, -0.3, -0.3, -0.3]  # [m, m, m, m/s, m/s, m/s]
HIGHS = [2.5, 2.8, 3.0, 0.3, 0.3, 0.3]


@pytest.fixture(scope="module")
def plant():
    return gym.make("CartSpring-v0").unwrapped.plant


@pytest.fixture(scope="module")
def certificate_for(plant):
    return lambda poles: ExponentialCBF(plant, plant.barrier, poles)


def test_at_rest_the_slowest_poles(certificate_for):
    choice = choose_poles(certificate_for, 6, np.zeros(6))
    np.testing.assert_allclose(choice.poles, -pole_shape(6))
    assert choice.scale == choice.smallest_scale == 1.0 and choice.n_states == 1


def test_rushing_at_the_limit_needs_faster_poles_and_says_how_fast(certificate_for):
    x0 = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.5])
    choice = choose_poles(certificate_for, 6, x0)
    assert choice.scale == 4.0 and 2.0 < choice.smallest_scale <= 4.0
    assert not certificate_for(choice.poles).corollary2_failures(x0)
    assert not certificate_for((-choice.smallest_scale * pole_shape(6)).tolist()).corollary2_failures(x0)
    assert certificate_for((-0.99 * choice.smallest_scale * pole_shape(6)).tolist()).corollary2_failures(x0)
    assert f"from {choice.smallest_scale:.4g}" in str(choice)


def test_box_of_initial_states(certificate_for):
    choice = choose_poles(certificate_for, 6, box=(LOWS, HIGHS))
    states = box_states(LOWS, HIGHS)
    assert choice.n_states == len(states) == 1 + 2**6 + 256
    certificate = certificate_for(choice.poles)
    assert all(not certificate.corollary2_failures(x) for x in states)
    assert certificate_for((-0.5 * choice.scale * pole_shape(6)).tolist()).corollary2_failures(np.array(HIGHS))


def test_no_poles_work_outside_the_safe_set(certificate_for):
    with pytest.raises(PoleChoiceError, match=r"no poles .* s in \[1, 1024\].*outside the safe set"):
        choose_poles(certificate_for, 6, np.array([0.0, 0.0, 3.2, 0.0, 0.0, 0.0]))
    with pytest.raises(PoleChoiceError, match=r"s in \[1, 2\]"):
        choose_poles(certificate_for, 6, np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.5]), scales=[1.0, 2.0])


def test_bad_arguments(certificate_for):
    with pytest.raises(ValueError, match="either states .* or box"):
        choose_poles(certificate_for, 6, np.zeros(6), box=(LOWS, HIGHS))
    with pytest.raises(ValueError, match="lows must not exceed highs"):
        box_states(HIGHS, LOWS)
    with pytest.raises(ValueError, match="scales must be positive"):
        choose_poles(certificate_for, 6, np.zeros(6), scales=[0.0, 1.0])


@pytest.mark.parametrize("max_force", [1000.0, 10000.0])
def test_wrapper_chooses_poles_over_a_box_and_the_report_names_the_bound_they_need(max_force):
    """Poles fast enough for the box's worst corner brake hard: 1000 N is not enough from its corners, 10 kN is
    (2.5 kN peak); the feasibility report says so before the run."""
    env = gym.make("CartSpring-v0", max_force=max_force, horizon=10.0)
    with pytest.warns(DefaultPolesWarning, match=r"using \[-8.0, .*321 states"):
        safe = ECBFSafetyWrapper(env, initial_box=(LOWS, HIGHS), on_corollary2_failure="raise", backup=None)
    report = safe.feasibility_report(LOWS, HIGHS)
    assert report.n_safe == report.n_sampled  # Corollary 2 holds over the whole box
    violations = sum(rollout(safe, lambda obs: np.array([1.0]), options={"state": np.array(x0)}).violations
                     for x0 in (LOWS, HIGHS))
    assert (report.n_infeasible == 0) == (max_force == 10000.0) == (violations == 0)


def test_wrapper_without_valid_default_poles_raises_at_construction():
    env = gym.make("CartSpring-v0")
    env.reset(options={"state": np.array([0.0, 0.0, 3.2, 0.0, 0.0, 0.0])})
    with pytest.raises(PoleChoiceError, match="environment's barrier"):
        ECBFSafetyWrapper(env)


def test_feasibility_report_sees_the_bound_the_ecbf_ignores():
    """The paper's poles within 5 N: infeasible in a fifth of the safe box; within 1000 N never."""
    tight = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=PAPER_POLES).feasibility_report(LOWS, HIGHS)
    wide = ECBFSafetyWrapper(gym.make("CartSpring-v0", max_force=1000.0), poles=PAPER_POLES)
    wide_report = wide.feasibility_report(LOWS, HIGHS)
    assert tight.n_sampled == wide_report.n_sampled == 1 + 64 + 1000
    assert tight.n_safe == wide_report.n_safe > 0
    assert 0.1 < tight.fraction_infeasible < 0.4 and tight.worst_violation > 0
    assert tight.fraction_infeasible == tight.n_infeasible / tight.n_safe
    assert wide_report.n_infeasible == 0 and wide_report.worst_state is None
    # the worst state is one where the least-violating input is full braking and still short
    certificate = wide.certificates[0]
    row = certificate.row(tight.worst_state)
    assert row.a @ np.array([-5.0]) < row.b
    assert "infeasible within the bounds" in str(tight)


def test_feasibility_report_of_several_barriers(plant):
    certificates = [ExponentialCBF(plant, plant.barrier, PAPER_POLES),
                    ExponentialCBF(plant, 1.0 - plant.state_symbols[0], [-2.0, -2.5], name="cart 1")]
    states = np.array([[0.0] * 6, [0.5, 0.0, 0.0, 0.5, 0.0, 0.0], [0.5, 2.8, 3.0, 0.0, 0.3, 0.3]])
    report = feasibility_report(certificates, [-5.0], [5.0], states)
    assert report.n_sampled == 3 and report.n_safe == 2 and report.n_infeasible == 0
