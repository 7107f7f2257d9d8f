"""SafetyQP checked against scipy (SLSQP, linprog), the KKT conditions and closed forms."""

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

from wrappers import QPResult, SafetyQP

SEED = 1234


def random_instance(m, n_hard, n_soft, bounded, seed):
    """A random QP whose hard rows are feasible within the bounds, with a target that usually violates them."""
    rng = np.random.default_rng(seed)
    if bounded:
        u_min = -rng.uniform(0.5, 2.0, m)
        u_max = rng.uniform(0.5, 2.0, m)
    else:
        u_min, u_max = np.full(m, -np.inf), np.full(m, np.inf)
    inside = u_min + rng.uniform(0.2, 0.8, m) * (u_max - u_min) if bounded else rng.normal(size=m)
    hard_a = rng.normal(size=(n_hard, m)) * rng.uniform(0.1, 10.0, (n_hard, 1))
    hard_b = hard_a @ inside - rng.uniform(0.0, 0.3, n_hard)
    soft_a = rng.normal(size=(n_soft, m))
    soft_b = soft_a @ inside + rng.uniform(0.5, 2.0, n_soft)
    weights = rng.uniform(1.0, 100.0, n_soft)
    k = m + int(rng.integers(0, 2))
    cost_matrix = rng.normal(size=(k, m)) + 2.0 * np.eye(k, m)
    cost_target = cost_matrix @ (inside + rng.normal(scale=3.0, size=m))
    return dict(
        m=m, u_min=u_min, u_max=u_max, hard_a=hard_a, hard_b=hard_b, soft_a=soft_a, soft_b=soft_b, weights=weights,
        cost_matrix=cost_matrix, cost_target=cost_target,
    )


def objective(inst, u, d):
    residual = inst["cost_matrix"] @ u - inst["cost_target"]
    return float(residual @ residual + inst["weights"] @ (d * d))


