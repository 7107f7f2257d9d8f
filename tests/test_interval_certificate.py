"""The robust certificate of a built backup (wrappers.interval_certificate): the parametric step against the nominal
one, the interval enclosures against samples and finite differences, the robustly invariant sets against the true
plants' closed loops, the filter against true plants off the model beside the nominal certificate (which breaches),
the mismatch monitor, and the errors."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sympy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

import nonlinear_plants as nl  # noqa: E402

from safe_envs import SampledModel  # noqa: E402
from safe_envs.backup import soft_saturation  # noqa: E402
from safe_envs.linearised_backup import LinearisedBackup, NoBackupError  # noqa: E402
from wrappers import ECBFSafetyWrapper  # noqa: E402
from wrappers.filter_options import declared_fractions  # noqa: E402
from wrappers.interval_certificate import IntervalBackupCertificate  # noqa: E402

STEPPING = SampledModel("semi-implicit-euler", 0.05, 5)


@pytest.fixture(scope="module")
def van_der_pol_backup():
    return LinearisedBackup(nl.van_der_pol_plant(), STEPPING, [-1.0], [1.0])


def _truth_step(**parameters):
    return STEPPING.stepper(nl.van_der_pol_plant(**parameters))


def test_parametric_step_is_the_nominal_one_at_the_nominal_parameters():
    for plant in (nl.van_der_pol_plant(), nl.spring_chain_plant()):
        entries, inputs, h, theta = STEPPING.parametric_substep(plant)
        nominal, nominal_inputs, nominal_h = STEPPING.substep(plant)
        assert h == nominal_h and [str(t) for t in theta] == list(plant.parameters)
        values = dict(zip(theta, plant.parameters.values()))
        rng = np.random.default_rng(0)
        for _ in range(5):
            x, u = rng.normal(size=plant.n_states), rng.normal(size=plant.n_inputs)
            point = {**dict(zip(plant.state_symbols, x)), **dict(zip(inputs, u))}
            same = {**dict(zip(plant.state_symbols, x)), **dict(zip(nominal_inputs, u))}
            got = [float(e.xreplace(values).xreplace(point)) for e in entries]
            want = [float(e.xreplace(same)) for e in nominal]
            np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)


def test_parametric_step_refuses_what_it_cannot_bound():
    plant = nl.van_der_pol_plant()
    with pytest.raises(ValueError, match=r"step\(x, u, dt, parameters\)"):
        SampledModel("custom", 0.05, step=lambda x, u, dt: [x[0] + dt * x[1], x[1] + dt * u[0]]).parametric_substep(
            plant)
    bare = sympy.symbols("p v", real=True)
    from safe_envs import ControlAffinePlant

    unparametrised = ControlAffinePlant("P", bare, sympy.Matrix([bare[1], 0]), sympy.Matrix([0, 1]), 1 - bare[0])
    with pytest.raises(ValueError, match="parametric form"):
        STEPPING.parametric_substep(unparametrised)


def test_enclosures_hold_sampled_steps_and_finite_difference_jacobians(van_der_pol_backup):
    plant = nl.van_der_pol_plant()
    error = van_der_pol_backup.declared_error(declared_fractions(plant.parameters, 0.2), None)
    centre, radius = np.array([0.3, -0.4]), np.array([0.05, 0.1])
    u_lo, u_hi = np.array([-0.2]), np.array([0.3])
    y_lo, y_hi, d_lo, d_hi = error.enclosure(centre - radius, centre + radius, u_lo, u_hi)
    # The reference: the same step in floats, one substep formula compiled once and iterated.
    entries, inputs, _, theta = STEPPING.parametric_substep(plant)
    substep = sympy.lambdify((plant.state_symbols, inputs, theta), entries, modules="math")

    def period(z):
        y = z[:2]
        for _ in range(STEPPING.substeps):
            y = np.array(substep(tuple(y), tuple(z[2:3]), tuple(z[3:])), dtype=float)
        return y

    rng = np.random.default_rng(1)
    for _ in range(40):
        z = np.concatenate([rng.uniform(centre - radius, centre + radius), rng.uniform(u_lo, u_hi),
                            rng.uniform(error.theta_lo, error.theta_hi)])
        y = period(z)
        assert np.all(y >= y_lo) and np.all(y <= y_hi)
        # The Jacobian in (x, u, theta) by central differences, within the enclosure (to the differences' error).
        jac = np.column_stack([(period(z + dz) - period(z - dz)) / 2e-6 for dz in np.eye(5) * 1e-6])
        assert np.all(jac >= d_lo - 1e-6) and np.all(jac <= d_hi + 1e-6)
    # The environment steps as the formula does (at a corner of the box).
    z = np.concatenate([centre, [0.1], error.theta_hi])
    np.testing.assert_allclose(period(z), _truth_step(mu=z[3], gain=z[4])(centre, [0.1]), rtol=1e-12)


@pytest.mark.parametrize("fraction, reading", [(0.2, None), (0.1, 1e-3)])
def test_robust_sets_are_invariant_for_sampled_true_plants(van_der_pol_backup, fraction, reading):
    """Every sampled point of a robust set, under a plant of the box with a reading error within the bound, steps
    back into it; the nominal set's level is no smaller (robustness costs size)."""
    backup, plant = van_der_pol_backup, nl.van_der_pol_plant()
    barriers, margins = [plant.barrier], [1e-4]
    error = backup.declared_error(declared_fractions(plant.parameters, fraction), reading)
    (c,) = backup.levels(barriers, margins, error)
    (nominal,) = backup.levels(barriers, margins)
    assert 0 < c <= nominal
    point, gain, riccati = backup.designs[0]
    rng = np.random.default_rng(2)
    roots = np.linalg.cholesky(np.linalg.inv(riccati))
    eps = np.zeros(2) if reading is None else np.full(2, reading)
    worst = 0.0
    for _ in range(200):
        direction = rng.normal(size=2)
        e = roots @ (direction / np.linalg.norm(direction)) * np.sqrt(c) * rng.uniform(0.9, 1.0) ** 0.5
        x = point.state + e
        assert plant.evaluate_barrier(x) >= 1e-4
        mu, g = rng.choice([0, 1], size=2).astype(float) * 2 - 1
        step = _truth_step(mu=1 + mu * fraction, gain=1 + g * fraction)
        read = x + rng.uniform(-eps, eps)
        u = soft_saturation(point.input - gain @ (read - point.state), [-1.0], [1.0])
        after = step(x, u) - point.state
        worst = max(worst, float(after @ riccati @ after) / c)
    assert worst <= 1.0


