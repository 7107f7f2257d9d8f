"""Tests written from the mutants of the filter's core that the suite let survive (scripts/mutation_score.py).

Each test pins a behaviour that a surviving mutant changed and no other test checked; the mutant it was written
against is named in its docstring (mutmut's names, ``docs/reliability.md``).
"""

import math
import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sympy

import safe_envs  # noqa: F401  (registers the environments)
import wrappers.kernel_cache as kernel_cache
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyWrapper, SafetyQP, project_onto_halfspace_box
from wrappers.certificate import BackupCertificate, BackupWarning
from wrappers.certificate_codegen import _Printer
from wrappers.ecbf import Corollary2Warning, ExponentialCBF
from wrappers.filter_parts import build_barriers
from wrappers.kernel_cache import cache_directory
from wrappers.lie_derivatives import lie_derivatives

CART_POLES = list(CART_SPRING_POLES)  # the paper's p_b (Sec. IV.A)
# A state the backup certifies at which a full push is refused and a full brake is not (found by bisection on the
# speed: at 0.3717 m/s the push is certified, at 0.375 m/s not even the state is).
EDGE = np.array([2.4, 2.6, 2.7, 0.372, 0.372, 0.372])


def cart_filter(**kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=kwargs.pop("poles", CART_POLES), **kwargs)


# -- the wrapper ---------------------------------------------------------------------------------------------------


def test_the_spec_rebuilds_the_filter_with_its_arguments():
    """``ECBFSafetyWrapper.__init____mutmut_18``: ``backup_horizon`` not recorded, so ``gym.make(safe.spec)``
    built a filter with the default 12 s horizon."""
    safe = cart_filter(backup_horizon=5.0, certificate_margin=2e-4)
    rebuilt = gym.make(safe.spec)
    assert isinstance(rebuilt, ECBFSafetyWrapper)
    assert rebuilt.backup_certificate.horizon == 5.0 != safe.unwrapped.backup.horizon  # not the default
    np.testing.assert_array_equal(rebuilt.backup_certificate.margins, [2e-4])


class _NoPlant(gym.Env):
    """An environment that does not reveal a plant."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))


def test_an_environment_without_a_plant_is_told_what_to_use():
    """``ECBFSafetyWrapper.__init____mutmut_53``: the advice of the error garbled. It names both ways out, in full."""
    with pytest.raises(TypeError, match=r"give the filter your model as plant= \(a safe_envs.ControlAffinePlant, with "
                                        r"state= when env.unwrapped has no 'state'; see docs/custom_plant.md\), or use "
                                        r"an environment that reveals its plant as env.unwrapped.plant \(a "
                                        r"safe_envs.PlantEnv\)$"):
        ECBFSafetyWrapper(_NoPlant(), poles=CART_POLES)


def test_reset_passes_the_seed_to_the_environment():
    """``ECBFSafetyWrapper.reset__mutmut_2``: ``reset(seed=None)`` instead of the caller's seed."""
    safe, draws = cart_filter(backup=None), []
    for seed in (11, 11, 12):
        safe.reset(seed=seed)
        draws.append(safe.unwrapped.np_random.random(4))
    reference = gym.make("CartSpring-v0")
    reference.reset(seed=11)
    np.testing.assert_array_equal(draws[0], reference.unwrapped.np_random.random(4))
    np.testing.assert_array_equal(draws[0], draws[1])
    assert not np.array_equal(draws[0], draws[2])  # the seed is what makes them equal


def test_the_default_poles_are_chosen_over_the_initial_box():
    """``ECBFSafetyWrapper.__init____mutmut_93``: ``initial_box`` not passed on, so the default poles were chosen at
    the current state (the slowest, -1 [1, 1.1, ...], hold at rest) rather than over the box, from whose moving
    corners Corollary 2 needs -4 [1, 1.1, ...] (as :func:`wrappers.filter_parts.build_barriers` chooses them)."""
    box = (np.array([2.0, 2.0, 2.0, 0.0, 0.0, 0.0]), np.array([2.5, 2.5, 2.5, 0.3, 0.3, 0.3]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), initial_box=box, backup=None)
        reference = build_barriers(safe.plant, initial_box=box)[0].poles
    np.testing.assert_array_equal(safe.certificates[0].poles, reference)
    assert reference[0] < -1.0  # faster than the choice at rest: the box is what decided


