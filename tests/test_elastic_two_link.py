"""ElasticTwoLink-v0: the dynamics of eqs. (47)-(48), exact Lie derivatives, and filtered closed loops."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import scipy.integrate

import safe_envs  # noqa: F401
from agents import CLFQP, ECBFCLFQP, rollout
from safe_envs import ElasticTwoLinkEnv
from safe_envs.paper import ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyWrapper, lie_derivatives

PAPER_POLES = list(ELASTIC_TWO_LINK_POLES)
M1 = M2 = L1 = L2 = 1.0
C1 = C2 = 0.5
I1 = I2 = 1.0 / 12
JM, K, XI, G0 = 0.1, 100.0, 1.0, 9.81


def make(**kwargs) -> ElasticTwoLinkEnv:
    return gym.make("ElasticTwoLink-v0", **kwargs).unwrapped


DEFAULTS = dict(link_length_1=L1, link_mass_1=M1, link_mass_2=M2, link_com_1=C1, link_com_2=C2, link_inertia_1=I1,
                link_inertia_2=I2, motor_inertia=JM, stiffness=K, gravity=G0)


def mass_matrix(theta, p=DEFAULTS):
    m1, m2, l1, c1, c2 = p["link_mass_1"], p["link_mass_2"], p["link_length_1"], p["link_com_1"], p["link_com_2"]
    i1, i2 = p["link_inertia_1"], p["link_inertia_2"]
    c = np.cos(theta[1])
    d11 = m1 * c1**2 + i1 + m2 * (l1**2 + c2**2 + 2 * l1 * c2 * c) + i2
    d12 = m2 * (c2**2 + l1 * c2 * c) + i2
    return np.array([[d11, d12], [d12, m2 * c2**2 + i2]])


def lagrangian_accelerations(x, tau, damping=XI, p=DEFAULTS):
    """theta'' and theta_m'' from the Lagrangian written independently (velocity-product terms by hand), for the
    parameters ``p`` by the environment's names."""
    theta, theta_m, w = x[:2], x[2:4], x[4:6]
    m1, m2, l1, c1, c2 = p["link_mass_1"], p["link_mass_2"], p["link_length_1"], p["link_com_1"], p["link_com_2"]
    k, g0, jm = p["stiffness"], p["gravity"], p["motor_inertia"]
    h = m2 * l1 * c2 * np.sin(theta[1])
    # Coriolis and centrifugal torques, from dD/dtheta2 = [[-2h, -h], [-h, 0]].
    velocity_terms = np.array([-h * (2 * w[0] * w[1] + w[1] ** 2), h * w[0] ** 2])
    gravity = np.array([
        (m1 * c1 + m2 * l1) * g0 * np.sin(theta[0]) + m2 * c2 * g0 * np.sin(theta[0] + theta[1]),
        m2 * c2 * g0 * np.sin(theta[0] + theta[1]),
    ])
    joint = -k * (theta - theta_m) - damping * w
    link = np.linalg.solve(mass_matrix(theta, p), joint - velocity_terms - gravity)
    motor = (k * (theta - theta_m) + tau) / jm
    return link, motor


def energy(x):
    theta, theta_m, w, wm = x[:2], x[2:4], x[4:6], x[6:8]
    kinetic = 0.5 * w @ mass_matrix(theta) @ w + 0.5 * JM * wm @ wm
    potential = -(M1 * C1 + M2 * L1) * G0 * np.cos(theta[0]) - M2 * C2 * G0 * np.cos(theta[0] + theta[1])
    return kinetic + potential + 0.5 * K * np.sum((theta - theta_m) ** 2)


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    return [np.concatenate([rng.uniform(-np.pi, np.pi, 4), rng.uniform(-2, 2, 4)]) for _ in range(n)]


def test_registered_and_defaults():
    env = gym.make("safe_envs:ElasticTwoLink-v0").unwrapped
    assert isinstance(env, ElasticTwoLinkEnv)
    obs, info = env.reset()
    np.testing.assert_allclose(obs, [-np.pi, 0, -np.pi, 0, 0, 0, 0, 0])
    assert info["barrier"] == pytest.approx(2.0 + 1.0) and env.n_steps == 30000
    assert env.params.com_1 == 0.5 and env.params.inertia_2 == pytest.approx(1 / 12)