@pytest.fixture(scope="module")
def off_model():
    """VanDerPol-v0 at a corner of a 20 % box (mu 20 % up, the input's gain 20 % down), the filters told the
    nominal plant: robust (model_error=0.2), and the nominal certificate blind to the truth (its monitor off)."""
    nominal = nl.van_der_pol_plant()

    def make(**declared):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = ECBFSafetyWrapper(gym.make("VanDerPol-v0", mu=1.2, gain=0.8), plant=nominal, poles=[-3.0, -3.3],
                                    backup="auto", sampled_model=STEPPING, **declared)
        return env

    blind = make()  # the nominal certificate's own horizon (the backup's, 10 s)
    blind.backup_certificate.MISMATCH_TOLERANCE = np.inf
    return make(model_error=0.2, backup_horizon=0.25), blind


def _episode(env, start, action, steps):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=0, options={"state": np.asarray(start, float)})
        lowest, flagged, certified = np.inf, 0, 0
        for _ in range(steps):
            _, _, _, _, info = env.step(np.asarray(action, float))
            lowest = min(lowest, info["barrier"])
            flagged += info["safety_filter"]["model_mismatch"]
            certified += info["safety_filter"]["certified"]
    return lowest, flagged, certified


@pytest.mark.slow
def test_robust_filter_keeps_a_true_plant_off_the_model_where_the_nominal_one_breaches(off_model):
    robust, blind = off_model
    assert isinstance(robust.backup_certificate, IntervalBackupCertificate)
    start = (-0.12, -0.046)
    assert robust.certified(np.asarray(start)) and blind.certified(np.asarray(start))
    lowest, flagged, certified = _episode(robust, start, [1.0], 200)
    assert lowest >= 0 and flagged == 0 and certified == 200
    # Negative control: the nominal certificate on the same truth, start and push, blind to the truth, breaches.
    blind_lowest, _, blind_certified = _episode(blind, start, [1.0], 200)
    assert blind_lowest < -0.05 and blind_certified == 200