def test_certified_without_a_backup_is_membership_of_the_safe_set():
    """``ECBFSafetyWrapper.certified__mutmut_10``: with ``backup=None`` the answer is B(x) >= 0 for each barrier."""
    safe = cart_filter(backup=None)
    safe.reset(seed=0)
    limit = 63 / 20  # CartSpring-v0: B = 3.15 - x3
    assert safe.certified() and safe.certified(np.array([0.0, 0.0, limit, 0, 0, 0]))
    assert not safe.certified(np.array([0.0, 0.0, limit + 1e-6, 0, 0, 0]))
    two = cart_filter(backup=None, barrier=[None, lambda x: 1.0 + x[0]], poles=[CART_POLES, [-1.0, -1.1]])
    assert two.certified(np.array([0.0, 0.0, 3.0, 0, 0, 0]))
    assert not two.certified(np.array([-1.01, 0.0, 3.0, 0, 0, 0]))  # the second barrier alone fails


def test_several_barriers_report_each_value_at_the_filtered_state():
    """``ECBFSafetyWrapper.propose__mutmut_91``: ``info["barriers"]`` of the several-barrier path left empty."""
    safe = cart_filter(backup=None, barrier=[None, lambda x: 2.0 - x[0] ** 2], poles=[CART_POLES, [-1.0, -1.1]])
    state = np.array([0.3, 0.5, 0.7, 0.1, 0.2, 0.3])
    safe.reset(options={"state": state})
    _, _, _, _, info = safe.step(np.array([1.0]))
    np.testing.assert_allclose(info["safety_filter"]["barriers"], [3.15 - 0.7, 2.0 - 0.3**2], rtol=1e-12)


@pytest.mark.parametrize("poles", [None, [[-1.0, -1.1], [-1.0]]], ids=["default poles", "given poles"])
def test_a_barrier_without_relative_degree_is_named(poles):
    """``build_barriers__mutmut_70`` and ``_73``: with default poles the error about a barrier that no input
    moves lost the barrier's name (it said ``h``); it must name it, as with given poles."""
    with pytest.raises(ValueError, match=r"^barrier 1 = 2 has no relative degree"):
        cart_filter(backup=None, barrier=[lambda x: 1.0 + x[0], lambda x: sympy.Integer(2)], poles=poles)


def test_feasibility_report_counts_the_states_where_the_bound_cannot_meet_the_row():
    """``ECBFSafetyWrapper.feasibility_report__mutmut_10``: the bounds passed on wrongly (no test called it).

    For one input the row a u >= b is feasible in |u| <= 5 N exactly when 5 |a| >= b: checked independently at
    the worst state, and a box at rest far from the limit has no infeasible state."""
    safe = cart_filter(backup=None)
    near = safe.feasibility_report([-0.5] * 3 + [-0.3] * 3, [2.5, 2.8, 3.0] + [0.3] * 3, n_samples=150)
    assert 0 < near.n_infeasible <= near.n_safe and near.fraction_infeasible == near.n_infeasible / near.n_safe
    row = safe.certificates[0].row(near.worst_state)
    assert 5.0 * np.abs(row.a).sum() < row.b
    np.testing.assert_allclose(near.worst_violation, row.b - 5.0 * np.abs(row.a).sum(), rtol=1e-6)
    far = safe.feasibility_report([-0.5] * 3 + [-0.05] * 3, [0.5] * 3 + [0.05] * 3, n_samples=50)
    assert far.n_safe > 0 and far.n_infeasible == 0