@pytest.mark.parametrize("x", random_states(5))
def test_dynamics_match_an_independent_lagrangian(x):
    plant = make().plant
    tau = np.array([3.0, -7.0])
    derivative = plant.dynamics(x, tau)
    link, motor = lagrangian_accelerations(x, tau)
    np.testing.assert_allclose(derivative[:4], x[4:], atol=1e-12)
    np.testing.assert_allclose(derivative[4:6], link, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(derivative[6:], motor, rtol=1e-12)


def test_the_parametric_form_is_the_plant_at_other_parameters():
    """The plant's f(x, theta), g(x, theta) at parameters off the defaults against the plant built with them and
    against the Lagrangian above (what a declared model error on the arm bounds)."""
    import sympy

    plant = make().plant
    parametric = plant.parametric
    assert set(parametric.symbols) == set(plant.parameters)
    names = list(parametric.symbols)
    theta = [parametric.symbols[name] for name in names]
    f = sympy.lambdify((*plant.state_symbols, *theta), list(parametric.drift))
    g = sympy.lambdify((*plant.state_symbols, *theta), parametric.input_matrix)
    rng = np.random.default_rng(4)
    values = {name: plant.parameters[name] * (1 + rng.uniform(-0.2, 0.2)) for name in names}  # every one moved
    other = make(**values).plant
    assert other.parameters == pytest.approx(values, rel=1e-15)
    for x in random_states(5, seed=1):
        row = [values[name] for name in names]
        np.testing.assert_allclose(np.ravel(f(*x, *row)), other.f(x), rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(np.asarray(g(*x, *row), float), other.g(x), rtol=1e-12)
    # The formulas themselves, off the defaults (where the centres of mass, the inertias and the two masses differ,
    # so that a swapped symbol shows), against the Lagrangian written independently above.
    tau = np.array([1.5, -2.0])
    for x in random_states(3, seed=9):
        row = [values[name] for name in names]
        link, motor = lagrangian_accelerations(x, tau, damping=values["damping"], p=values)
        rate = np.ravel(f(*x, *row)) + np.asarray(g(*x, *row), float) @ tau
        np.testing.assert_allclose(rate[4:], np.concatenate([link, motor]), rtol=1e-10, atol=1e-9)


def test_energy_is_conserved_without_damping_or_input():
    env = make(damping=0.0, dt=0.0005)
    x0 = np.array([0.5, -1.0, 0.4, -0.8, 1.0, -0.5, 0.0, 2.0])
    env.reset(options={"state": x0})
    for _ in range(2000):
        env.step(np.zeros(2))
    assert abs(energy(env.state) - energy(x0)) < 1e-6 * abs(energy(x0))


def test_rk4_step_against_tight_integration():
    env = make(dt=0.001, substeps=2)
    x0 = random_states(1, seed=3)[0]
    tau = np.array([20.0, -10.0])
    env.reset(options={"state": x0})
    for _ in range(100):
        env.step(tau)
    reference = scipy.integrate.solve_ivp(lambda t, s: env.plant.dynamics(s, tau), (0, 0.1), x0,
                                          rtol=1e-12, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(env.state, reference, atol=1e-8)


@pytest.mark.parametrize("x", random_states(4, seed=1))
def test_lie_derivatives_of_the_end_effector_height(x):
    """Relative degree 4; L_f B, L_f^2 B and the input row by hand; L_f^3, L_f^4 by finite differences."""
    env = make(p2y_min=-0.7)
    plant = env.plant
    chain = lie_derivatives(plant, plant.barrier)
    assert chain.relative_degree == 4
    eta, lie_f_4, lie_g = chain(x)
    theta, w = x[:2], x[4:6]
    s1, s12 = np.sin(theta[0]), np.sin(theta[0] + theta[1])
    c1, c12 = np.cos(theta[0]), np.cos(theta[0] + theta[1])
    gradient = np.array([L1 * s1 + L2 * s12, L2 * s12])  # d p2y / d theta
    hessian = np.array([[L1 * c1 + L2 * c12, L2 * c12], [L2 * c12, L2 * c12]])
    link, _ = lagrangian_accelerations(x, np.zeros(2))
    assert eta[0] == pytest.approx(-L1 * c1 - L2 * c12 + 0.7)
    assert eta[1] == pytest.approx(gradient @ w)
    assert eta[2] == pytest.approx(w @ hessian @ w + gradient @ link, rel=1e-9)
    # The torque reaches B'''' through the springs: L_g L_f^3 B = grad B . D^{-1} k / J_m.
    np.testing.assert_allclose(lie_g, gradient @ np.linalg.inv(mass_matrix(theta)) * K / JM, rtol=1e-9)
    f = plant.f(x)
    h = 1e-6

    def along_f(k):
        return (chain(x + h * f)[0][k] - chain(x - h * f)[0][k]) / (2 * h) if k < 4 else None

    assert along_f(2) == pytest.approx(eta[3], rel=1e-6, abs=1e-5)
    forward, backward = chain(x + h * f), chain(x - h * f)
    # L_f^4 B = d/dt L_f^3 B along f; L_f^3 B is the last entry of eta.
    assert (forward[0][3] - backward[0][3]) / (2 * h) == pytest.approx(lie_f_4, rel=1e-5, abs=1e-3)


def test_outputs_have_relative_degree_four_and_the_decoupling_matrix():
    plant = make().plant
    x = random_states(1, seed=4)[0]
    rows = []
    for y in plant.output:
        chain = lie_derivatives(plant, y)
        assert chain.relative_degree == 4
        rows.append(chain(x)[2])
    np.testing.assert_allclose(np.array(rows), np.linalg.inv(mass_matrix(x[:2])) * K / JM, rtol=1e-9)


def test_bad_input_leaves_state():
    env = make()
    env.reset()
    before = env.state.copy()
    for action in (np.zeros(3), np.array([np.nan, 0.0]), np.zeros((2, 1))):
        with pytest.raises(ValueError, match="action must"):
            env.step(action)
    with pytest.raises(ValueError, match=r'options\["state"\] must have shape \(8,\)'):
        env.reset(options={"state": np.zeros(6)})
    np.testing.assert_array_equal(env.state, before)
    with pytest.raises(ValueError, match="stiffness must be positive"):
        ElasticTwoLinkEnv(stiffness=-1.0)
    with pytest.raises(ValueError, match="substeps must be a positive integer"):
        ElasticTwoLinkEnv(substeps=0)


@pytest.mark.slow
def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(make())
        check_env(ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=PAPER_POLES))


def perturbed_starts(n_starts, seed=0):
    """The upright start and n_starts - 1 starts moved by about 1e-9 in every state."""
    rng = np.random.default_rng(seed)
    initial = make().initial_state
    return [initial + (1e-9 * rng.standard_normal(8) if index else 0.0) for index in range(n_starts)]


@pytest.mark.slow
def test_clf_qp_swings_through_the_bottom():
    """Fig. 4's CLF-QP (the negative control of the filtered runs below): the swing through the bottom, over the
    upright start and one moved by 1e-9 (the loop is chaotic), in its first 3 s. Every run goes below the -1 m
    limit, and most pass near -2 m (the reference gives -1.98): measured over 13 starts for 15 s, 11 below -1.9 and
    the others at -1.61 and -1.76. Where the default start ends (theta_d) is in docs/results.md's Fig. 4 table."""
    lowest = []
    for x0 in perturbed_starts(2):
        env = gym.make("ElasticTwoLink-v0", horizon=3.0)
        trajectory = rollout(env, CLFQP(env), options={"state": x0})
        assert trajectory.violations > 0 and trajectory.feasible.all()
        lowest.append(end_effector_heights(env, trajectory).min())
    assert max(lowest) < -1.5 and sum(height < -1.9 for height in lowest) >= 1


def end_effector_heights(env, trajectory):
    return np.array([env.unwrapped.end_effector(x)[1] for x in trajectory.states])


FAST_POLES = [-40.0, -44.0, -48.0, -80.0]  # 8 times the paper's


def random_torques(amplitude, seed):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-amplitude, amplitude, 2)


@pytest.mark.parametrize("p2y_min, seed", [(-1.0, 1), (-0.5, 2)])
@pytest.mark.slow
def test_filter_keeps_random_policy_above_the_limit(p2y_min, seed):
    """Uniform random torques up to 60 N m (a tenth of the range), new each 0.5 ms, from the upright start.

    The arm falls from the top; around such a policy the filter needs poles faster than the paper's (which are for
    the ECBF-CLF-QP's controlled swing) and the output metric, plus the 5 mm sampling margin.
    """
    env = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=4.0)
    safe = ECBFSafetyWrapper(env, poles=FAST_POLES, metric="output", margin=0.005, backup=None)  # the bare recipe
    trajectory = rollout(safe, random_torques(60.0, seed))
    assert trajectory.violations == 0 and np.all(np.isfinite(trajectory.states))
    assert trajectory.feasible.all() and trajectory.intervened.any()
    raw = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=4.0)
    assert rollout(raw, random_torques(60.0, seed)).violations > 0  # the test is not vacuous


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("p2y_min", [-1.0, -0.5])
@pytest.mark.slow
def test_filter_keeps_full_range_random_policy_above_the_limit(p2y_min, seed):
    """Uniform random torques over the whole +-600 N m range, new each 0.5 ms, over three seeds at each limit
    (docs/reliability.md's claim; unfiltered, 726 to 2795 steps below the limit in the 4 s).

    On their own such torques spin the motors up faster than the ECBF, with the same bound, can take the energy out
    (the QP turns infeasible and the arm falls through). Two more barriers, |dtheta_m| <= 30 rad/s (relative degree
    1), bound the motors' speed, which is the part of the state the end-effector barrier does not see until late;
    with them the QP stays feasible and the limit holds.
    """
    env = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=4.0)
    motor_speed_limits = [lambda x: 30.0**2 - x[6] ** 2, lambda x: 30.0**2 - x[7] ** 2]
    safe = ECBFSafetyWrapper(env, barrier=[None, *motor_speed_limits], poles=[FAST_POLES, [-20.0], [-20.0]],
                             margin=[0.005, 0.0, 0.0], backup=None)  # the bare ECBF's recipe
    assert [c.relative_degree for c in safe.certificates] == [4, 1, 1]
    trajectory = rollout(safe, random_torques(600.0, seed))
    assert trajectory.violations == 0 and trajectory.feasible.all()
    assert np.abs(trajectory.states[:, 6:]).max() <= 30.0 + 1e-6
    raw = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=4.0)
    assert rollout(raw, random_torques(600.0, seed)).violations > 0


