"""Properties of the ECBF quadratic program behind ECBFSafetyWrapper (eq. 38 with eq. 32), over random problems
(hypothesis).

The strategies draw both environments, the action bound, the poles (repeated ones too), one to three barriers
(the environment's own, linear user limits and nonlinear ones), the metric, a margin, states on both sides of the
limits and nominal actions up to three times the bound. With ``backup=None`` the filter is the QP alone; for every
draw:

- the filtered action is finite and within the bounds;
- where the rows can be met within the bounds, it meets them and is the *closest* such action in the filter's
  metric: the KKT conditions hold, with multipliers found by non-negative least squares (scipy.optimize.nnls) and
  the metric written by hand (the identity, or the arm's decoupling matrix k / J_m D(theta)^-1);
- where they cannot, it violates them least: its total normalised violation is the minimum over the box, found as
  a linear program (scipy.optimize.linprog), and ``barrier_slack`` is each row's violation;
- a nominal action that already meets the rows is returned unchanged, bit for bit; filtering twice changes nothing.

The share of draws that the filter passed, corrected and found infeasible is recorded (hypothesis ``event``) and
asserted, so the properties cannot pass without reaching the corrections; the same checks catch two deliberately
broken filters (one that passes the nominal through, one that filters full force instead of the nominal). The same
seed gives the same trajectory through the wrapper.

With the certificate (``backup="auto"``), runs of held actions within the bounds from certified starts near the
limit keep B >= 0 at every control instant; the bare ECBF on the same runs breaks the limit on some of them, and
that is asserted too.
"""

from __future__ import annotations

import collections
import functools
import warnings

import gymnasium as gym
import numpy as np
import pytest
import sympy
from hypothesis import HealthCheck, Phase, assume, event, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, nnls

import safe_envs  # noqa: F401
from agents import rollout
from wrappers import ECBFSafetyWrapper, SafetyFilter

# derandomize: CI draws the same examples every run (no flaky red from a new draw); a failure found once is pinned
# with @example.
PROPERTY = settings(max_examples=50, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])

# Barriers by hand, each with its relative degree counted by hand (force on cart 1; torques on the motors):
# cart k's position has relative degree 2k; every function of the arm's link angles has relative degree 4.
BARRIERS = {
    "CartSpring-v0": {
        "x3 <= limit (own)": (None, 6),
        "x1 <= 1.5": (lambda x: 1.5 - x[0], 2),
        "x2 <= 2.2": (lambda x: 2.2 - x[1], 4),
        "spring 1 stretch^2 <= 0.64": (lambda x: 0.64 - (x[1] - x[0]) ** 2, 2),
    },
    "ElasticTwoLink-v0": {
        "p2y >= limit (own)": (None, 4),
        "elbow^2 <= 4": (lambda x: 4.0 - x[1] ** 2, 4),
        "p2x <= 1.2": (lambda x: 1.2 - sympy.sin(x[0]) - sympy.sin(x[0] + x[1]), 4),
    },
}
BOUND_NAME = {"CartSpring-v0": "max_force", "ElasticTwoLink-v0": "max_torque"}
DEFAULT_BOUND = {"CartSpring-v0": 5.0, "ElasticTwoLink-v0": 600.0}
OUTCOMES = collections.Counter()  # what the filter did over the property draws: the last test reads it


def arm_decoupling_matrix(x, stiffness=100.0, motor_inertia=0.1):
    """L_g L_f^3 theta of the arm by hand: theta'''' = ... + D(theta)^-1 k theta_m'' and J_m theta_m'' = ... + tau,
    so A = k / J_m D^-1, with D for the default uniform rods (m = l = 1, c = 1/2, I = 1/12)."""
    cos2 = np.cos(x[1])
    inertia = np.array([[5 / 3 + cos2, 1 / 3 + cos2 / 2], [1 / 3 + cos2 / 2, 1 / 3]])
    return stiffness / motor_inertia * np.linalg.inv(inertia)


