"""The paper's CLF-QP (eq. 13) and ECBF-CLF-QP (eq. 42) on CartSpring-v0, against Fig. 3 and a second derivation."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

import safe_envs  # noqa: F401
from agents import CLFQP, ECBFCLFQP, rollout
from safe_envs.paper import CART_SPRING_POLES
from wrappers import Corollary2Warning


def independent_clf_qp(env, decay_rate=0.206, weight=1e6):
    """The CLF-QP in closed form, from the matrices of eq. (46) and scipy's Riccati solver.

    With one input and one relaxed row, min mu^2 + p d^2 s.t. psi0 + psi1 mu <= d has the solution
    mu = -p psi0 psi1 / (1 + p psi1^2) when psi0 > 0, else mu = 0 (eq. 13-14).
    """
    base = env.unwrapped
    a, b = base.plant.linear_matrices()
    c = np.zeros(6)
    c[2] = 1.0
    f, g = np.eye(6, k=1), np.eye(6)[:, [5]]
    p = scipy.linalg.solve_continuous_are(f, g, np.eye(6), np.eye(1))
    powers = [np.linalg.matrix_power(a, k) for k in range(7)]
    decoupling = float(c @ powers[5] @ b[:, 0])

    def policy(x):
        eta = np.array([c @ powers[k] @ x for k in range(6)])
        eta[0] -= base.params.x3_target
        psi0 = eta @ (f.T @ p + p @ f) @ eta + decay_rate * eta @ p @ eta
        psi1 = float((2 * eta @ p @ g)[0])
        mu = -weight * psi0 * psi1 / (1 + weight * psi1**2) if psi0 > 0 else 0.0
        return np.array([(mu - c @ powers[6] @ x) / decoupling])

    return policy


def test_clf_qp_matches_closed_form_along_its_trajectory():
    env = gym.make("CartSpring-v0", horizon=10.0)
    controller, reference = CLFQP(env), independent_clf_qp(env)
    trajectory = rollout(env, controller)
    expected = np.array([reference(x) for x in trajectory.states[:-1]])
    np.testing.assert_allclose(trajectory.actions, expected, atol=1e-6)


@pytest.fixture(scope="module")
def clf_qp_run():
    """The CLF-QP alone on the default CartSpring-v0 (the limit does not enter it): Fig. 3's overshoot."""
    env = gym.make("CartSpring-v0")
    return rollout(env, CLFQP(env))


@pytest.mark.slow
def test_clf_qp_overshoots_like_fig3(clf_qp_run):
    """The paper: max x3 = 3.27 m > 3.15 (the reference set gives 3.271), peak force about 1.35 N."""
    assert clf_qp_run.states[:, 2].max() == pytest.approx(3.271, abs=0.002)
    assert np.abs(clf_qp_run.actions).max() == pytest.approx(1.35, abs=0.02)
    assert clf_qp_run.violations > 0


PAPER_POLES = list(CART_SPRING_POLES)


@pytest.mark.parametrize("x3_max", [2.9, 3.0, 3.05, 3.1, 3.15, 3.25])
@pytest.mark.slow
def test_ecbf_clf_qp_holds_every_limit(x3_max, clf_qp_run):
    """Every limit below the CLF-QP's 3.27 m peak, which the CLF-QP alone (the negative control) passes."""
    assert clf_qp_run.states[:, 2].max() > x3_max
    env = gym.make("CartSpring-v0", x3_max=x3_max)
    trajectory = rollout(env, ECBFCLFQP(env, poles=PAPER_POLES))
    assert trajectory.violations == 0
    assert trajectory.states[:, 2].max() <= x3_max
    assert trajectory.feasible.all()
    if x3_max > 3.0:  # settles at x3d when the limit leaves room
        assert abs(trajectory.states[-1, 2] - 3.0) < 0.03


@pytest.mark.slow
def test_ecbf_clf_qp_reference_figures():
    """REPRODUCTION.md's reference: peak x3 3.008 m at x3_max = 3.15, 2.962 m at 3.00; peak force about 1.7 N."""
    peaks, forces, trajectory_final = {}, {}, {}
    for x3_max in (3.0, 3.15):
        env = gym.make("CartSpring-v0", x3_max=x3_max)
        trajectory = rollout(env, ECBFCLFQP(env, poles=PAPER_POLES))
        peaks[x3_max], forces[x3_max] = trajectory.states[:, 2].max(), np.abs(trajectory.actions).max()
        trajectory_final[x3_max] = trajectory.states[-1, 2]
    assert peaks[3.15] == pytest.approx(3.008, abs=0.003)
    assert trajectory_final[3.15] == pytest.approx(3.0, abs=0.002)
    assert peaks[3.0] == pytest.approx(2.962, abs=0.005)
    # Fig. 3's message: with fixed poles the peak force barely changes with the limit.
    assert forces[3.15] == pytest.approx(1.7, abs=0.05) and forces[3.0] == pytest.approx(forces[3.15], rel=0.05)


@pytest.mark.parametrize(
    "x0",
    [np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]), np.array([-1.0, 0.5, 2.0, 0.3, 0.1, 0.2]), np.zeros(6)],
)
@pytest.mark.slow
def test_ecbf_clf_qp_from_other_starts_and_masses(x0):
    """From each start the CLF-QP alone overshoots the limit (peaks 3.18, 3.49 and 3.27 m); the ECBF-CLF-QP not."""
    env = gym.make("CartSpring-v0", masses=(1.0, 2.0, 0.5), stiffness=(2.0, 1.0), max_force=50.0)
    controller = ECBFCLFQP(env, poles=(-0.2 * np.arange(10, 16)).tolist(), on_corollary2_failure="raise")
    trajectory = rollout(env, controller, options={"state": x0})
    assert trajectory.violations == 0
    assert trajectory.feasible.all()
    assert rollout(env, CLFQP(env), options={"state": x0}).violations > 0


def test_ecbf_clf_qp_warns_on_corollary2_failure():
    env = gym.make("CartSpring-v0", horizon=0.1)
    controller = ECBFCLFQP(env, poles=PAPER_POLES)
    with pytest.warns(Corollary2Warning, match="y_1"):
        rollout(env, controller, options={"state": np.array([0.0, 0.0, 3.0, 0.0, 0.0, 2.0])})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rollout(env, controller)  # reset() re-arms the check; at rest it holds


def test_controllers_report_their_qp():
    env = gym.make("CartSpring-v0", x3_max=3.15)
    controller = ECBFCLFQP(env, poles=PAPER_POLES)
    obs, _ = env.reset()
    action = controller(obs)
    assert action.shape == (1,) and controller.last_result.feasible
    assert controller.last_value > 0
    with pytest.raises(ValueError, match=r"obs must have shape \(6,\)"):
        controller(np.zeros(3))


@pytest.mark.slow
def test_clf_settings_are_arguments():
    env = gym.make("CartSpring-v0")
    assert CLFQP(env).clf.decay_rate == 0.206
    slow = CLFQP(env, decay_rate=0.05)
    assert slow.clf.decay_rate == 0.05
    slow_trajectory = rollout(env, slow)
    # The rate is honoured: the closed form with lambda = 0.05 gives the same inputs.
    reference = independent_clf_qp(env, decay_rate=0.05)
    expected = np.array([reference(x) for x in slow_trajectory.states[:200]])
    np.testing.assert_allclose(slow_trajectory.actions[:200], expected, atol=1e-6)