@pytest.mark.parametrize("p2y_min, moved", [(-1.0, False), (-0.5, True)])
@pytest.mark.slow
def test_filter_keeps_the_clf_qp_above_the_limit(p2y_min, moved):
    """The CLF-QP, which swings through the bottom, under the wrapper with the output metric, through the bottom (5 s),
    from the default start (at -1.0 m) and one moved by about 1e-9 (at -0.5 m): each run stays above the limit with
    every row feasible.

    The closed loop is chaotic at that scale in where the swing ends (measured over 8 s: one of the two starts turns
    past theta1 = 2.5 rad by 8 s at -1.0 m, none at -0.5 m), not in how close it rides the limit (5.1-5.3 mm above it
    in all four runs of both starts at both levels, the 5 mm sampling margin; without the margin it rides with
    breaches of about 0.2 mm). Unfiltered, the CLF-QP falls through the limit within 3 s.
    """
    rng = np.random.default_rng(0)
    for index in [1] if moved else [0]:
        env = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=5.0)
        safe = ECBFSafetyWrapper(env, poles=PAPER_POLES, metric="output", margin=0.005, backup=None)  # bare recipe
        x0 = env.unwrapped.initial_state + (1e-9 * rng.standard_normal(8) if index else 0.0)
        trajectory = rollout(safe, CLFQP(safe), options={"state": x0})
        assert trajectory.violations == 0 and end_effector_heights(safe, trajectory).min() >= p2y_min
        assert trajectory.feasible.all() and trajectory.intervened.any()
    unfiltered = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=3.0)
    assert rollout(unfiltered, CLFQP(unfiltered)).violations > 0