@functools.lru_cache(maxsize=None)
def make_filter(env_id, barrier_names, poles, bound, metric, margin) -> ECBFSafetyWrapper:
    """The bare ECBF filter (backup=None: the QP's own answer) for one drawn problem; the Lie derivatives compile
    once per barrier and process, so a new filter costs milliseconds."""
    barriers = [BARRIERS[env_id][name][0] for name in barrier_names]
    env = gym.make(env_id, **{BOUND_NAME[env_id]: bound})
    return ECBFSafetyWrapper(env, barrier=barriers, poles=[list(p) for p in poles], margin=margin, metric=metric,
                             backup=None, on_corollary2_failure="ignore")


def pole_sets(relative_degree):
    """r poles [1/s]: distinct, or repeated (one value r times), from slow to the arm's fast ones."""
    slowest = st.floats(0.2, 10.0)
    ratios = st.lists(st.floats(1.01, 2.0), min_size=relative_degree - 1, max_size=relative_degree - 1)
    distinct = st.tuples(slowest, ratios).map(lambda drawn: drawn[0] * np.cumprod([1.0, *drawn[1]]))
    repeated = slowest.map(lambda value: [value] * relative_degree)
    return st.one_of(distinct, repeated).map(lambda rates: tuple(-float(value) for value in rates))


@st.composite
def problems(draw):
    """(filter, state, nominal action) over both environments."""
    env_id = draw(st.sampled_from(sorted(BARRIERS)))
    names = draw(st.lists(st.sampled_from(sorted(BARRIERS[env_id])), min_size=1, max_size=3, unique=True))
    poles = tuple(draw(pole_sets(BARRIERS[env_id][name][1])) for name in names)
    bound = draw(st.sampled_from([0.2, 1.0, 5.0, 20.0])) * DEFAULT_BOUND[env_id] / 5.0
    metric = draw(st.sampled_from(["input", "output"]))
    margin = draw(st.sampled_from([0.0, 0.01]))
    safe = make_filter(env_id, tuple(names), poles, bound, metric, margin)
    if env_id == "CartSpring-v0":  # the limit at 3 m: states from well inside to beyond it
        positions = [draw(st.floats(-1.0, 3.4)) for _ in range(3)]
        speeds = [draw(st.floats(-2.0, 2.0)) for _ in range(3)]
        x = np.array(positions + speeds)
    else:  # the limit at p2y = -1 m; any pose, motors within 0.5 rad of their links
        links = [draw(st.floats(-np.pi, np.pi)) for _ in range(2)]
        motors = [angle + draw(st.floats(-0.5, 0.5)) for angle in links]
        speeds = [draw(st.floats(-6.0, 6.0)) for _ in range(4)]
        x = np.array(links + motors + speeds)
    nominal = np.array([draw(st.floats(-3.0 * bound, 3.0 * bound)) for _ in range(safe.action_space.shape[0])])
    return safe, x, nominal


def at_state(safe, x):
    safe.reset(options={"state": x})
    return safe


def rows_at(safe, x):
    """The ECBF rows a u >= b at x, as the filter's certificates give them (with the margin)."""
    rows = [certificate.row(x) for certificate in safe.certificates]
    a = np.array([row.a for row in rows])
    b = np.array([row.b for row in rows])
    return a, b


def metric_at(safe, x):
    if safe.metric == "input":
        return np.eye(safe.action_space.shape[0])
    if safe.action_space.shape[0] == 1:
        return np.ones((1, 1))  # one input: every metric has the input metric's minimiser
    return arm_decoupling_matrix(x)


def unit_rows(a, b):
    """The rows scaled to unit |a|, rows with no input direction left out."""
    norms = np.linalg.norm(a, axis=1)
    keep = norms > 1e-12
    return a[keep] / norms[keep, None], b[keep] / norms[keep]