def test_the_output_metric_is_the_closest_action_in_the_output_on_the_arm():
    """``_output_chains__mutmut_7``: ``metric="output"`` silently filtered in the input metric (the cart, with one
    input, cannot tell the two apart).

    KKT of min ||A(x) (u - u_nom)||^2 s.t. a . u >= b with the row active and no bound: a . u = b and
    A^T A (u - u_nom) = lam a with lam > 0; A(x) is built here from the outputs' Lie derivatives. The input
    metric's answer (u - u_nom parallel to a) is another point, so the check has power."""
    # Corollary 2 fails at this fast start (y_1 < 0), which is beside the point here: the metric is.
    safe = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=list(ELASTIC_TWO_LINK_POLES), metric="output",
                             backup=None, on_corollary2_failure="ignore")
    state = np.array([1.2, 0.3, 1.2, 0.3, -1.5, -1.0, -1.5, -1.0])  # 0.57 m above the limit, falling toward it
    safe.reset(options={"state": state})
    nominal = np.array([-50.0, -50.0])
    u, report = safe.propose(nominal)
    assert report["status"] == "solved" and np.all(np.abs(u) < 600.0)
    row = safe.certificates[0].row(state)
    decoupling = np.array([lie_derivatives(safe.plant, y)(state)[2] for y in safe.plant.output])
    np.testing.assert_allclose(row.a @ u, row.b, rtol=1e-9)
    gradient = decoupling.T @ decoupling @ (u - nominal)
    multiplier = gradient @ row.a / (row.a @ row.a)
    assert multiplier > 0
    np.testing.assert_allclose(gradient, multiplier * row.a, rtol=1e-7)
    input_answer = nominal + (row.b - row.a @ nominal) / (row.a @ row.a) * row.a
    assert np.linalg.norm(u - input_answer) > 1.0


# -- the ECBF ------------------------------------------------------------------------------------------------------


def test_corollary2_message_lists_each_failing_output():
    """``ExponentialCBF.check_initial_state__mutmut_19``: the failing outputs joined wrongly in the message.

    At rest with the three carts together (no spring force) every L_f^k B, k >= 1, vanishes, so by eq. (41)
    y_i = p_1 ... p_i B with p_i = -poles[i-1]: by hand, y_0 = -0.05, y_1 = -0.06, y_2 = -0.0792 for x3 = 3.2 m."""
    plant = gym.make("CartSpring-v0").unwrapped.plant
    ecbf = ExponentialCBF(plant, plant.barrier, CART_POLES)
    with pytest.raises(ValueError, match=r": y_0 = -0\.05, y_1 = -0\.06, y_2 = -0\.0792, y_3 = -0\.114, "):
        ecbf.check_initial_state(np.array([3.2, 3.2, 3.2, 0.0, 0.0, 0.0]), on_failure="raise")


def test_the_corollary2_warning_points_at_the_callers_reset():
    """``ExponentialCBF.check_initial_state__mutmut_36`` (found in the fresh sample): the warning's stacklevel
    dropped, so it named a line inside the wrappers instead of the user's ``reset`` call."""
    safe = cart_filter(backup=None)
    with pytest.warns(Corollary2Warning) as record:
        safe.reset(options={"state": np.array([3.2, 3.2, 3.2, 0.0, 0.0, 0.0])})
    assert record[0].filename == __file__


def test_the_gains_are_the_exact_polynomial_where_python_controls_placement_drifts():
    """``ExponentialCBF.__init____mutmut_62`` (found in the fresh sample): the fallback to the exact gains tested
    with an absolute tolerance of 1, which keeps python-control's placement wherever the gains are below about
    1e9. Four carts (relative degree 8) with the paper's pole pattern: python-control's gains are 3e-8 off in
    relative terms, and K_b must be the coefficients of prod_i (s - p_i), expanded in rational arithmetic by the
    growth benchmark's reference."""
    from benchmarks.growth import exact_gains

    plant = gym.make("CartSpring-v0", n_carts=4).unwrapped.plant
    poles = (-1.2 * (1.0 + 0.1 * np.arange(8))).tolist()
    ecbf = ExponentialCBF(plant, plant.barrier, poles)
    np.testing.assert_allclose(ecbf.gains, exact_gains(poles), rtol=1e-13, atol=0.0)