@pytest.mark.slow
def test_filter_keeps_the_clf_qp_above_the_limit_with_an_elbow_limit():
    """CLF-QP under the certified wrapper with the built-in limit and a user elbow limit |theta2| <= 0.1 rad
    (relative degree 4), for 3 s: alone the CLF-QP bends the elbow to 0.40 rad; filtered it rides the elbow limit.

    The bare ECBF (backup=None) is not asserted either way: about 2.1 s in, its elbow row can become infeasible
    within the torque bound, and whether it does depends on rounding (on some machines it then loses the elbow)."""
    env = gym.make("ElasticTwoLink-v0", p2y_min=-1.0, horizon=3.0)
    safe = ECBFSafetyWrapper(env, barrier=[None, lambda x: 0.1**2 - x[1] ** 2], poles=[PAPER_POLES, PAPER_POLES],
                             metric="output")
    trajectory = rollout(safe, CLFQP(safe))
    assert np.all(np.isfinite(trajectory.states))
    assert end_effector_heights(safe, trajectory).min() >= -1.0 - 1e-6
    elbow = np.abs(trajectory.states[:, 1]).max()
    assert 0.09 < elbow <= 0.1 + 1e-6  # it approaches the elbow limit and holds it
    assert np.abs(rollout(env, CLFQP(env)).states[:, 1]).max() > 0.3  # unfiltered, the elbow goes far past it