def assert_kkt(safe, x, nominal, u, tolerance=1e-6):
    """u minimises ||M (u - nominal)||^2 over {a u >= b, low <= u <= high}: a convex QP, so the KKT conditions at u
    (stationarity with non-negative multipliers on the active constraints) are necessary and sufficient."""
    low, high = safe.action_space.low.astype(float), safe.action_space.high.astype(float)
    a, b = unit_rows(*rows_at(safe, x))
    metric = metric_at(safe, x)
    hessian = 2.0 * metric.T @ metric
    gradient = hessian @ (u - nominal)
    # The gradient's own size: the Hessian times the actions' (the arm's metric has entries of 1e4)
    scale = np.abs(hessian).max() * max(1.0, np.abs(nominal).max(), np.abs(u).max())
    width = high - low
    active = [row for row, value in zip(a, b) if row @ u - value <= 1e-7 * max(1.0, abs(value))]
    active += [np.eye(len(u))[j] for j in range(len(u)) if u[j] - low[j] <= 1e-9 * width[j]]
    active += [-np.eye(len(u))[j] for j in range(len(u)) if high[j] - u[j] <= 1e-9 * width[j]]
    if not active:
        assert np.abs(gradient).max() <= tolerance * scale, f"an interior u = {u} must be the nominal {nominal}"
        return
    multipliers, residual = nnls(np.array(active).T, gradient)
    assert residual <= tolerance * scale, (
        f"u = {u} is not the closest feasible action to {nominal}: stationarity residual {residual:.3g} "
        f"(gradient {gradient}, active constraints {active})")


def least_violation(safe, x):
    """min over the box of the summed normalised violations, sum_i max(b_i - a_i u, 0), as a linear program."""
    a, b = unit_rows(*rows_at(safe, x))
    m, k = a.shape[1], a.shape[0]
    # variables (u, s): minimise sum s subject to a u + s >= b, s >= 0, low <= u <= high
    cost = np.concatenate([np.zeros(m), np.ones(k)])
    bounds = [(lo, hi) for lo, hi in zip(safe.action_space.low, safe.action_space.high)] + [(0, None)] * k
    result = linprog(cost, A_ub=-np.hstack([a, np.eye(k)]), b_ub=-b, bounds=bounds, method="highs")
    assert result.status == 0
    return result.fun


def violation(safe, x, u):
    a, b = unit_rows(*rows_at(safe, x))
    return float(np.maximum(b - a @ u, 0.0).sum())


def check_closest_or_least_violating(problem):
    """The first property's checks, for one drawn problem; returns what the filter did."""
    safe, x, nominal = problem
    at_state(safe, x)
    u, report = safe.filter(nominal)
    low, high = safe.action_space.low, safe.action_space.high
    assert np.all(np.isfinite(u)) and np.all(u >= low) and np.all(u <= high)
    raw_a, raw_b = rows_at(safe, x)
    np.testing.assert_allclose(report["barrier_slack"], np.maximum(raw_b - raw_a @ u, 0.0) * (not report["feasible"]),
                               rtol=1e-9, atol=1e-12)
    minimum = least_violation(safe, x)
    # A row with no input direction at x (L_g L_f^{r-1} B = 0, e.g. the spring's stretch^2 at zero stretch) holds or
    # fails whatever the input: it is left out of the normalised rows and decides feasibility alone.
    inert_failing = bool(np.any((np.linalg.norm(raw_a, axis=1) <= 1e-12) & (raw_b > 0)))
    if report["feasible"]:
        outcome = "corrected" if report["intervened"] else "passed"
        assert minimum <= 1e-7 * max(1.0, np.abs(raw_b).max()), "the QP said feasible where no action meets the rows"
        assert violation(safe, x, u) <= 1e-7 * max(1.0, np.abs(raw_b).max()), "a feasible answer violates a row"
        assert_kkt(safe, x, nominal, u)
    else:
        outcome = "infeasible"
        assert minimum > 0 or inert_failing, "the QP said infeasible where an action meets every row"
        assert violation(safe, x, u) <= minimum + 1e-6 * max(1.0, minimum), "not the least-violating action"
    return outcome


@PROPERTY
@given(problem=problems())
@pytest.mark.slow
def test_the_filtered_action_is_the_closest_safe_one_or_the_least_violating(problem):
    outcome = check_closest_or_least_violating(problem)
    OUTCOMES[outcome] += 1
    event(outcome)