def test_an_output_exactly_at_minus_the_tolerance_is_not_a_failure():
    """``ExponentialCBF.corollary2_failures__mutmut_5``: ``<=`` for ``<``; the docstring says *below* -tolerance.

    B = -x3 at rest at x3 = 0.5 m: y_0 = -0.5 exactly and y_1 = 1.2 y_0 = -0.6 (eq. 41, B' = 0 at rest)."""
    plant = gym.make("CartSpring-v0").unwrapped.plant
    ecbf = ExponentialCBF(plant, -plant.state_symbols[2], CART_POLES)
    x0 = np.array([0.5, 0.5, 0.5, 0.0, 0.0, 0.0])
    assert ecbf.outputs(x0)[0] == -0.5
    failures = ecbf.corollary2_failures(x0, tolerance=0.5)
    assert 0 not in failures and 1 in failures


# -- the QP --------------------------------------------------------------------------------------------------------


def test_integer_data_give_the_float_answer():
    """``SafetyQP._projection__mutmut_18``: the target kept as integers, so a safe integer target came back as an
    integer array."""
    qp = SafetyQP(1, 1, u_min=[-5.0], u_max=[5.0])
    for target, b in ((np.array([1]), np.array([0])), (np.array([-3]), np.array([1]))):
        result = qp.solve(np.eye(1, dtype=int), target, hard_a=np.array([[2]]), hard_b=b)
        reference = qp.solve(np.eye(1), target.astype(float), hard_a=np.array([[2.0]]), hard_b=b.astype(float))
        assert result.u.dtype == np.float64
        np.testing.assert_array_equal(result.u, reference.u)
        assert result.status == reference.status


def test_a_bound_beyond_the_box_gives_one_least_violating_input_however_far():
    """``SafetyQP.solve__mutmut_116``: the normalised bound clipped to reach + 2 instead of reach + 1.

    solve() clips a bound that the box can never meet to just outside the row's reach, so the relaxed problem is
    the same for every such bound (with a_2 = 1e-7 the penalty leaves u_2 inside the box, where it would move
    with the bound by 2 a_2 per unit otherwise); the violation is still reported in the row's own units."""
    qp = SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0], closed_form=False)
    a = np.array([[1.0, 1e-7]])
    answers = [qp.solve(np.eye(2), np.array([0.2, -0.3]), hard_a=a, hard_b=np.array([b])) for b in (2.5, 60.0)]
    np.testing.assert_array_equal(answers[0].u, answers[1].u)
    assert -0.3 < answers[0].u[1] < 1.0 and abs(answers[0].u[0] - 1.0) < 1e-9  # u_2 moved by the penalty, in the box
    for b, answer in zip((2.5, 60.0), answers):
        assert answer.status == "relaxed" and not answer.feasible
        np.testing.assert_allclose(answer.hard_slack, b - a @ answer.u, rtol=1e-12)


def test_an_unpickled_qp_still_solves_the_relaxed_problem():
    """``SafetyQP.__setstate____mutmut_3`` (found in the fresh sample): the relaxed solver not rebuilt after
    unpickling, so a filter sent to a subprocess (SubprocVecEnv, Ray) failed on its first infeasible step."""
    import pickle

    qp = SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0], closed_form=False)
    a, b = np.array([[1.0, 1e-7]]), np.array([2.5])  # no input in the box meets the row
    reference = qp.solve(np.eye(2), np.array([0.2, -0.3]), hard_a=a, hard_b=b)
    answer = pickle.loads(pickle.dumps(qp)).solve(np.eye(2), np.array([0.2, -0.3]), hard_a=a, hard_b=b)
    assert reference.status == answer.status == "relaxed"
    np.testing.assert_allclose(answer.u, reference.u, rtol=1e-9, atol=1e-12)


def test_a_minimiser_within_the_rounding_allowance_of_a_row_is_returned_as_it_is():
    """``SafetyQP.solve__mutmut_210``: ``>`` for ``>=`` in the test that the cost's minimiser meets every row. A
    minimiser exactly the allowance (1e-12 for an input of size 1) short of its row meets it, and comes back bit
    for bit, as the filter's own polished answers must when filtered again."""
    from wrappers.qp import _MINIMISER_ROUNDING

    qp = SafetyQP(1, 1, u_min=[-5.0], u_max=[5.0], closed_form=False)  # the closed form has no allowance
    result = qp.solve(np.eye(1), np.zeros(1), hard_a=np.array([[1.0]]), hard_b=np.array([_MINIMISER_ROUNDING]))
    assert result.u.tolist() == [0.0] and result.feasible