def test_monitor_flags_a_truth_outside_the_declared_box():
    nominal = nl.van_der_pol_plant()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = ECBFSafetyWrapper(gym.make("VanDerPol-v0", gain=1.5), plant=nominal, poles=[-3.0, -3.3],
                                backup="auto", sampled_model=STEPPING, backup_horizon=0.1, model_error=0.05)
    _, flagged, _ = _episode(env, (0.0, 0.0), [1.0], 10)
    assert flagged >= 1


def test_declared_errors_the_built_backup_cannot_carry_are_refused(van_der_pol_backup):
    plant = nl.spring_chain_plant()
    with pytest.raises(NoBackupError, match="model_error=0.2"):
        IntervalBackupCertificate(plant, STEPPING, LinearisedBackup(plant, STEPPING, [-1.0], [1.0]), [plant.barrier],
                                  [-1.0], [1.0], model_error=0.2)
    vdp = nl.van_der_pol_plant()
    damping = LinearisedBackup(vdp, STEPPING, [-1.0], [1.0], braking="damping", equilibria=[(np.zeros(2), [0.0])])
    with pytest.raises(ValueError, match="braking by its LQR"):
        IntervalBackupCertificate(vdp, STEPPING, damping, [vdp.barrier], [-1.0], [1.0], model_error=0.1)
    with pytest.raises(ValueError, match="backup='auto' with its CartSpringBackup"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ECBFSafetyWrapper(gym.make("CartSpring-v0"), backup="linearised", model_error=0.05)
    with pytest.raises(ValueError, match="model_error names unknown parameters"):
        IntervalBackupCertificate(vdp, STEPPING, van_der_pol_backup, [vdp.barrier], [-1.0], [1.0],
                                  model_error={"mass": 0.1})


@pytest.mark.slow
def test_the_vector_filter_takes_the_declared_error_with_a_built_backup():
    """Two true plants at different corners of a 20 % box, one vector filter: each row certified and unflagged, and
    the barrier kept, under a constant push."""
    from wrappers import ECBFSafetyVectorWrapper

    nominal = nl.van_der_pol_plant()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = gym.vector.SyncVectorEnv([lambda: gym.make("VanDerPol-v0", mu=1.2, gain=0.8),
                                         lambda: gym.make("VanDerPol-v0", mu=0.8, gain=1.2)])
        vector = ECBFSafetyVectorWrapper(envs, plant=nominal, poles=[-3.0, -3.3], sampled_model=STEPPING,
                                         backup_horizon=0.25, model_error=0.2)
        assert isinstance(vector.batch_filter.backup_certificate, IntervalBackupCertificate)
        vector.reset(seed=0, options={"state": np.zeros(2)})  # VanDerPol-v0's own start is not certified at 20 %
        for _ in range(20):
            _, _, _, _, infos = vector.step(np.ones((2, 1)))
            record = infos["safety_filter"]
            assert not np.any(record["model_mismatch"]) and np.all(record["certified"])
            assert np.all(infos["barrier"] >= 0)


def test_pendulum_v1_declares_its_parameters_and_its_hanging_sets_are_robust_at_two_percent():
    """examples/pendulum_swing_limit.py writes Pendulum-v1's step with its parameters (g, m, l) for a model error:
    its parametric step is the nominal one at their values, and the hanging equilibria's sets are proven robust at
    2 %, not at 10 % (their levels shrink, then vanish, as the error grows)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("swing_for_error", Path(__file__).resolve().parents[1] / "examples"
                                                  / "pendulum_swing_limit.py")
    swing = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(swing)
    plant = swing.pendulum_plant()
    entries, inputs, _, theta = swing.SAMPLED_MODEL.parametric_substep(plant)
    nominal, nominal_inputs, _ = swing.SAMPLED_MODEL.substep(plant)
    point = {plant.state_symbols[0]: 3.0, plant.state_symbols[1]: -1.0}
    values = dict(zip(theta, swing.PARAMETERS.values()))
    got = [float(e.xreplace(values).xreplace({**point, inputs[0]: 0.7})) for e in entries]
    want = [float(e.xreplace({**point, nominal_inputs[0]: 0.7})) for e in nominal]
    np.testing.assert_allclose(got, want, rtol=1e-14)
    backup = LinearisedBackup(plant, swing.SAMPLED_MODEL, [-2.0], [2.0])
    hanging = [i for i, (point, _, _) in enumerate(backup.designs) if abs(abs(point.state[0]) - np.pi) < 1e-6]
    assert hanging
    nominal_levels = backup.levels([plant.barrier], [1e-4])
    small = backup.levels([plant.barrier], [1e-4], backup.declared_error(declared_fractions(plant.parameters, 0.02),
                                                                         None))
    large = backup.levels([plant.barrier], [1e-4], backup.declared_error(declared_fractions(plant.parameters, 0.1),
                                                                         None))
    for i in hanging:
        assert 0 < small[i] < nominal_levels[i] and large[i] == 0


def test_tubes_hold_sampled_true_trajectories():
    """Every sampled true plant of the box, from every sampled state the reading allows, under the proposal and then
    the backup law reading each state with a sampled error, stays in the tube's boxes and balls at every sample."""
    nominal = nl.van_der_pol_plant()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = ECBFSafetyWrapper(gym.make("VanDerPol-v0"), plant=nominal, poles=[-3.0, -3.3], backup="auto",
                                sampled_model=STEPPING, backup_horizon=1.0, model_error=0.05, state_error=2e-3)
    cert = env.backup_certificate
    reading, proposal = np.array([0.1, 0.25]), np.array([0.6])
    centre, radius = cert._step_box(reading, cert._eps, proposal=proposal)
    design = cert._candidates(centre)[0]
    tube: list = []
    cert._tube(design, centre, radius, record=tube)
    assert len(tube) >= 5  # the plan is carried for a while before it is inside the set (or refused)
    riccati = design[3]
    rng = np.random.default_rng(5)
    worst_box, worst_ball = 0.0, 0.0
    for _ in range(30):
        mu, gain = rng.uniform(cert.error.theta_lo, cert.error.theta_hi)
        step = _truth_step(mu=mu, gain=gain)
        x = reading + rng.uniform(-cert._eps, cert._eps)
        x = step(x, proposal)
        for c, r, rho in tube:
            offset = x - c
            worst_box = max(worst_box, float(np.max(np.abs(offset) / r)))
            worst_ball = max(worst_ball, float(np.sqrt(offset @ riccati @ offset)) / rho)
            read = x + rng.uniform(-cert._eps, cert._eps)
            u = soft_saturation(design[1] - design[2] @ (read - design[0]), [-1.0], [1.0])
            x = step(x, u)
    assert worst_box <= 1.0 and worst_ball <= 1.0
    assert worst_ball > 0.3  # not vacuous: the samples reach far into the tube (0.72 of the ball when written)


def test_the_chains_refusal_at_twenty_percent_is_the_plants_not_the_bounds():
    """The spring chain's sets are refused at 20 %: not the bound's conservatism alone, since at a corner of the box
    the closed loop's one-step map at the rest state expands in the LQR's metric (its norm exceeds 1), while every
    corner contracts at 2 %, where a set is proven."""
    import itertools

    from safe_envs.linearised_backup import _matrix_sqrt, _PeriodMap

    plant = nl.spring_chain_plant()
    backup = LinearisedBackup(plant, STEPPING, [-1.0], [1.0])
    point, gain, riccati = backup.designs[0]
    root = _matrix_sqrt(riccati)

    nominal = np.array(list(plant.parameters.values()))
    parametric = _PeriodMap(plant, STEPPING, (nominal, nominal))  # compiled once; each corner's floats below

    def worst(fraction):
        norms = []
        for signs in itertools.product((-1.0, 1.0), repeat=4):
            corner = parametric.over(nominal * (1 + fraction * np.array(signs)), nominal)
            corner._theta_nominal = nominal * (1 + fraction * np.array(signs))  # its float step at the corner
            a, b = corner.linearisation(point.state, point.input)
            norms.append(np.linalg.norm(root @ (a - b @ gain) @ np.linalg.inv(root), 2))
        return max(norms)

    assert worst(0.2) > 1.0 and worst(0.02) < 1.0
    levels = backup.levels([plant.barrier], [1e-4], backup.declared_error(declared_fractions(plant.parameters, 0.02),
                                                                          None))
    assert levels[0] > 0