@PROPERTY
@given(problem=problems())
@pytest.mark.slow
def test_a_safe_nominal_action_is_returned_unchanged_and_filtering_is_idempotent(problem):
    safe, x, nominal = problem
    at_state(safe, x)
    low, high = safe.action_space.low, safe.action_space.high
    a, b = rows_at(safe, x)
    if np.all(nominal >= low) and np.all(nominal <= high) and np.all(a @ nominal >= b):
        u, report = safe.filter(nominal)
        assert np.array_equal(u, nominal) and not report["intervened"] and report["feasible"]
        event("nominal safe")
        return
    u, report = safe.filter(nominal)
    again, second = safe.filter(u)
    assert second["feasible"] == report["feasible"]
    if report["feasible"]:
        np.testing.assert_allclose(again, u, rtol=1e-7, atol=1e-9 * float(high.max()))
    else:
        # Where the least violation is reached on a whole face of the box, the tie is broken by the cost, a term
        # some 1e6 times below the exact penalty's: piqp resolves it to about 1e-4 of the bound.
        assert violation(safe, x, again) <= violation(safe, x, u) + 1e-9 * max(1.0, violation(safe, x, u))
        np.testing.assert_allclose(again, u, atol=1e-4 * float(high.max()))
    event("corrected twice" if report["feasible"] else "infeasible twice")


# Pinned from a hypothesis draw: piqp meets the second row to 1.8e-15, which must not be reported as a slack.
@example(force=6.0)
@settings(max_examples=20, deadline=None, derandomize=True)
@given(force=st.floats(-20.0, 20.0))
def test_two_rows_at_rest_meet_both_rows_to_rounding(force):
    safe = make_filter("CartSpring-v0", ("x3 <= limit (own)", "x1 <= 1.5"),
                       ((-1.2, -1.32, -1.44, -1.56, -1.68, -1.8), (-2.0, -2.5)), 5.0, "input", 0.0)
    at_state(safe, np.zeros(6))
    u, report = safe.filter(np.array([force]))
    assert report["feasible"] and np.all(report["barrier_slack"] == 0)
    assert_kkt(safe, np.zeros(6), np.array([force]), u)


@settings(max_examples=2, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_same_seed_same_trajectory(seed):
    """A seeded random policy through the certified wrapper, twice: identical states, actions and reports."""
    trajectories = []
    for _ in range(2):
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=1.0), poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
        safe.action_space.seed(seed)
        trajectories.append(rollout(safe, lambda obs, safe=safe: 3.0 * safe.action_space.sample(), seed=seed))
    first, second = trajectories
    np.testing.assert_array_equal(first.states, second.states)
    np.testing.assert_array_equal(first.actions, second.actions)
    np.testing.assert_array_equal(first.feasible, second.feasible)


@pytest.mark.slow
def test_the_properties_reach_corrections_and_infeasible_rows():
    """The draws above must put the filter to work: a property that only ever sees safe nominal actions proves
    nothing about the corrections. (Run alone, this test draws the examples itself.)"""
    if not OUTCOMES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            test_the_filtered_action_is_the_closest_safe_one_or_the_least_violating()
    total = sum(OUTCOMES.values())
    shares = {outcome: OUTCOMES[outcome] / total for outcome in ("passed", "corrected", "infeasible")}
    print(f"over {total} draws: " + ", ".join(f"{name} {share:.0%}" for name, share in shares.items()))
    assert shares["corrected"] >= 0.1 and shares["infeasible"] >= 0.05 and shares["passed"] >= 0.05, shares


@pytest.mark.parametrize("breakage, caught_by", [("passes the nominal through", "violates a row"),
                                                   ("brakes at full force when it corrects", "not the closest")])
def test_the_properties_catch_a_broken_filter(breakage, caught_by, monkeypatch):
    """The negative control of the properties above: the same checks on a deliberately broken filter fail."""
    original = SafetyFilter.propose_one  # the QP's answer, which filter() and propose() both take

    def broken(self, state, action):
        u, _, report = original(self, state, action)  # no action wrappers here: the action is the plant's input
        if breakage == "passes the nominal through":
            u = np.clip(np.asarray(action, float), self.u_min, self.u_max)
        elif report["intervened"] and report["feasible"]:
            # Full force along the rows, itself filtered: an action that meets every row, but not the closest.
            a, _ = rows_at(self, state)
            full_force = np.where(a.sum(axis=0) >= 0, self.u_max, self.u_min).astype(float)
            u, _, _ = original(self, state, full_force)
        # The broken filter reports as the real one does (feasible where the rows can be met, the slack of its own
        # action otherwise), so only the properties of its action can catch it.
        a, b = rows_at(self, state)
        slack = np.zeros(len(b)) if report["feasible"] else np.maximum(b - a @ u, 0.0)
        report.update(u_safe=u.copy(), plant_input=u.copy(), barrier_slack=slack,
                      intervened=not np.array_equal(u, action))
        return u, u, report

    monkeypatch.setattr(SafetyFilter, "propose_one", broken)

    @settings(max_examples=30, deadline=None, derandomize=True, phases=[Phase.generate])
    @given(problem=problems())
    def check(problem):
        check_closest_or_least_violating(problem)

    with pytest.raises(AssertionError, match=caught_by):
        check()