def test_batch_projection_keeps_an_inert_row_infeasible_beside_a_relaxed_one():
    """``project_onto_halfspace_box__mutmut_225``: the relaxed rows' feasibility overwrote that of a row with no
    input direction (0 . u >= 1 holds for no u) in the same batch."""
    rows = [([0.0, 0.0], 1.0), ([1.0, 1.0], 5.0), ([1.0, 0.0], 0.5)]
    a, b = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    batch = project_onto_halfspace_box(np.zeros((3, 2)), a, b, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    np.testing.assert_array_equal(batch.feasible, [False, False, True])
    np.testing.assert_allclose(batch.slack, [1.0, 3.0, 0.0])
    np.testing.assert_allclose(batch.u[1:], [[1.0, 1.0], [0.5, 0.0]])
    for k in range(3):  # each problem alone, through SafetyQP
        alone = SafetyQP(2, 1, u_min=[-1.0, -1.0], u_max=[1.0, 1.0]).solve(np.eye(2), np.zeros(2), hard_a=a[k:k + 1],
                                                                            hard_b=b[k:k + 1])
        assert alone.feasible == batch.feasible[k]


# -- the certificate -----------------------------------------------------------------------------------------------


def test_printer_writes_code_that_evaluates_to_the_expression():
    """``_Printer._print_Infinity__mutmut_1`` (and its siblings): the generated source for min, max and the
    infinities, evaluated, against sympy's own value."""
    x, y, z = sympy.symbols("x y z", real=True)
    printer = _Printer({"fully_qualified_modules": True, "inline": True})
    values = {x: 0.5, y: -2.0, z: 3.0}
    for expression in (sympy.oo, -sympy.oo, sympy.Max(x, y), sympy.Min(x, y, z), sympy.Max(x, sympy.Min(y, z))):
        code = printer.doprint(expression)
        value = eval(code, {"math": math}, {str(s): v for s, v in values.items()})  # noqa: S307 (our own printer)
        assert value == float(expression.subs(values)), code
    assert printer.doprint(sympy.oo) == "math.inf" and printer.doprint(-sympy.oo) == "-math.inf"


def test_cache_directory_is_the_configured_one(tmp_path, monkeypatch):
    """``_cache_directory__mutmut_19``: an existing cache directory refused, so a fresh temporary one was used."""
    existing = tmp_path / "cache"
    existing.mkdir()
    monkeypatch.setenv("ECBF_CACHE_DIR", str(existing))
    assert cache_directory() == str(existing)
    monkeypatch.setenv("ECBF_CACHE_DIR", str(tmp_path / "new" / "cache"))
    assert cache_directory() == str(tmp_path / "new" / "cache") and (tmp_path / "new" / "cache").is_dir()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("ECBF_CACHE_DIR", str(blocker / "cache"))  # cannot be created: a temporary one instead
    fallback = cache_directory()
    assert fallback != str(blocker / "cache") and Path(fallback).is_dir()


def test_a_generated_module_loads_from_disk_as_it_compiled(monkeypatch):
    """``_compiled_module__mutmut_33`` (and its siblings): the kernels of a certificate are imported once per
    process and kept; this imports them afresh from the cache directory (the in-process table emptied), as a new
    process does, and checks the new module against the kept one."""
    certificate = cart_filter().backup_certificate
    kept = certificate._kernel
    monkeypatch.setattr(kernel_cache, "_MODULES", {})
    fresh = kernel_cache.compiled_module(certificate._source())
    assert fresh is not kept and kernel_cache._MODULES == {fresh.__name__.removeprefix("_ecbf_certificate_"):
                                                                  fresh}
    for state in (np.zeros(6), EDGE, np.array([2.7, 2.8, 2.9, 0.4, 0.4, 0.4])):
        for between in (False, True):
            args = (*certificate._settings[:-1], between)
            assert fresh.certify_state(state, *args)[:2] == kept.certify_state(state, *args)[:2]


def test_the_backup_action_is_saturated_into_asymmetric_bounds():
    """``BackupCertificate.__init____mutmut_65`` (found in the fresh sample): the saturation's centre
    (u_min + u_max) / 3, which only symmetric bounds (centre 0) hide. With bounds [-1, 5] N the compiled backup
    action must stay within them and reach near both ends over states far from rest."""
    base = gym.make("CartSpring-v0").unwrapped
    certificate = BackupCertificate(base.plant, base.sampled_model, base.backup, [base.plant.barrier], [-1.0], [5.0])
    rng = np.random.default_rng(0)
    actions = []
    for x in rng.normal(scale=2.0, size=(200, 6)):
        _, anchor = certificate.plan(x)
        actions.append(certificate._kernel.saturated_law(x, anchor, certificate._centre, certificate._half,
                                                          certificate._fraction)[0])
    assert -1.0 <= min(actions) < -0.9 and 4.5 < max(actions) <= 5.0


def test_a_backup_horizon_that_is_not_a_positive_time_is_named():
    """``BackupCertificate.__init____mutmut_36``: the error raised without its message."""
    for horizon in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match=r"horizon must be a positive finite time \[s\]; got"):
            cart_filter(backup_horizon=horizon)