@pytest.mark.slow
def test_fig4_ecbf_clf_qp_at_the_lower_limit():
    """The paper's ECBF-CLF-QP of Fig. 4 (constant target, its poles, 5 mm margin) at p2_min = -1 from its upright
    start, through the bottom of its swing (6 s; the lowest point comes at 4.4 s): p2y >= p2_min throughout with
    every QP feasible, and the filter lets it use the room (it rides within 5 cm of the limit).

    Safety and riding the limit only: where this closed loop ends is chaotic at the scale of 1e-9 in its start, so
    reaching theta_d is measured by the script over perturbed starts (``python scripts/reproduce_fig4.py
    --perturbed-starts 10``, docs/results.md: 38 of 40 safe, 32 within 0.25 rad of theta_d)."""
    env = gym.make("ElasticTwoLink-v0", p2y_min=-1.0, horizon=6.0)
    trajectory = rollout(env, ECBFCLFQP(env, poles=PAPER_POLES, margin=0.005, reference=None))
    assert np.all(np.isfinite(trajectory.actions)) and np.all(np.isfinite(trajectory.states))
    assert trajectory.violations == 0 and trajectory.feasible.all()
    lowest = end_effector_heights(env, trajectory).min()
    assert -1.0 <= lowest <= -1.0 + 0.05


@pytest.mark.slow
def test_limit_aware_ecbf_clf_qp_reaches_theta_d_at_the_tightest_limit():
    """The default ECBF-CLF-QP (a reference planned against the barrier, poles twice the paper's, the certificate
    behind it) from a perturbed start at the tightest limit of the issue's range, -0.3 m: the run stays above the
    limit with every QP feasible and is within 0.1 rad of theta_d by 9.5 s (docs/results.md measures 10 starts at eight
    limits over 15 s: all within 0.1 rad by 8.6 s but one, by 13.3 s; the loose limits' fast moves are bounded as
    tests/test_reference.py checks). The limit leaves the end effector 0.3 m of room at the bottom, where the
    straight path would take it 1.7 m below the limit (tests/test_reference.py), and the CLF-QP, unfiltered, falls
    through it (test_clf_qp_swings_through_the_bottom).
    """
    poles, p2y_min = [2.0 * p for p in PAPER_POLES], -0.3
    for x0 in perturbed_starts(2, seed=7)[1:]:  # the moved start (the default one: docs/results.md)
        env = gym.make("ElasticTwoLink-v0", p2y_min=p2y_min, horizon=9.5)
        controller = ECBFCLFQP(env, poles=poles, margin=0.005)
        trajectory = rollout(env, controller, options={"state": x0})
        assert controller.tracked is not None  # the planned reference, not the constant target
        assert trajectory.violations == 0 and trajectory.feasible.all()
        assert end_effector_heights(env, trajectory).min() >= p2y_min
        assert np.linalg.norm(trajectory.states[-1, :2] - [np.pi, 0.0]) < 0.1
