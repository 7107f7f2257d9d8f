"""The batched ECBF filter: batched Lie derivatives, the closed-form projection against piqp, and the vector
wrappers against the single-environment ECBFSafetyWrapper at the same states."""

import dataclasses
import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import sympy

from safe_envs import CartSpringParams, cart_spring_plant
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import (
    BatchSafetyFilter,
    Corollary2Warning,
    ECBFSafetyVecEnv,
    ECBFSafetyVectorWrapper,
    ECBFSafetyWrapper,
    SafetyQP,
    build_barriers,
    project_onto_halfspace_box,
)

PAPER_POLES = {
    "CartSpring-v0": list(CART_SPRING_POLES),  # Sec. IV.A
    "ElasticTwoLink-v0": list(ELASTIC_TWO_LINK_POLES),  # Sec. IV.B
}
# Bounds so tight that the ECBF row often cannot be met: the infeasible (relaxed) branch.
TIGHT_BOUNDS = {"CartSpring-v0": {"max_force": 0.05}, "ElasticTwoLink-v0": {"max_torque": 5.0}}
ENV_IDS = list(PAPER_POLES)


def random_states(env_id, count, rng, spread=0.3):
    base = gym.make(env_id).unwrapped
    base.reset(seed=0)
    return base.state + rng.normal(0.0, spread, (count, base.state.size))


