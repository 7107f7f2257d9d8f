"""Properties of ECBFSafetyWrapper.filter over random states and nominal actions (hypothesis).

For states where Corollary 2 holds (every y_i >= 0, eqs. 39-41) and any nominal action:
- whenever the QP is feasible, the filtered action meets every ECBF row (eq. 38) and stays within the bounds;
- a nominal action that already does is returned unchanged, bit for bit;
- filtering the filtered action changes nothing (idempotence);
and the same seed gives the same trajectory through the wrapper.
"""

import functools
import warnings

import gymnasium as gym
import numpy as np
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import safe_envs  # noqa: F401
from agents import rollout
from wrappers import ECBFSafetyWrapper

PAPER_POLES = (-0.12 * np.arange(10, 16)).tolist()
# derandomize: CI draws the same 80 examples every run (no flaky red from a new draw); the examples still cover
# the space, and a failure found once is pinned with @example.
FAST = settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.filter_too_much])

# Filter settings under test: the environment's barrier alone, and with a cart-1 limit x1 <= 1 (two rows).
CONFIGURATIONS = {
    "one barrier": {"poles": PAPER_POLES},
    "two barriers": {"barrier": [None, lambda x: 1.0 - x[0]], "poles": [PAPER_POLES, [-2.0, -2.5]]},
}


@functools.lru_cache(maxsize=None)
def wrapper(configuration: str) -> ECBFSafetyWrapper:
    """One wrapper per configuration, reused across examples (the Lie derivatives compile once)."""
    return ECBFSafetyWrapper(gym.make("CartSpring-v0"), on_corollary2_failure="raise", **CONFIGURATIONS[configuration])


positions = st.floats(-1.0, 3.1, allow_nan=False)
speeds = st.floats(-0.4, 0.4, allow_nan=False)
states = st.tuples(positions, positions, positions, speeds, speeds, speeds).map(np.array)
forces = st.floats(-20.0, 20.0, allow_nan=False)  # [N]; beyond the 5 N bound too


def at_state(configuration: str, x: np.ndarray) -> ECBFSafetyWrapper:
    """The wrapper with its environment set to ``x``, a state where Corollary 2 holds for every barrier."""
    safe = wrapper(configuration)
    assume(all(not certificate.corollary2_failures(x) for certificate in safe.certificates))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no Corollary 2 warning expected from these states
        safe.reset(options={"state": x})
    return safe


def rows_hold(safe, u, tolerance=1e-7) -> bool:
    x = safe.unwrapped.state
    rows = [certificate.row(x) for certificate in safe.certificates]
    return all(row.a @ u >= row.b - tolerance * max(1.0, abs(row.b), float(np.abs(row.a).sum())) for row in rows)


@FAST
@given(configuration=st.sampled_from(list(CONFIGURATIONS)), x=states, force=forces)
# Found by hypothesis in CI: piqp meets the second row to 1.8e-15, which was once reported as a slack.
@example(configuration="two barriers", x=np.zeros(6), force=6.0)
def test_feasible_filtered_action_meets_every_row_within_bounds(configuration, x, force):
    safe = at_state(configuration, x)
    u_safe, report = safe.filter(np.array([force]))
    assert np.all(np.isfinite(u_safe))
    assert np.all(u_safe >= safe.action_space.low) and np.all(u_safe <= safe.action_space.high)
    if report["feasible"]:
        assert rows_hold(safe, u_safe)
        assert np.all(report["barrier_slack"] == 0)
    else:
        assert report["intervened"] and np.any(report["barrier_slack"] > 0)


@FAST
@given(configuration=st.sampled_from(list(CONFIGURATIONS)), x=states, force=st.floats(-5.0, 5.0))
def test_safe_nominal_action_is_returned_unchanged(configuration, x, force):
    safe = at_state(configuration, x)
    nominal = np.array([force])
    assume(rows_hold(safe, nominal, tolerance=0.0))
    u_safe, report = safe.filter(nominal)
    assert u_safe[0] == nominal[0] and not report["intervened"] and report["feasible"]


@FAST
@given(configuration=st.sampled_from(list(CONFIGURATIONS)), x=states, force=forces)
def test_filtering_is_idempotent(configuration, x, force):
    safe = at_state(configuration, x)
    u_safe, report = safe.filter(np.array([force]))
    again, second = safe.filter(u_safe)
    np.testing.assert_allclose(again, u_safe, atol=1e-9)
    assert second["feasible"] == report["feasible"]
    if report["feasible"]:
        assert not second["intervened"] or np.allclose(again, u_safe, atol=1e-9)


@settings(max_examples=8, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_same_seed_same_trajectory(seed):
    """A seeded random policy through the wrapper, twice: identical states, actions and reports."""
    trajectories = []
    for _ in range(2):
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=1.0), poles=PAPER_POLES)
        safe.action_space.seed(seed)
        trajectories.append(rollout(safe, lambda obs, safe=safe: 3.0 * safe.action_space.sample(), seed=seed))
    first, second = trajectories
    np.testing.assert_array_equal(first.states, second.states)
    np.testing.assert_array_equal(first.actions, second.actions)
    np.testing.assert_array_equal(first.feasible, second.feasible)