def test_a_horizon_of_one_period_plans_one_backup_period():
    """``BackupCertificate.__init____mutmut_58`` (found in the fresh sample): at least two backup periods, where a
    horizon of one control period asks for one. The plan is the action's period, then one backup period."""
    base = gym.make("CartSpring-v0").unwrapped
    certificate = BackupCertificate(base.plant, base.sampled_model, base.backup, [base.plant.barrier], [-5.0], [5.0],
                                    horizon=base.dt)
    plan = certificate.plan_barriers(np.zeros(6), np.zeros(1), anchor=certificate.plan(np.zeros(6))[1])
    assert plan.shape == (2, 1)


@pytest.mark.slow
def test_a_backup_that_is_nan_in_one_environment_of_a_batch_is_flagged_there_only():
    """``BackupCertificate.decide_batch__mutmut_46`` (now :meth:`decide` on N states): the backup actions' finiteness
    taken over the whole batch, so
    one environment whose backup law is nan flagged every refused environment invalid. Here the law is nan at
    x1 > 2 m (environment 0) and finite at x1 = 1.5 m (environment 1); both proposals are refused."""
    from tests.test_certificate import _BackupNanFarOut

    env = gym.make("CartSpring-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(env, poles=CART_POLES, backup=_BackupNanFarOut(env.unwrapped))
    certificate = safe.backup_certificate
    states = np.array([[2.5, 2.5, 2.5, 1.0, 1.0, 1.0], [1.5, 2.6, 3.0, 0.4, 0.4, 0.6]])
    anchors = np.array([[2.5], certificate.plan(states[1])[1]])
    certificate.anchors, certificate.has_plans = anchors.copy(), np.array([True, True])
    decision = certificate.decide(states, np.array([[5.0], [5.0]]))
    u, backup, invalid = decision.u, decision.backup, decision.backup_invalid
    assert invalid.tolist() == [True, False] and backup.tolist() == [False, True]
    expected = certificate._kernel.saturated_law(states[1], anchors[1], certificate._centre, certificate._half,
                                                 certificate._fraction)
    np.testing.assert_array_equal(u[1], expected)


def test_an_uncertified_start_warns_with_the_whole_message():
    """``ECBFSafetyWrapper.reset__mutmut_25``: the warning's text garbled. It names the state and what the filter
    does from it, in full."""
    safe = cart_filter()
    with pytest.warns(BackupWarning) as record:
        safe.reset(options={"state": np.array([2.7, 2.8, 2.9, 0.4, 0.4, 0.4])})
    messages = [str(w.message) for w in record if issubclass(w.category, BackupWarning)]
    assert any(re.fullmatch(r"the initial state \[.*\] has no certified backup trajectory: the filter cannot "
                            r"guarantee safety from it \(the backup law is applied from each measured state, and a "
                            r"proposal once it is certified; info\['safety_filter'\]\['certified'\] says when\)", m,
                            flags=re.S) for m in messages), messages


def test_the_certificate_refuses_a_push_at_the_edge_and_accepts_a_brake():
    """The state ``EDGE`` the next tests use: certified, a full push refused, a full brake accepted."""
    certificate = cart_filter().backup_certificate
    assert certificate.reset(EDGE)
    assert certificate.decide(EDGE, np.array([-5.0])).certified
    decision = certificate.decide(EDGE, np.array([5.0]))
    assert decision.backup and decision.certified and decision.u[0] < 5.0


class _NanLaw:
    """A compiled kernel whose backup action is NaN (the rollouts and the rest are the kernel's)."""

    def __init__(self, kernel):
        self._kernel = kernel

    def __getattr__(self, name):
        return getattr(self._kernel, name)

    @staticmethod
    def saturated_law(*_):
        return np.array([np.nan])


def test_a_non_finite_backup_action_is_reported_uncertified_as_a_bool():
    """``BackupCertificate.decide__mutmut_79``: ``certified=None`` (not a bool) when the backup action is NaN; it
    ends up in ``info["safety_filter"]["certified"]``."""
    certificate = cart_filter().backup_certificate
    certificate._kernel = _NanLaw(certificate._kernel)
    assert certificate.reset(EDGE)
    with pytest.warns(BackupWarning, match="not finite"):
        decision = certificate.decide(EDGE, np.array([5.0]))  # refused (see above): the backup would act
    assert decision.certified is False and decision.backup is False and decision.backup_invalid is True
    np.testing.assert_array_equal(decision.u, [5.0])  # the proposal, the one finite action left


@pytest.mark.parametrize("blend_steps", [0, 4])
def test_decide_on_n_states_is_decide_for_each_environment(blend_steps):
    """``BackupCertificate.decide_batch__mutmut_*`` (now :meth:`decide` on N states; only the batched filter's tests
    reach it): N states against one environment at a time, with and without a stored plan, accepted and refused,
    with and without the bisection toward a refused proposal; and ``decide_batch__mutmut_9``: integer proposals kept
    as integers."""
    certificate = cart_filter().backup_certificate
    certificate.blend_steps = blend_steps
    far = np.array([2.2, 2.3, 2.4, 0.1, 0.1, 0.1])
    fast = np.array([2.7, 2.8, 2.9, 0.4, 0.4, 0.4])  # not certified, whatever the action
    states = np.array([far, EDGE, EDGE, fast, EDGE])
    proposals = np.array([[5.0], [5.0], [5.0], [0.0], [-5.0]])
    has_plan = np.array([True, True, False, True, False])
    anchors = np.array([certificate.plan(x)[1] for x in states])
    certificate.anchors, certificate.has_plans = anchors.copy(), has_plan.copy()
    batch = certificate.decide(states, proposals)
    u, backup, certified, invalid, share = (batch.u, batch.backup, batch.certified, batch.backup_invalid,
                                            batch.proposal_share)
    new_anchors, new_plan = certificate.anchors.copy(), certificate.has_plans.copy()
    for k in range(len(states)):
        certificate.anchors, certificate.has_plans = anchors[k:k + 1].copy(), has_plan[k:k + 1].copy()
        one = certificate.decide(states[k], proposals[k].copy())
        np.testing.assert_array_equal(u[k], one.u)
        assert (backup[k], certified[k], invalid[k]) == (one.backup, one.certified, one.backup_invalid)
        assert share[k] == one.proposal_share
        assert new_plan[k] == certificate.has_plan
        if certificate.has_plan:
            np.testing.assert_array_equal(new_anchors[k], certificate.anchor)
    # The cases are the intended ones; with the bisection the refused push at the edge is blended (where a plan
    # stands), nothing is certified from the fast state, and without a plan a refused push gets the backup law.
    np.testing.assert_array_equal(backup, [False, blend_steps == 0, True, True, False])
    assert share[3] == 0.0 and share[2] == 0.0 and (0.0 < share[1] < 1.0 if blend_steps else share[1] == 0.0)
    np.testing.assert_array_equal(certified, [True, True, False, True, True])
    # Integer proposals (a discrete policy's): the same floats, the backup's actions not truncated to integers.
    certificate.anchors, certificate.has_plans = anchors.copy(), has_plan.copy()
    from_integers = certificate.decide(states, proposals.astype(int))
    assert from_integers.u.dtype == np.float64
    np.testing.assert_array_equal(from_integers.u, u)