# -- batched Lie derivatives and ECBF rows ------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("count", [1, 5, 40])  # below and above the size where numpy broadcasting takes over
def test_rows_match_row_at_each_state(env_id, count):
    plant = gym.make(env_id).unwrapped.plant
    certificate = build_barriers(plant, None, PAPER_POLES[env_id], margin=0.01)[0]
    states = random_states(env_id, count, np.random.default_rng(count))
    rows = certificate.rows(states)
    assert rows.a.shape == (count, plant.n_inputs) and rows.b.shape == (count,)
    assert rows.eta.shape == (count, certificate.relative_degree)
    for k, x in enumerate(states):
        row = certificate.row(x)
        np.testing.assert_allclose(rows.a[k], row.a, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rows.b[k], row.b, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(rows.eta[k], row.eta, rtol=1e-12, atol=1e-12)


def test_evaluate_batch_falls_back_when_the_compiled_function_does_not_broadcast():
    plant = gym.make("ElasticTwoLink-v0").unwrapped.plant
    chain = build_barriers(plant, None, PAPER_POLES["ElasticTwoLink-v0"])[0].lie

    def scalars_only(*x):
        return chain._evaluate(*(math.fsum([value]) for value in x))  # math refuses arrays of more than one entry

    scalar_chain = dataclasses.replace(chain, _evaluate=scalars_only)
    states = random_states("ElasticTwoLink-v0", 32, np.random.default_rng(0))
    for expected, got in zip(chain.evaluate_batch(states), scalar_chain.evaluate_batch(states)):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_evaluate_batch_rejects_a_single_state():
    chain = build_barriers(gym.make("CartSpring-v0").unwrapped.plant, None, PAPER_POLES["CartSpring-v0"])[0].lie
    with pytest.raises(ValueError, match=r"states must have shape \(N, n\)"):
        chain.evaluate_batch(np.zeros(6))


# -- the closed form against piqp ----------------------------------------------------------------------------------


def random_instances(rng, n_inputs, count):
    """Rows, references and boxes covering the branches: safe references, references outside the box, active rows,
    infeasible rows and rows with no input direction."""
    low = -rng.uniform(0.1, 10.0, n_inputs)
    high = rng.uniform(0.1, 10.0, n_inputs)
    a = rng.normal(size=(count, n_inputs)) * rng.choice([1e-3, 1.0, 1e3], size=(count, 1))
    a[rng.random(count) < 0.05] = 0.0  # no input direction
    if n_inputs > 1:
        a[rng.random(count) < 0.1, 0] = 0.0  # one input the row ignores
    reach = np.abs(a) @ np.maximum(-low, high)
    b = rng.uniform(-1.5, 1.5, count) * np.maximum(reach, 1.0)
    reference = rng.uniform(1.5 * low, 1.5 * high, (count, n_inputs))
    return reference, a, b, low, high


def relaxed_objective(u, reference, a, b, penalty=1e6):
    """SafetyQP's relaxed objective (its scaling: unit row, cost ||u - reference||^2 / 2)."""
    norm = np.linalg.norm(a)
    slack = max(0.0, b / norm - a @ u / norm)
    return 0.5 * np.sum((u - reference) ** 2) + penalty * max(1.0, np.abs(reference).max()) * slack + slack**2


@pytest.mark.parametrize("n_inputs", [1, 2, 3])
@pytest.mark.parametrize("seed", range(3))
def test_projection_matches_safety_qp(n_inputs, seed):
    rng = np.random.default_rng(seed)
    reference, a, b, low, high = random_instances(rng, n_inputs, 150)
    batch = project_onto_halfspace_box(reference, a, b, low, high)
    # piqp, not SafetyQP's own closed form for this case (which shares the code under test): an independent solver.
    qp = SafetyQP(n_inputs, n_hard=1, u_min=low, u_max=high, closed_form=False)
    scale = max(np.abs(low).max(), np.abs(high).max())
    seen = set()
    for k in range(len(b)):
        result = qp.solve(np.eye(n_inputs), reference[k], hard_a=a[k:k + 1], hard_b=b[k:k + 1],
                          cost_minimiser=reference[k])
        seen.add(result.status)
        assert batch.status[k] == result.status, k
        assert batch.feasible[k] == result.feasible, k
        row_scale = np.abs(a[k]).sum() * scale + abs(b[k])
        np.testing.assert_allclose(batch.slack[k], result.hard_slack[0], rtol=1e-9, atol=1e-9 * row_scale)
        if result.status == "relaxed":
            # piqp's relaxed problem (penalty 1e6) is ill conditioned and its answer is not polished: up to 1e-3 of
            # the box off along inputs the row hardly uses. The closed form solves the same problem exactly, so its
            # objective is never worse.
            assert relaxed_objective(batch.u[k], reference[k], a[k], b[k]) <= (
                relaxed_objective(result.u, reference[k], a[k], b[k]) + 1e-9 * scale**2
            ), k
        else:
            np.testing.assert_allclose(batch.u[k], result.u, rtol=0.0, atol=1e-9 * scale, err_msg=str(k))
        assert np.all(batch.u[k] >= low) and np.all(batch.u[k] <= high)
        if result.status == "unconstrained":
            np.testing.assert_array_equal(batch.u[k], reference[k])  # a safe reference passes bit for bit
    assert seen == {"unconstrained", "solved", "relaxed"}


def test_projection_with_unbounded_inputs():
    """With no box the projection onto a halfspace is u + max(0, b - a.u) a / |a|^2."""
    rng = np.random.default_rng(0)
    reference, a = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    b = rng.normal(size=50)
    batch = project_onto_halfspace_box(reference, a, b, np.full(2, -np.inf), np.full(2, np.inf))
    step = np.maximum(0.0, b - np.sum(a * reference, axis=1)) / np.sum(a * a, axis=1)
    np.testing.assert_allclose(batch.u, reference + step[:, None] * a, atol=1e-12)
    assert batch.feasible.all()


# -- the batched filter against the single wrapper -----------------------------------------------------------------


def assert_same_as_single(env_id, states, actions, **kwargs):
    """Filter at each state with ECBFSafetyWrapper and all at once with BatchSafetyFilter: same answers."""
    env_kwargs = kwargs.pop("env_kwargs", {})
    single = ECBFSafetyWrapper(gym.make(env_id, **env_kwargs), **kwargs)
    single.reset(seed=0)
    kwargs.pop("plant", None)  # the single wrapper's model, given below
    batch = BatchSafetyFilter(single.plant, single.action_space, env=single.unwrapped, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        batch.start(states)  # each environment's plan starts at its own state, as the single one's does below
        u_batch, report = batch.filter(states, actions)
    scale = float(np.abs(single.action_space.high).max())
    for k, (x, u) in enumerate(zip(states, actions)):
        single.unwrapped.state = x
        if single.backup_certificate is not None:
            single.backup_certificate.reset(x)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            u_single, expected = single.filter(u)
        got = report.for_env(k)
        assert set(got) == set(expected)
        for flag in ("intervened", "feasible", "status", "nominal_invalid", "backup", "certified", "backup_invalid",
                     "proposal_share"):
            if flag not in expected:
                continue
            assert got[flag] == expected[flag], (k, flag, got, expected)
        # piqp's relaxed (infeasible) answers are not polished: only about 1e-6 of the bounds accurate.
        tolerance = 1e-6 if expected["status"] == "relaxed" else 1e-9
        np.testing.assert_allclose(u_batch[k], u_single, rtol=0.0, atol=tolerance * scale, err_msg=str(k))
        np.testing.assert_array_equal(got["u_nominal"], expected["u_nominal"])
        np.testing.assert_allclose(got["barriers"], expected["barriers"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got["barrier_slack"], expected["barrier_slack"], rtol=1e-8,
                                   atol=1e-9 * (1.0 + np.abs(expected["barrier_slack"]).max()) * scale)
        if (expected["status"] == "unconstrained" and not expected["nominal_invalid"]
                and expected.get("proposal_share", 1.0) == 1.0):  # the QP's answer, applied
            np.testing.assert_array_equal(u_batch[k], u)
    return report


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("tight, blend_steps, between", [(False, 0, False), (True, 0, False), (False, 3, False),
                                                         (False, 3, True)],
                         ids=["paper_bounds", "tight_bounds", "blend", "blend_between_samples"])
@pytest.mark.slow
def test_batch_matches_single_wrapper(env_id, tight, blend_steps, between):
    rng = np.random.default_rng(1)
    env_kwargs = TIGHT_BOUNDS[env_id] if tight else {}
    high = gym.make(env_id, **env_kwargs).action_space.high
    states = random_states(env_id, 60, rng)
    actions = rng.uniform(-2.0, 2.0, (60, high.size)) * high  # many outside the box, many pushing
    actions[:5] = high  # full push
    if blend_steps and env_id == "CartSpring-v0":
        # Far from the limit but so fast that the backup can only just brake within its horizon (from a constant
        # -5 N push): the QP leaves the push as it is, the certificate refuses it and certifies a blend.
        states[0] = [-19.6696, -15.7701, -13.1806, -5.4334, -6.41, -10.2066]
        actions[0] = -high
    actions[5:8] = np.nan
    actions[8, 0] = np.inf
    report = assert_same_as_single(env_id, states, actions, poles=PAPER_POLES[env_id], env_kwargs=env_kwargs,
                                   backup_blend_steps=blend_steps, certificate_between_samples=between)
    if blend_steps and env_id == "CartSpring-v0":  # the refused push was blended, the same in the batch
        assert 0 < report.proposal_share[0] < 1
    statuses = set(report.status)
    assert "solved" in statuses
    if tight:
        assert "relaxed" in statuses
    assert report.nominal_invalid[5:9].all() and not report.nominal_invalid[9:].any()


def test_batch_falls_back_to_piqp_for_several_barriers():
    rng = np.random.default_rng(2)
    states = random_states("CartSpring-v0", 30, rng, spread=0.5)
    actions = rng.uniform(-10.0, 10.0, (30, 1))
    poles = [[-2.0, -2.5], PAPER_POLES["CartSpring-v0"]]
    report = assert_same_as_single("CartSpring-v0", states, actions, barrier=[lambda x: 1.0 - x[0], None],
                                   poles=poles)
    assert report.barriers.shape == report.barrier_slack.shape == (30, 2)


def test_batch_falls_back_to_piqp_for_the_output_metric():
    rng = np.random.default_rng(3)
    states = random_states("ElasticTwoLink-v0", 20, rng)
    actions = rng.uniform(-600.0, 600.0, (20, 2))
    assert_same_as_single("ElasticTwoLink-v0", states, actions, poles=PAPER_POLES["ElasticTwoLink-v0"],
                          metric="output")


def test_batch_takes_non_finite_rows_as_infeasible_as_the_single_wrapper():
    """Cart 1 below 1 m with a term not real where x2 < -1 m: at half the states the row's bound is NaN. Those get
    the single wrapper's answer (the least-violating action, flagged), the others the closed form's."""
    rng = np.random.default_rng(7)
    states = random_states("CartSpring-v0", 12, rng)
    states[::2, 1] = -1.5
    actions = rng.uniform(-10.0, 10.0, (12, 1))
    report = assert_same_as_single("CartSpring-v0", states, actions, poles=[-2.0, -2.5], backup=None,
                                   barrier=lambda x: 1.0 - x[0] - 0.01 * sympy.sqrt(x[1] + 1.0))
    assert (report.status[::2] == "non-finite").all() and not report.feasible[::2].any()
    assert "non-finite" not in set(report.status[1::2]) and np.isfinite(report.u_safe).all()
    # Along the finite input entry, -1 / m_1: full braking (piqp's relaxed answer, to its tolerance).
    np.testing.assert_allclose(report.u_safe[::2], -5.0, atol=1e-7)


# -- the Gymnasium vector wrapper ----------------------------------------------------------------------------------


def sync_envs(env_id="CartSpring-v0", num_envs=8, **env_kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync", **env_kwargs)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.slow
def test_vector_wrapper_matches_single_wrapper_at_its_states(env_id):
    rng = np.random.default_rng(4)
    envs = sync_envs(env_id, num_envs=20)
    safe = ECBFSafetyVectorWrapper(envs, poles=PAPER_POLES[env_id])
    safe.reset(seed=0)
    states = random_states(env_id, 20, rng)
    for env, x in zip(envs.unwrapped.envs, states):
        env.unwrapped.state = x
    np.testing.assert_array_equal(safe.states(), states)
    high = envs.single_action_space.high
    actions = rng.uniform(-2.0, 2.0, (20, high.size)) * high
    u_safe, report = safe.filter(actions)
    expected = assert_same_as_single(env_id, states, actions, poles=PAPER_POLES[env_id])
    np.testing.assert_array_equal(report.u_safe, expected.u_safe)


def pushes(rng, count):
    """Nominal forces [N] that mostly push toward the limit, often beyond the 5 N box. Unfiltered (clipped to the
    box), x3 first passes 3.15 m after about 3.3 s: the 4 s episodes below breach without the filter."""
    return rng.uniform(0.0, 10.0, (count, 1))


def test_pushes_on_four_cart_springs_are_safe_and_breach_unfiltered():
    envs = sync_envs(num_envs=4, horizon=4.0)
    safe = ECBFSafetyVectorWrapper(envs, poles=PAPER_POLES["CartSpring-v0"])
    raw = sync_envs(num_envs=4, horizon=4.0)  # the negative control: the same actions without the filter
    rng = np.random.default_rng(0)
    obs, _ = safe.reset(seed=0)
    raw.reset(seed=0)
    assert obs.shape == (4, 6)
    interventions, unfiltered_cost = 0, 0.0
    for _ in range(envs.unwrapped.envs[0].unwrapped.n_steps + 5):  # past the truncation: autoreset included
        actions = pushes(rng, 4)
        with warnings.catch_warnings():
            warnings.simplefilter("error", Corollary2Warning)  # checked at the autoreset, and at rest it holds
            obs, rewards, terminations, truncations, info = safe.step(actions)
        report = info["safety_filter"]
        assert info["_safety_filter"].all() and report["_u_safe"].all()
        assert report["u_safe"].shape == (4, 1) and report["intervened"].dtype == bool
        assert np.all(np.abs(report["u_safe"]) <= 5.0)
        assert not np.any(info["cost"][info["_cost"]])
        unchanged = report["status"] == "unconstrained"
        np.testing.assert_array_equal(report["u_safe"][unchanged], actions[unchanged])  # bit for bit
        interventions += int(report["intervened"].sum())
        raw_info = raw.step(np.clip(actions, -5.0, 5.0))[4]
        unfiltered_cost += float(np.sum(raw_info["cost"][raw_info["_cost"]]))
    assert interventions > 0
    assert unfiltered_cost > 0


def test_vector_wrapper_nan_and_wrong_shape():
    safe = ECBFSafetyVectorWrapper(sync_envs(num_envs=4), poles=PAPER_POLES["CartSpring-v0"])
    safe.reset(seed=0)
    actions = np.array([[1.0], [np.nan], [-np.inf], [0.5]])
    with pytest.warns(RuntimeWarning, match="not finite"):
        _, _, _, _, info = safe.step(actions)
    report = info["safety_filter"]
    np.testing.assert_array_equal(report["nominal_invalid"], [False, True, True, False])
    assert report["intervened"][1] and report["intervened"][2]
    assert np.all(np.isfinite(safe.states()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        safe.step(actions)
    before = safe.states()
    with pytest.raises(ValueError, match=r"actions must have shape \(4, 1\)"):
        safe.step(np.zeros((4, 2)))
    np.testing.assert_array_equal(safe.states(), before)


def test_vector_wrapper_checks_corollary2_at_reset():
    fast_toward_limit = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 2.0])
    safe = ECBFSafetyVectorWrapper(sync_envs(num_envs=2), poles=PAPER_POLES["CartSpring-v0"])
    with pytest.warns(Corollary2Warning, match="y_1"):
        safe.reset(options={"state": fast_toward_limit})


def test_vector_wrapper_filters_with_a_given_model():
    """plant= builds every sub-environment's rows from one model, as in the single wrapper; without it, sub-
    environments with different plants are refused."""
    model = cart_spring_plant(CartSpringParams(masses=(1.2, 1.0, 0.8), x3_max=3.1))
    mixed = gym.vector.SyncVectorEnv([lambda: gym.make("CartSpring-v0"), lambda: gym.make("CartSpring-v0", x3_max=3.0)])
    with pytest.raises(ValueError, match="sub-environment 1 has a different plant"):
        ECBFSafetyVectorWrapper(mixed, poles=PAPER_POLES["CartSpring-v0"])
    safe = ECBFSafetyVectorWrapper(mixed, poles=PAPER_POLES["CartSpring-v0"], plant=model)
    safe.reset(seed=0)
    assert safe.batch_filter.plant is model
    rng = np.random.default_rng(6)
    states = random_states("CartSpring-v0", 2, rng)
    for env, x in zip(mixed.envs, states):
        env.unwrapped.state = x
    actions = np.array([[5.0], [4.0]])
    report = assert_same_as_single("CartSpring-v0", states, actions, poles=PAPER_POLES["CartSpring-v0"], plant=model)
    np.testing.assert_array_equal(safe.filter(actions)[1].u_safe, report.u_safe)


def pendulum_model():
    """Pendulum-v1's continuous model with the angle limit 0.25 rad (examples/pendulum_angle_limit.py)."""
    import sympy

    from safe_envs import ControlAffinePlant

    theta, omega = sympy.symbols("theta omega", real=True)
    return ControlAffinePlant("Pendulum", (theta, omega), sympy.Matrix([omega, 15 * sympy.sin(theta)]),
                              sympy.Matrix([0, 3]), 0.25 - theta)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_wrapper_filters_environments_without_a_plant_given_one(mode):
    """Pendulum-v1 reveals no plant: refused with both ways out named; with plant= the batched filter gives the
    single wrapper's actions at the sub-environments' states (read from env.unwrapped.state, in the workers for
    async)."""
    envs = gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode=mode)
    try:
        with pytest.raises(TypeError, match="sub-environment 0 reveals no 'plant'; give the model as plant=.*or use"):
            ECBFSafetyVectorWrapper(envs, poles=[-4.0, -4.4])
        settings = dict(plant=pendulum_model(), barrier=[None, lambda x: 0.25 + x[0]], poles=[[-4.0, -4.4]] * 2,
                        backup=None)
        safe = ECBFSafetyVectorWrapper(envs, **settings)
        safe.reset(seed=0, options={"x_init": 0.1, "y_init": 0.5})
        single = ECBFSafetyWrapper(gym.make("Pendulum-v1"), **settings)
        single.reset(seed=0, options={"x_init": 0.1, "y_init": 0.5})
        push = np.full((2, 1), 2.0)
        for _ in range(20):
            states = safe.states()
            u_safe, _ = safe.filter(push)
            for x, u in zip(states, u_safe):
                single.unwrapped.state = x
                np.testing.assert_allclose(single.filter(push[0])[0], u, rtol=0, atol=1e-12)
            safe.step(push.astype(np.float32))
        assert (np.abs(safe.states()[:, 0]) <= 0.25).all() and (u_safe < 2.0).all()  # the filter acted
    finally:
        envs.close()


def test_vector_wrapper_rejects_vector_envs_it_cannot_read_states_from():
    """In-process and worker-process vector envs are supported (tests/test_portability.py); others are refused."""

    class OtherVectorEnv(gym.vector.VectorEnv):
        num_envs = 2

    with pytest.raises(TypeError, match="supports gymnasium.vector.SyncVectorEnv and AsyncVectorEnv"):
        ECBFSafetyVectorWrapper(OtherVectorEnv(), poles=PAPER_POLES["CartSpring-v0"])


# -- the stable-baselines3 wrapper ---------------------------------------------------------------------------------


def test_sb3_vec_env_wrapper_is_safe_and_reports_per_env():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    venv = ECBFSafetyVecEnv(make_vec_env("CartSpring-v0", n_envs=4, env_kwargs={"horizon": 4.0}),
                            poles=PAPER_POLES["CartSpring-v0"])
    raw = make_vec_env("CartSpring-v0", n_envs=4, env_kwargs={"horizon": 4.0})  # the negative control
    venv.reset()
    raw.reset()
    rng = np.random.default_rng(5)
    intervened, unfiltered_cost = 0, 0.0
    for _ in range(850):  # past the 800-step horizon: SB3's automatic reset included
        actions = pushes(rng, 4).astype(np.float32)
        _, _, _, infos = venv.step(actions)
        assert len(infos) == 4
        for info in infos:
            report = info["safety_filter"]
            assert info["cost"] == 0.0
            assert isinstance(report["feasible"], bool) and isinstance(report["status"], str)
            assert report["u_safe"].shape == (1,) and abs(report["u_safe"][0]) <= 5.0
            intervened += report["intervened"]
        unfiltered_cost += sum(info["cost"] for info in raw.step(np.clip(actions, -5.0, 5.0))[3])
    assert intervened > 0
    assert unfiltered_cost > 0


def test_sb3_vec_env_wrapper_never_passes_a_nan_nominal():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    venv = ECBFSafetyVecEnv(make_vec_env("CartSpring-v0", n_envs=3), poles=PAPER_POLES["CartSpring-v0"])
    venv.reset()
    actions = np.array([[1.0], [np.nan], [np.inf]], dtype=np.float32)
    with pytest.warns(RuntimeWarning, match="not finite"):
        _, _, _, infos = venv.step(actions)
    assert [info["safety_filter"]["nominal_invalid"] for info in infos] == [False, True, True]
    assert all(np.isfinite(info["safety_filter"]["u_safe"]).all() for info in infos)
    assert infos[1]["safety_filter"]["intervened"] and np.isfinite(venv.states()).all()


@pytest.mark.slow
def test_importing_wrappers_does_not_import_stable_baselines3():
    """stable-baselines3 (and torch) take seconds to import: only the SB3 wrapper's first use pulls them in."""
    check = "import sys, wrappers; assert 'stable_baselines3' not in sys.modules; wrappers.ECBFSafetyVecEnv"
    subprocess.run([sys.executable, "-c", check], check=True)