# ---------------------------------------------------------------------------------------------------------------
# The certified filter along adversarial runs: held actions from certified starts near the limit.

RUN_OUTCOMES = collections.Counter()  # how the bare ECBF fared on the same runs: the negative control


@st.composite
def adversarial_runs(draw):
    """(environment id, certified-looking start, piecewise-constant actions within the bounds)."""
    env_id = draw(st.sampled_from(["CartSpring-v0", "ElasticTwoLink-v0"]))
    if env_id == "CartSpring-v0":  # limit x3 <= 3.15 m; starts up to 0.6 m short of it, moving up to 0.6 m/s
        x3 = draw(st.floats(2.5, 3.1))
        x = np.array([x3 - draw(st.floats(0.0, 1.0)), x3 - draw(st.floats(0.0, 0.5)), x3]
                     + [draw(st.floats(-0.6, 0.6)) for _ in range(3)])
        bound, steps = 5.0, 600  # 3 s
    else:  # limit p2y >= -1 m; any pose, the motors on the links, the links slow
        links = [draw(st.floats(-np.pi, np.pi)) for _ in range(2)]
        x = np.array(links + links + [draw(st.floats(-1.0, 1.0)) for _ in range(2)] + [0.0, 0.0])
        bound, steps = 600.0, 700  # 0.35 s
    holds = draw(st.lists(st.tuples(st.floats(-bound, bound), st.floats(-bound, bound), st.integers(1, steps)),
                          min_size=1, max_size=6))
    actions = np.concatenate([np.tile([first, second][: 1 if env_id == "CartSpring-v0" else 2], (hold, 1))
                              for first, second, hold in holds])
    return env_id, x, np.resize(actions, (steps, actions.shape[1]))


@functools.lru_cache(maxsize=None)
def certified_filter(env_id, backup):
    poles = [-1.2, -1.32, -1.44, -1.56, -1.68, -1.8] if env_id == "CartSpring-v0" else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ECBFSafetyWrapper(gym.make(env_id), poles=poles, backup=backup, on_corollary2_failure="ignore")


def lowest_barrier(safe, x, actions):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe.reset(options={"state": x})
    lowest = np.inf
    for action in actions:
        *_, info = safe.step(action)
        lowest = min(lowest, info["barrier"])
    return lowest


@settings(max_examples=16, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.filter_too_much])
@given(run=adversarial_runs())
@pytest.mark.slow
def test_from_a_certified_start_no_held_action_sequence_breaks_the_limit(run):
    """Whatever the actions within the bounds, from a certified start the certified filter keeps B >= 0 at every
    control instant; the bare ECBF (backup=None) on the same runs is counted, and the next test asserts it breaks."""
    env_id, x, actions = run
    safe = certified_filter(env_id, "auto")
    assume(safe.certified(x))
    assert lowest_barrier(safe, x, actions) >= 0.0
    outcome = "breached" if lowest_barrier(certified_filter(env_id, None), x, actions) < 0 else "held"
    RUN_OUTCOMES[outcome] += 1
    event(f"{env_id}: the bare ECBF {outcome}")


@pytest.mark.slow
def test_the_bare_ecbf_breaks_on_some_of_those_runs():
    if not RUN_OUTCOMES:
        test_from_a_certified_start_no_held_action_sequence_breaks_the_limit()
    print(dict(RUN_OUTCOMES))
    assert RUN_OUTCOMES["breached"] >= 2, dict(RUN_OUTCOMES)