def slsqp_reference(inst):
    m, n_soft = inst["m"], inst["soft_b"].size

    def fun(z):
        return objective(inst, z[:m], z[m:])

    def jac(z):
        residual = inst["cost_matrix"] @ z[:m] - inst["cost_target"]
        return np.concatenate([2.0 * inst["cost_matrix"].T @ residual, 2.0 * inst["weights"] * z[m:]])

    constraints = [
        {"type": "ineq", "fun": lambda z: inst["hard_a"] @ z[:m] - inst["hard_b"], "jac": lambda z: np.hstack(
            [inst["hard_a"], np.zeros((inst["hard_b"].size, n_soft))])},
    ]
    if n_soft:
        constraints.append(
            {"type": "ineq", "fun": lambda z: inst["soft_a"] @ z[:m] + z[m:] - inst["soft_b"],
             "jac": lambda z: np.hstack([inst["soft_a"], np.eye(n_soft)])}
        )
    bounds = [(lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
              for lo, hi in zip(inst["u_min"], inst["u_max"])] + [(None, None)] * n_soft
    x0 = np.zeros(m + n_soft)
    result = scipy.optimize.minimize(fun, x0, jac=jac, bounds=bounds, constraints=constraints, method="SLSQP",
                                     options={"ftol": 1e-12, "maxiter": 1000})
    # Exit mode 8 ("positive directional derivative for linesearch") is SLSQP stopping at machine precision, not
    # a failure; the point is then checked for feasibility and, by the caller, against piqp.
    assert result.success or result.status == 8, result.message
    z = result.x
    # Feasible to SLSQP's precision, relative to the rows' terms (scipy 1.17's SLSQP leaves 3e-9 on a row whose
    # terms reach 10 at mode 8); the answers are compared to 1e-5 below.
    for a, b, value in ((inst["hard_a"], inst["hard_b"], inst["hard_a"] @ z[:m]),
                        (inst["soft_a"], inst["soft_b"], inst["soft_a"] @ z[:m] + z[m:])):
        scale = 1.0 + np.abs(b) + np.abs(a) @ np.abs(z[:m]) + (np.abs(z[m:]) if a is inst["soft_a"] else 0.0)
        assert np.all(value - b >= -1e-9 * scale)
    return z[:m], z[m:]


def solve(inst, qp=None):
    n_soft = inst["soft_b"].size
    if qp is None:
        qp = SafetyQP(inst["m"], inst["hard_b"].size, n_soft, inst["u_min"], inst["u_max"],
                      soft_weights=inst["weights"] if n_soft else None)
    return qp.solve(inst["cost_matrix"], inst["cost_target"], inst["hard_a"], inst["hard_b"],
                    inst["soft_a"] if n_soft else None, inst["soft_b"] if n_soft else None)


def constraint_system(inst):
    """All constraints as G z >= h in z = [u, d], with the finite bounds."""
    m, n_soft = inst["m"], inst["soft_b"].size
    rows, rhs = [], []
    for a, b in zip(inst["hard_a"], inst["hard_b"]):
        rows.append(np.concatenate([a, np.zeros(n_soft)]))
        rhs.append(b)
    for j, (a, b) in enumerate(zip(inst["soft_a"], inst["soft_b"])):
        rows.append(np.concatenate([a, np.eye(n_soft)[j]]))
        rhs.append(b)
    for i in range(m):
        unit = np.eye(m + n_soft)[i]
        if np.isfinite(inst["u_min"][i]):
            rows.append(unit)
            rhs.append(inst["u_min"][i])
        if np.isfinite(inst["u_max"][i]):
            rows.append(-unit)
            rhs.append(-inst["u_max"][i])
    return np.array(rows).reshape(-1, m + n_soft), np.array(rhs)


INSTANCES = [
    (m, n_hard, n_soft, bounded, seed)
    for m, n_hard, n_soft, bounded in itertools.product((1, 2, 3), (1, 2, 3), (0, 1), (False, True))
    for seed in range(2)
]


def instance_id(params):
    m, n_hard, n_soft, bounded, seed = params
    return f"m{m}-hard{n_hard}-soft{n_soft}-{'bounded' if bounded else 'free'}-s{seed}"


@pytest.mark.parametrize("params", INSTANCES, ids=instance_id)
def test_matches_slsqp(params):
    m, n_hard, n_soft, bounded, seed = params
    inst = random_instance(m, n_hard, n_soft, bounded, seed=SEED + 100 * seed + 10 * m + n_hard)
    result = solve(inst)
    assert isinstance(result, QPResult)
    assert result.feasible and result.status in ("solved", "unconstrained")
    u_ref, d_ref = slsqp_reference(inst)
    scale = 1.0 + np.abs(u_ref).max()
    np.testing.assert_allclose(result.u, u_ref, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(result.soft_slack, d_ref, rtol=0, atol=1e-5 * (1.0 + np.abs(d_ref).max(initial=0)))
    # piqp's optimum is at least as good as SLSQP's (up to tolerance) and feasible.
    reference_cost = objective(inst, u_ref, d_ref)
    assert objective(inst, result.u, result.soft_slack) <= reference_cost + 1e-7 * (1.0 + reference_cost)
    assert np.all(inst["hard_a"] @ result.u >= inst["hard_b"] - 1e-8 * (1 + np.abs(inst["hard_a"]).sum(axis=1)))
    assert np.all(result.u >= inst["u_min"]) and np.all(result.u <= inst["u_max"])
    np.testing.assert_array_equal(result.hard_slack >= 0, True)
    assert np.all(result.hard_slack <= 1e-8 * (1 + np.abs(inst["hard_a"]).sum(axis=1)))


@pytest.mark.parametrize("params", INSTANCES[::3], ids=instance_id)
def test_kkt_conditions(params):
    m, n_hard, n_soft, bounded, seed = params
    inst = random_instance(m, n_hard, n_soft, bounded, seed=SEED + 100 * seed + 10 * m + n_hard)
    result = solve(inst)
    z = np.concatenate([result.u, result.soft_slack])
    g, h = constraint_system(inst)
    margins = g @ z - h
    norms = np.linalg.norm(g, axis=1)
    # Primal feasibility.
    assert np.all(margins >= -1e-8 * (1.0 + norms))
    residual = inst["cost_matrix"] @ result.u - inst["cost_target"]
    gradient = np.concatenate([2.0 * inst["cost_matrix"].T @ residual, 2.0 * inst["weights"] * result.soft_slack])
    # Stationarity: grad = G_active' lambda with lambda >= 0 (nonnegative least squares on the active set).
    active = margins <= 1e-6 * (1.0 + norms)
    multipliers = np.zeros(len(h))
    if np.any(active):
        multipliers[active], _ = scipy.optimize.nnls(g[active].T, gradient)
        # Where the active rows are independent, plain least squares gives the same (nonnegative) multipliers.
        if np.linalg.matrix_rank(g[active]) == active.sum():
            unconstrained_fit = np.linalg.lstsq(g[active].T, gradient, rcond=None)[0]
            assert np.all(unconstrained_fit >= -1e-6 * (1.0 + np.abs(gradient).max()))
            np.testing.assert_allclose(unconstrained_fit, multipliers[active], atol=1e-6 * (1 + np.abs(gradient).max()))
    stationarity = gradient - g.T @ multipliers
    assert np.linalg.norm(stationarity) <= 1e-6 * (1.0 + np.linalg.norm(gradient))
    # Complementary slackness: no multiplier on a row with margin.
    assert np.all(np.abs(multipliers * margins) <= 1e-6 * (1.0 + np.abs(gradient).max()))
    if not np.any(active):
        assert result.status == "unconstrained"


def test_solver_reuse_matches_fresh_solver():
    # One SafetyQP updated with new data (piqp update path) gives the answers of fresh ones.
    qp = SafetyQP(2, 2, 1, u_min=[-1.5, -1.5], u_max=[1.5, 1.5], soft_weights=[10.0])
    for seed in range(5):
        inst = random_instance(2, 2, 1, True, seed=SEED + seed)
        inst["u_min"], inst["u_max"], inst["weights"] = np.full(2, -1.5), np.full(2, 1.5), np.array([10.0])
        reused = solve(inst, qp)
        fresh = solve(inst)
        np.testing.assert_allclose(reused.u, fresh.u, atol=1e-8)
        u_ref, _ = slsqp_reference(inst)
        np.testing.assert_allclose(reused.u, u_ref, atol=1e-5)


# --------------------------------------------------------------------------------------------------------------
# One input, one row: the clipped projection onto the half-space.


@pytest.mark.parametrize(
    "a, b, target, weight, u_min, u_max",
    [
        (1.0, 0.5, 0.0, 1.0, -np.inf, np.inf),
        (2.0, 1.0, 3.0, 1.0, -np.inf, np.inf),
        (-0.5, 1.0, 0.0, 1.0, -5.0, 5.0),
        (-0.5, 1.0, 0.0, 3.0, -1.0, 5.0),  # needs u <= -2, infeasible within the bounds: clipped to -1
        (4.0, -2.0, -3.0, 0.5, -10.0, 10.0),
        (1e-3, 2e-3, -1.0, 1.0, -np.inf, 1.5),  # needs u >= 2 > u_max
        (10.0, 3.0, 0.1, 2.0, -1.0, 1.0),
        (-3.0, 6.0, 1.0, 1.0, -2.0, 2.0),  # boundary exactly at the lower bound
    ],
)
def test_one_input_closed_form(a, b, target, weight, u_min, u_max):
    qp = SafetyQP(1, 1, u_min=[u_min], u_max=[u_max])
    result = qp.solve([[weight]], [weight * target], [[a]], [b])
    projection = target if a * target >= b else b / a
    expected = np.clip(projection, u_min, u_max)
    assert result.u.shape == (1,)
    assert result.u[0] == pytest.approx(expected, abs=1e-7)
    violation = max(b - a * expected, 0.0)
    assert result.feasible == (violation <= 1e-12)
    assert result.hard_slack[0] == pytest.approx(violation, abs=1e-7 * max(1.0, abs(a)))


# --------------------------------------------------------------------------------------------------------------
# Minimal invasiveness.


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("n_soft", [0, 1])
def test_safe_target_passes_bit_for_bit(m, n_soft):
    rng = np.random.default_rng(SEED + m)
    qp = SafetyQP(m, 2, n_soft, u_min=-np.full(m, 4.0), u_max=np.full(m, 4.0))
    for _ in range(10):
        target = rng.uniform(-3.0, 3.0, m)
        hard_a = rng.normal(size=(2, m))
        hard_b = hard_a @ target - rng.uniform(0.0, 1.0, 2)
        soft_a = rng.normal(size=(n_soft, m))
        soft_b = soft_a @ target - 0.1
        result = qp.solve(np.eye(m), target, hard_a, hard_b, soft_a if n_soft else None, soft_b if n_soft else None)
        np.testing.assert_array_equal(result.u, target)
        assert result.status == "unconstrained" and result.iterations == 0 and result.feasible
        np.testing.assert_array_equal(result.hard_slack, np.zeros(2))
        np.testing.assert_array_equal(result.soft_slack, np.zeros(n_soft))


def test_target_on_boundary_passes():
    qp = SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    target = np.array([1.0, 0.25])  # on the upper bound and on the row u1 + 2 u2 >= 1.5
    result = qp.solve(np.eye(2), target, [[1.0, 2.0]], [1.5])
    np.testing.assert_array_equal(result.u, target)
    assert result.status == "unconstrained"


def test_after_constrained_solve_safe_target_still_passes():
    qp = SafetyQP(1, 1, u_min=[-1.0], u_max=[1.0])
    assert qp.solve([[1.0]], [-0.9], [[1.0]], [0.0]).u[0] == pytest.approx(0.0, abs=1e-8)
    target = np.array([0.123456789])
    result = qp.solve([[1.0]], target, [[1.0]], [0.0])
    np.testing.assert_array_equal(result.u, target)


# --------------------------------------------------------------------------------------------------------------
# Infeasible hard rows: the least-violating input, never an exception.


def test_infeasible_within_bounds():
    qp = SafetyQP(1, 1, u_min=[-1.0], u_max=[1.0])
    result = qp.solve([[1.0]], [0.0], [[1.0]], [2.0])  # u >= 2 with u <= 1
    assert not result.feasible and result.status == "relaxed"
    assert np.all(np.isfinite(result.u)) and -1.0 <= result.u[0] <= 1.0
    assert result.u[0] == pytest.approx(1.0, abs=1e-7)
    assert result.hard_slack[0] == pytest.approx(1.0, abs=1e-7)


def test_infeasible_slack_in_row_units():
    qp = SafetyQP(1, 1, u_min=[-1.0], u_max=[1.0])
    result = qp.solve([[1.0]], [0.0], [[3.0]], [6.0])  # 3 u >= 6
    assert not result.feasible
    assert result.u[0] == pytest.approx(1.0, abs=1e-7)
    assert result.hard_slack[0] == pytest.approx(3.0, abs=1e-6)


@pytest.mark.parametrize("target", [0.0, 0.5, -3.0])
def test_conflicting_rows(target):
    qp = SafetyQP(1, 2, u_min=[-5.0], u_max=[5.0])
    result = qp.solve([[1.0]], [target], [[1.0], [-1.0]], [1.0, 1.0])  # u >= 1 and u <= -1
    assert not result.feasible and result.status == "relaxed"
    assert np.all(np.isfinite(result.u))
    # Total violation (1 - u)^+ + (1 + u)^+ is least, 2, for any u in [-1, 1].
    assert -1.0 - 1e-7 <= result.u[0] <= 1.0 + 1e-7
    assert result.hard_slack.sum() == pytest.approx(2.0, abs=1e-6)
    np.testing.assert_allclose(result.hard_slack, [max(1 - result.u[0], 0), max(1 + result.u[0], 0)], atol=1e-12)


def least_violation(hard_a, hard_b, u_min, u_max):
    """min sum of violations of the unit-norm rows within the bounds, by linear programming."""
    n_hard, m = hard_a.shape
    norms = np.linalg.norm(hard_a, axis=1)
    a, b = hard_a / norms[:, None], hard_b / norms
    # variables [u, s]: minimise sum s subject to a u + s >= b, s >= 0, bounds on u.
    cost = np.concatenate([np.zeros(m), np.ones(n_hard)])
    a_ub = -np.hstack([a, np.eye(n_hard)])
    bounds = list(zip(u_min, u_max)) + [(0, None)] * n_hard
    result = scipy.optimize.linprog(cost, A_ub=a_ub, b_ub=-b, bounds=bounds, method="highs")
    assert result.status == 0
    return result.fun, norms


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("seed", range(3))
def test_infeasible_random_least_violating(m, seed):
    rng = np.random.default_rng(SEED + 7 * seed + m)
    u_min, u_max = -np.ones(m), np.ones(m)
    hard_a = rng.normal(size=(3, m))
    # Each row asks for more than the box allows along its direction: no input in the box meets any row.
    hard_b = np.abs(hard_a).sum(axis=1) + rng.uniform(0.5, 2.0, 3)
    hard_b[0] = -np.abs(hard_a[0]).sum() + 0.5 * np.abs(hard_a[0]).sum()  # except the first, which is feasible
    qp = SafetyQP(m, 3, u_min=u_min, u_max=u_max)
    result = qp.solve(np.eye(m), rng.normal(size=m), hard_a, hard_b)
    assert not result.feasible
    assert np.all(np.isfinite(result.u)) and np.all(result.u >= u_min) and np.all(result.u <= u_max)
    violation = np.maximum(hard_b - hard_a @ result.u, 0.0)
    np.testing.assert_allclose(result.hard_slack, violation, atol=1e-12)
    best, norms = least_violation(hard_a, hard_b, u_min, u_max)
    assert np.sum(violation / norms) == pytest.approx(best, abs=1e-5)


def test_infeasible_zero_row_does_not_hide_other_rows():
    # A hard row whose input gain vanishes (L_g L_f^{r-1} B = 0 at this state) and that fails cannot be helped by
    # any input; the other row, u >= 0.8, can still be met, so the least-violating input meets it.
    qp = SafetyQP(1, 2, u_min=[-5.0], u_max=[5.0])
    result = qp.solve([[1.0]], [0.5], [[0.0], [1.0]], [1.0, 0.8])
    assert not result.feasible
    assert np.all(np.isfinite(result.u)) and -5.0 <= result.u[0] <= 5.0
    assert result.hard_slack[0] == pytest.approx(1.0)
    assert result.u[0] == pytest.approx(0.8, abs=1e-6)
    assert result.hard_slack[1] == pytest.approx(0.0, abs=1e-6)


def test_infeasible_zero_row_alone_keeps_target():
    # Nothing the input does changes the failing row, so the least-violating input closest to the target is it.
    qp = SafetyQP(1, 1, u_min=[-5.0], u_max=[5.0])
    result = qp.solve([[1.0]], [0.5], [[0.0]], [1e-3])
    assert not result.feasible
    assert result.hard_slack[0] == pytest.approx(1e-3)
    assert result.u[0] == pytest.approx(0.5, abs=1e-6)


def test_zero_row_that_holds_is_ignored():
    qp = SafetyQP(1, 1, u_min=[-5.0], u_max=[5.0])
    result = qp.solve([[1.0]], [0.5], [[0.0]], [-1.0])
    assert result.feasible and result.u[0] == 0.5


def test_soft_row_relaxed_against_hard_row():
    # Hard u <= 1, soft u >= 3 with weight w, target 0: minimise u^2 + w (3 - u)^2 over u <= 1: u = 1, d = 2.
    qp = SafetyQP(1, 1, 1, soft_weights=[100.0])
    result = qp.solve([[1.0]], [0.0], [[-1.0]], [-1.0], [[1.0]], [3.0])
    assert result.feasible
    assert result.u[0] == pytest.approx(1.0, abs=1e-7)
    np.testing.assert_allclose(result.soft_slack, [2.0], atol=1e-6)
    # Without the hard row: u = 3 w / (1 + w).
    free = SafetyQP(1, 0, 1, soft_weights=[100.0]).solve([[1.0]], [0.0], soft_a=[[1.0]], soft_b=[3.0])
    assert free.u[0] == pytest.approx(300.0 / 101.0, abs=1e-7)
    np.testing.assert_allclose(free.soft_slack, [3.0 - 300.0 / 101.0], atol=1e-6)


# --------------------------------------------------------------------------------------------------------------
# Bad input.


def test_bad_cost_shapes():
    qp = SafetyQP(2, 1)
    with pytest.raises(ValueError, match=r"cost_matrix must have shape \(k, 2\) and cost_target shape \(k,\)"):
        qp.solve(np.eye(2), [0.0, 0.0, 0.0], [[1.0, 0.0]], [0.0])
    with pytest.raises(ValueError, match=r"cost_matrix must have shape \(k, 2\)"):
        qp.solve(np.eye(3), [0.0, 0.0, 0.0], [[1.0, 0.0]], [0.0])


@pytest.mark.parametrize(
    "hard_a, hard_b",
    [(None, [0.0]), ([[1.0, 0.0]], None), ([[1.0, 0.0], [0.0, 1.0]], [0.0]), ([[1.0, 0.0]], [0.0, 1.0]),
     ([1.0, 2.0, 3.0], [0.0])],
    ids=["no-a", "no-b", "two-rows", "two-b", "three-entries"],
)
def test_bad_hard_row_shapes(hard_a, hard_b):
    qp = SafetyQP(2, 1)
    with pytest.raises(ValueError, match=r"hard rows must be an array of shape \(1, 2\) and a vector of shape \(1,\)"):
        qp.solve(np.eye(2), [0.0, 0.0], hard_a, hard_b)


def test_bad_soft_row_shapes():
    qp = SafetyQP(2, 0, 1)
    with pytest.raises(ValueError, match=r"soft rows must be an array of shape \(1, 2\)"):
        qp.solve(np.eye(2), [0.0, 0.0])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(u_min=[0.0, 0.0, 0.0]), r"u_min"),
        (dict(u_max=[1.0]), r"u_max"),
        (dict(n_soft=1, soft_weights=[1.0, 2.0]), r"soft_weights"),
    ],
    ids=["u_min", "u_max", "soft_weights"],
)
def test_bad_constructor_shapes(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SafetyQP(2, 1, **kwargs)


def test_bad_constructor_values():
    with pytest.raises(ValueError, match=r"u_min must not exceed u_max"):
        SafetyQP(2, 1, u_min=[0.0, 2.0], u_max=[1.0, 1.0])
    with pytest.raises(ValueError, match=r"soft_weights must be positive"):
        SafetyQP(1, 0, 1, soft_weights=[0.0])


@pytest.mark.parametrize("closed_form", [True, False], ids=["closed_form", "piqp"])
@pytest.mark.parametrize("a, b, expected", [
    ([[np.nan]], [0.0], 2.0),  # no input direction: set aside, the nominal (inside the box) stays
    ([[np.inf]], [1.0], 2.0),
    ([[1.0]], [np.nan], 5.0),  # a direction, an unknown bound: as far along a as the box allows
    ([[-2.0]], [np.inf], -5.0),
], ids=["a_nan", "a_inf", "b_nan", "b_inf"])
def test_non_finite_hard_row_is_an_infeasible_row(closed_form, a, b, expected):
    """A hard (ECBF) row that is not finite never raises: the least-violating input, flagged, finite, bounded."""
    qp = SafetyQP(1, 1, u_min=[-5.0], u_max=[5.0], closed_form=closed_form)
    result = qp.solve(np.eye(1), [2.0], a, b, cost_minimiser=[2.0])
    assert result.u[0] == pytest.approx(expected, abs=1e-8)  # piqp's relaxed answer is not polished
    assert not result.feasible and result.status == "non-finite" and result.hard_slack.tolist() == [np.inf]
    holds = qp.solve(np.eye(1), [2.0], [[1.0]], [-np.inf], cost_minimiser=[2.0])  # met by every input
    assert holds.feasible and holds.status == "unconstrained" and holds.u.tolist() == [2.0]


def test_a_non_finite_row_leaves_the_other_rows_enforced():
    qp = SafetyQP(2, 2, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    result = qp.solve(np.eye(2), [0.5, 0.5], [[1.0, 0.0], [np.nan, 1.0]], [0.8, 0.0])
    np.testing.assert_allclose(result.u, [0.8, 0.5], atol=1e-9)  # the projection onto the finite row
    assert not result.feasible and result.status == "non-finite"
    assert result.hard_slack[0] == pytest.approx(0.0, abs=1e-9) and result.hard_slack[1] == np.inf


def test_non_finite_soft_rows_raise():
    """A CLF row (soft) that is not finite is the controller's error, not a state the filter meets: it raises."""
    qp = SafetyQP(1, 0, 1)
    with pytest.raises(FloatingPointError, match=r"soft rows are not finite"):
        qp.solve([[1.0]], [0.0], soft_a=[[np.nan]], soft_b=[0.0])


def test_non_finite_target_raises():
    # A NaN target must not come back as a silent "fallback" vertex at +-1e6 flagged infeasible.
    qp = SafetyQP(2, 1)
    with pytest.raises((ValueError, FloatingPointError), match=r"cost"):
        qp.solve(np.eye(2), [np.nan, 0.0], [[1.0, 2.0]], [1.0])


@pytest.mark.parametrize("status_name", ["PIQP_MAX_ITER_REACHED", "PIQP_NUMERICS", "PIQP_SOLVED"])
def test_solver_failure_falls_back_to_the_least_violating_vertex(monkeypatch, status_name):
    """piqp reporting anything but solved (or 'solved' with a non-finite x): the bound vertex, or the clipped zero,
    that violates the hard rows least; flagged infeasible with the status named; never the target passed through."""
    import piqp

    status = getattr(piqp, status_name)
    monkeypatch.setattr(SafetyQP, "_run", lambda self, solver, flag, p, *rest: (status, np.full(p.shape[0], np.nan), 7))
    qp = SafetyQP(2, 2, u_min=[-1.0, -2.0], u_max=[1.0, 2.0])
    target = np.array([0.9, 1.9])
    result = qp.solve(np.eye(2), target, [[-1.0, 0.0], [0.0, -1.0]], [0.5, -0.5])  # u1 <= -0.5, u2 <= 0.5
    assert result.status == f"fallback: {status}" and not result.feasible
    np.testing.assert_array_equal(result.u, [-1.0, -2.0])  # the one vertex that meets both rows
    assert not np.array_equal(result.u, target) and np.all(np.isfinite(result.u))
    np.testing.assert_array_equal(result.hard_slack, [0.0, 0.0])
    conflicting = qp.solve(np.eye(2), target, [[1.0, 0.0], [-1.0, 0.0]], [0.5, 0.5])  # u1 >= 0.5 and u1 <= -0.5
    assert conflicting.status.startswith("fallback: ") and conflicting.hard_slack.sum() == pytest.approx(1.0)


# --------------------------------------------------------------------------------------------------------------
# The closed form (M = I, one hard row, no soft rows) against piqp on the same problems.


def one_row_instance(m, kind, rng):
    """Bounds (some infinite), a row of random scale, and a target; ``kind`` says whether the row can be met."""
    u_min, u_max = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
    if kind == "half-bounded":
        u_max[rng.integers(m)] = np.inf
    a = rng.normal(size=m) * 10.0 ** rng.uniform(-3, 3)
    if m > 1 and rng.uniform() < 0.3:
        a[rng.integers(m)] = 0.0  # an input the row ignores keeps its clipped target
    reach = np.where(a > 0, a * u_max, a * u_min).sum() if kind != "half-bounded" else np.inf
    if kind == "infeasible":
        b = reach + rng.uniform(0.01, 2.0) * np.abs(a).sum()
    else:
        inside = u_min + rng.uniform(0.1, 0.9, m) * (np.minimum(u_max, 5.0) - u_min)
        b = a @ inside + rng.uniform(-0.3, 1.0) * np.linalg.norm(a)
    target = rng.normal(scale=4.0, size=m)
    return u_min, u_max, a, b, target


def relaxed_cost(u, reference, a, b, penalty=1e6):
    """SafetyQP's relaxed objective in its own scaling: unit row, cost ||u - reference||^2 / 2."""
    norm = np.linalg.norm(a)
    slack = max(0.0, (b - a @ u) / norm)
    return 0.5 * np.sum((u - reference) ** 2) + penalty * max(1.0, np.abs(reference).max()) * slack + slack**2


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("kind", ["feasible", "half-bounded", "infeasible"])
def test_closed_form_matches_piqp(m, kind):
    rng = np.random.default_rng(SEED + 31 * m + len(kind))
    for _ in range(40):
        u_min, u_max, a, b, target = one_row_instance(m, kind, rng)
        closed = SafetyQP(m, 1, u_min=u_min, u_max=u_max)
        general = SafetyQP(m, 1, u_min=u_min, u_max=u_max, closed_form=False)
        for reference in (target, np.clip(target, u_min, u_max), np.zeros(m)):
            exact = closed.solve(np.eye(m), reference, [a], [b], cost_minimiser=reference)
            solved = general.solve(np.eye(m), reference, [a], [b], cost_minimiser=reference)
            assert exact.iterations == 0 and exact.status == solved.status
            assert exact.feasible == solved.feasible
            scale = 1.0 + np.abs(np.where(np.isfinite(u_max), u_max, reference)).max() + np.abs(u_min).max()
            if solved.status == "relaxed":
                # piqp's relaxed problem (penalty 1e6) is ill conditioned and its answer is not polished: a few
                # hundredths off along inputs the row does not use, but never better than the exact answer, which
                # leaves those inputs at their clipped reference.
                exact_cost, piqp_cost = relaxed_cost(exact.u, reference, a, b), relaxed_cost(solved.u, reference, a, b)
                assert exact_cost <= piqp_cost + 1e-9 * scale**2
                unused = a == 0
                np.testing.assert_array_equal(exact.u[unused], np.clip(reference, u_min, u_max)[unused])
                np.testing.assert_allclose(exact.u[~unused], solved.u[~unused], rtol=0, atol=1e-6 * scale)
            else:
                np.testing.assert_allclose(exact.u, solved.u, rtol=0, atol=1e-9 * scale)  # piqp's is polished
            np.testing.assert_allclose(exact.hard_slack, solved.hard_slack, rtol=0,
                                       atol=1e-9 * scale * np.abs(a).sum())
            assert np.all(exact.u >= u_min) and np.all(exact.u <= u_max)
            assert exact.soft_slack.shape == (0,) and exact.hard_slack.shape == (1,)
            if exact.status == "unconstrained":
                assert exact.u is reference or np.array_equal(exact.u, reference)


def test_closed_form_cases_keep_their_status():
    qp = SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    safe = np.array([0.3, -0.2])
    result = qp.solve(np.eye(2), safe, [[1.0, 0.0]], [0.0])
    assert result.status == "unconstrained" and result.iterations == 0
    np.testing.assert_array_equal(result.u, safe)
    projected = qp.solve(np.eye(2), [-0.5, 0.5], [[1.0, 1.0]], [1.0])
    np.testing.assert_allclose(projected.u, [0.0, 1.0], atol=1e-15)
    assert projected.status == "solved" and projected.feasible
    relaxed = qp.solve(np.eye(2), [0.0, 0.0], [[2.0, 0.0]], [4.0])  # u1 >= 2 with u1 <= 1
    assert relaxed.status == "relaxed" and not relaxed.feasible
    np.testing.assert_allclose(relaxed.u, [1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(relaxed.hard_slack, [2.0], atol=1e-14)
    inert = qp.solve(np.eye(2), [3.0, 0.0], [[0.0, 0.0]], [1.0])  # no input direction, and it fails
    assert inert.status == "solved" and not inert.feasible
    np.testing.assert_array_equal(inert.u, [1.0, 0.0])
    np.testing.assert_array_equal(inert.hard_slack, [1.0])


def test_closed_form_used_only_for_its_case(monkeypatch):
    calls = []
    original = SafetyQP._run
    monkeypatch.setattr(SafetyQP, "_run", lambda self, *args: calls.append(1) or original(self, *args))
    qp = SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    qp.solve(np.eye(2), [-0.5, 0.5], [[1.0, 1.0]], [1.0])
    assert not calls
    qp.solve(2.0 * np.eye(2), [-1.0, 1.0], [[1.0, 1.0]], [1.0])  # another metric: piqp
    assert calls
    assert qp.solve(np.eye(2), [0.0, 0.0], [[np.nan, 1.0]], [0.0]).status == "non-finite"  # the general path's
    with pytest.raises(ValueError, match=r"hard rows must be an array of shape \(1, 2\)"):
        qp.solve(np.eye(2), [0.0, 0.0], [[1.0, 1.0, 1.0]], [0.0])


def test_singular_active_set_is_polished_by_least_squares():
    """Two copies of one row, both active with the bound of the other input: the KKT matrix of that active set is
    singular, LU refuses it and the least-squares polish must still land exactly on the answer, u = (1, 2)."""
    qp = SafetyQP(2, 2, u_min=[-10.0, -10.0], u_max=[10.0, 2.0])  # two rows: piqp, then the polish
    result = qp.solve(np.eye(2), [5.0, 5.0], hard_a=[[-1.0, 0.0], [-2.0, 0.0]], hard_b=[-1.0, -2.0])
    assert result.feasible and result.status == "solved"
    np.testing.assert_allclose(result.u, [1.0, 2.0], rtol=0, atol=1e-12)


def test_square_and_singular_cost_matrices_give_their_exact_minimisers():
    """A square invertible cost matrix (the CLF-QP's decoupling matrix): the unconstrained answer is M^-1 v to
    rounding; a singular one (where the LU solve refuses) gives least squares' minimum-norm minimiser."""
    qp = SafetyQP(2, 1, 1, u_min=[-100.0, -100.0], u_max=[100.0, 100.0], soft_weights=[10.0])
    cost_matrix, target = np.array([[2.0, 1.0], [0.5, 3.0]]), np.array([1.0, -2.0])
    result = qp.solve(cost_matrix, target, hard_a=[[1.0, 0.0]], hard_b=[-50.0], soft_a=[[0.0, 1.0]], soft_b=[-50.0])
    assert result.status == "unconstrained"
    np.testing.assert_allclose(result.u, np.linalg.solve(cost_matrix, target), rtol=1e-14)
    singular = np.array([[1.0, 1.0], [1.0, 1.0]])
    result = qp.solve(singular, [2.0, 2.0], hard_a=[[1.0, 0.0]], hard_b=[-50.0], soft_a=[[0.0, 1.0]], soft_b=[-50.0])
    assert result.status == "unconstrained"
    np.testing.assert_allclose(result.u, [1.0, 1.0], rtol=1e-12)


def test_one_row_walk_matches_the_batch_projection():
    """The single wrapper's closed form (project_one_row: the compiled walk along the multiplier, on a row
    normalised in Python) and the compiled batch (project_onto_halfspace_box) against a second algorithm for the
    same KKT solution, a numpy search over all kinks at once (tests/kink_search.py): 3000 random problems with m up
    to 5, zero and tiny row entries, infinite bounds and infeasible rows; then the same problems as one batch."""
    from kink_search import kink_search
    from wrappers import project_onto_halfspace_box

    rng = np.random.default_rng(SEED)
    problems = []
    for _ in range(3000):
        m = int(rng.integers(1, 6))
        u_min = rng.uniform(-3.0, 0.0, m)
        u_max = u_min + rng.uniform(0.0, 4.0, m)
        u_min[rng.random(m) < 0.15] = -np.inf
        u_max[rng.random(m) < 0.15] = np.inf
        reference, a, b = rng.uniform(-5.0, 5.0, m), rng.normal(size=m), 5.0 * rng.normal()
        a[rng.random(m) < 0.2] = 0.0
        a *= 1e-6 if rng.random() < 0.1 else 1.0
        single = SafetyQP(m, 1, u_min=u_min, u_max=u_max).project_one_row(reference.tolist(), a.tolist(), float(b))
        u, feasible, status, _ = kink_search(reference[None], a[None], np.array([b]), u_min, u_max)
        assert single.status == status[0] and single.feasible == bool(feasible[0])
        np.testing.assert_allclose(single.u, u[0], rtol=1e-12, atol=1e-12)
        if single.feasible and np.linalg.norm(a) > 0:
            assert a @ single.u >= b - 1e-12 * np.linalg.norm(a) * (1.0 + np.abs(single.u).max())
        batch = project_onto_halfspace_box(reference[None], a[None], np.array([b]), u_min, u_max)
        assert batch.status[0] == single.status and bool(batch.feasible[0]) == single.feasible
        np.testing.assert_allclose(batch.u[0], single.u, rtol=1e-12, atol=1e-12)
        problems.append((m, u_min, u_max, reference, a, b, single))
    for m in range(1, 6):  # one batch per input count: the compiled loop over rows, against the walk row by row
        rows = [problem for problem in problems if problem[0] == m]
        for u_min, u_max in {(tuple(p[1]), tuple(p[2])) for p in rows[:3]}:
            same_box = [p for p in rows if tuple(p[1]) == u_min and tuple(p[2]) == u_max]
            batch = project_onto_halfspace_box(np.array([p[3] for p in same_box]), np.array([p[4] for p in same_box]),
                                               np.array([p[5] for p in same_box]), np.array(u_min), np.array(u_max))
            for k, problem in enumerate(same_box):
                assert batch.status[k] == problem[6].status
                np.testing.assert_allclose(batch.u[k], problem[6].u, rtol=1e-12, atol=1e-12)


def test_relaxed_row_whose_penalty_kink_comes_before_the_bounds():
    """A box so wide (1e9) that the relaxed problem's slack takes over (its kink at lam = rho' = 1e6 max(1, |r|))
    before the entries reach their bounds: no vertex shortcut, the walk stops inside the box; it agrees with the
    kink search (tests/kink_search.py) and with the compiled batch, and is not a vertex."""
    from kink_search import kink_search
    from wrappers import project_onto_halfspace_box

    rng = np.random.default_rng(SEED + 1)
    for m in (1, 2, 3):
        u_min, u_max = np.full(m, -1e9), np.full(m, 1e9)
        reference, a = rng.uniform(-1.0, 1.0, m), rng.normal(size=m)
        b = 2.0 * np.abs(a).sum() * 1e9  # beyond the row's reach over the box
        single = SafetyQP(m, 1, u_min=u_min, u_max=u_max).project_one_row(reference.tolist(), a.tolist(), float(b))
        batch = project_onto_halfspace_box(reference[None], a[None], np.array([b]), u_min, u_max)
        u, _, status, _ = kink_search(reference[None], a[None], np.array([b]), u_min, u_max)
        assert single.status == batch.status[0] == status[0] == "relaxed"
        np.testing.assert_allclose(single.u, u[0], rtol=1e-12, atol=1e-3)
        np.testing.assert_allclose(batch.u[0], single.u, rtol=1e-12, atol=1e-12)
        assert np.all(np.abs(single.u) < 1e9)  # stopped short of the vertex, as the exact penalty says


def test_unconstrained_agrees_with_solve():
    """The float test for several rows against solve()'s own (numpy, scaled, clipped) on 4000 random problems: it
    answers exactly when solve() returns the minimiser unconstrained, with the same result, and otherwise hands
    over (None). The problems include minimisers on a row to within the rounding allowance, zero rows that hold
    or fail, non-finite rows, targets outside the box and infinite bounds."""
    rng = np.random.default_rng(SEED + 2)
    answered = handed_over = 0
    for _ in range(4000):
        m, k = int(rng.integers(1, 5)), int(rng.integers(1, 5))
        u_min = rng.uniform(-3.0, 0.0, m)
        u_max = u_min + rng.uniform(0.0, 4.0, m)
        u_min[rng.random(m) < 0.15] = -np.inf
        u_max[rng.random(m) < 0.15] = np.inf
        target = rng.uniform(-4.0, 4.0, m) * rng.choice([1e-3, 1.0, 1e3])
        a = rng.normal(size=(k, m)) * rng.choice([1e-6, 1.0, 1e6], size=(k, 1))
        b = a @ target - rng.normal(size=k) * rng.choice([0.0, 1e-13, 1.0], size=k)
        a[rng.random((k, m)) < 0.1] = 0.0
        case = rng.random()
        if case < 0.05:
            a[0] = 0.0  # no input direction: holds when b <= 0, fails otherwise
            b[0] = rng.choice([-1.0, 0.0, 1.0])
        elif case < 0.08:
            b[0] = rng.choice([np.nan, np.inf, -np.inf])
        elif case < 0.1:
            a[0, 0] = rng.choice([np.nan, np.inf])
        qp = SafetyQP(m, k, u_min=u_min, u_max=u_max)
        fast = qp.unconstrained(target.tolist(), a.tolist(), b.tolist(), target)
        general = qp.solve(np.eye(m), target, hard_a=a, hard_b=b, cost_minimiser=target)
        if fast is None:
            handed_over += 1
            assert not (general.status == "unconstrained" and general.feasible)  # a zero row that fails is reported
            continue
        answered += 1
        assert general.status == fast.status == "unconstrained" and fast.feasible and general.feasible
        assert np.array_equal(fast.u, general.u) and fast.u.base is target  # a view of the minimiser, as solve's
        assert np.array_equal(fast.hard_slack, general.hard_slack) and fast.soft_slack.shape == (0,)
    assert answered > 300 and handed_over > 300  # both outcomes were tried


@pytest.mark.slow
def test_the_closed_form_is_compiled_when_the_qp_is_built_not_in_a_control_period():
    """numba compiles on a function's first call: SafetyQP compiles the walk when it is built for the closed form, for
    the argument types that project_one_row and the batch pass, so an active row later adds no signature (a first
    call inside a control loop would stall that period by seconds). In a fresh process: nothing compiled before."""
    code = """
import numpy as np
from wrappers import project_onto_halfspace_box, row_projection
from wrappers.qp import SafetyQP
counts = lambda: (len(row_projection.project_unit_row.signatures), len(row_projection.project_rows.signatures))
before = counts()
SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0], closed_form=False)
unused = counts()
qp = SafetyQP(2, 1, u_min=[-1.0, -2.0], u_max=[1.0, 2.0])
built = counts()
result = qp.project_one_row([0.0, 0.0], [1.0, 1.0], 1.5)
project_onto_halfspace_box(np.zeros((3, 2)), np.ones((3, 2)), np.ones(3), -np.ones(2), np.ones(2))
import json
print(json.dumps([before, unused, built, counts(), result.status]))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout
    assert json.loads(out) == [[0, 0], [0, 0], [1, 1], [1, 1], "solved"]
