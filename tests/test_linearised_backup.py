"""backup="auto" on a plant without a backup: interval bounds (safe_envs.intervals), the sampled-model kinds of
foreign environments, LinearisedBackup's proven sets (checked by sampling the closed loop), and Pendulum-v1 certified
under pumping beside the bare ECBF, which breaches."""

import importlib.util
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sympy
from mpmath import iv

from safe_envs import ControlAffinePlant
from safe_envs.base import SampledModel
from safe_envs.intervals import UnsupportedExpressionError, interval_function
from safe_envs.linearised_backup import LinearisedBackup, NoBackupError
from wrappers import ECBFSafetyWrapper

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def swing():
    spec = importlib.util.spec_from_file_location("example_pendulum_swing_limit",
                                                  ROOT / "examples" / "pendulum_swing_limit.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- interval arithmetic -------------------------------------------------------------------------------------

def test_interval_enclosures_hold_on_random_boxes():
    x, y = sympy.symbols("x y", real=True)
    expressions = [x**2 * y - sympy.Min(8, y) + sympy.Abs(y) + sympy.tanh(x) + sympy.exp(x) + 0.75 * sympy.sin(x),
                   sympy.cos(3 * x) * y**3 / (2 + y**2), sympy.sqrt(1 + x**2) * sympy.atan(y) + sympy.Max(x, -y)]
    enclose = interval_function(expressions, (x, y))
    values = sympy.lambdify((x, y), expressions, "numpy")
    rng = np.random.default_rng(1)
    centres, widths = rng.uniform(-5, 5, (2, 500)), rng.uniform(0, 2, (2, 500)) ** 3
    lo, hi = enclose(centres - widths, centres + widths)  # 500 boxes at once
    for k in range(500):
        points = rng.uniform(centres[:, k] - widths[:, k], centres[:, k] + widths[:, k], (200, 2))
        sampled = np.array(values(points[:, 0], points[:, 1]))
        assert np.all(sampled >= lo[:, k:k + 1]) and np.all(sampled <= hi[:, k:k + 1])


def test_one_box_at_a_time_encloses_as_the_batch_does():
    """One box goes through generated straight-line float code, a batch through numpy: the same enclosures (to the
    libm functions' last ulps), each holding the sampled values."""
    x, y = sympy.symbols("x y", real=True)
    expressions = [x**2 * y - sympy.Min(8, y) + sympy.Abs(y) + sympy.tanh(x) + sympy.exp(x) + 0.75 * sympy.sin(x),
                   sympy.cos(3 * x) * y**3 / (2 + y**2), sympy.sqrt(1 + x**2) * sympy.atan(y) + sympy.Max(x, -y),
                   sympy.log(2 + x**2) * sympy.Heaviside(y) + x ** sympy.Rational(3, 2), y**-3 + sympy.pi * x]
    enclose = interval_function(expressions, (x, y))
    values = sympy.lambdify((x, y), expressions, "numpy")
    rng = np.random.default_rng(4)
    centres, widths = rng.uniform(-5, 5, (2, 200)), rng.uniform(0, 2, (2, 200)) ** 3
    centres[0] = np.abs(centres[0]) + widths[0]  # x > 0 for the fractional power
    batch_lo, batch_hi = enclose(centres - widths, centres + widths)
    for k in range(200):
        lo, hi = enclose(centres[:, k] - widths[:, k], centres[:, k] + widths[:, k])
        assert lo.shape == hi.shape == (len(expressions),)
        for ours, theirs in ((lo, batch_lo[:, k]), (hi, batch_hi[:, k])):
            finite = np.isfinite(theirs)
            assert np.array_equal(np.isfinite(ours), finite)
            np.testing.assert_allclose(ours[finite], theirs[finite], rtol=1e-12, atol=1e-300)
        points = rng.uniform(centres[:, k] - widths[:, k], centres[:, k] + widths[:, k], (50, 2))
        with np.errstate(all="ignore"):
            sampled = np.array(values(points[:, 0], points[:, 1]))
        ok = np.isfinite(sampled)
        assert np.all((sampled >= lo[:, None]) | ~ok) and np.all((sampled <= hi[:, None]) | ~ok)


@pytest.mark.parametrize("function, reference", [(sympy.sin, iv.sin), (sympy.cos, iv.cos), (sympy.exp, iv.exp)])
def test_interval_functions_contain_mpmaths_rigorous_ones_and_are_as_tight(function, reference):
    """A second implementation: mpmath's interval arithmetic (outward rounding) on the same boxes."""
    x = sympy.Symbol("x", real=True)
    enclose = interval_function([function(x)], (x,))
    for lo, hi in [(0.1, 0.2), (1.0, 2.0), (-4.0, -1.0), (1.5, 1.6), (-0.1, 7.0), (3.0, 3.3)]:
        ours = enclose(np.array([lo]), np.array([hi]))
        theirs = reference(iv.mpf([lo, hi]))
        assert ours[0][0] <= float(theirs.a) and ours[1][0] >= float(theirs.b)
        assert float(theirs.a) - ours[0][0] < 1e-12 and ours[1][0] - float(theirs.b) < 1e-12


def test_interval_evaluator_refuses_what_it_cannot_bound():
    x = sympy.Symbol("x", real=True)
    with pytest.raises(UnsupportedExpressionError, match="cannot bound gamma"):
        interval_function([sympy.gamma(x)], (x,))(np.array([1.0]), np.array([2.0]))
    with pytest.raises(UnsupportedExpressionError, match=r"symbols \['y'\]"):
        interval_function([x + sympy.Symbol("y")], (x,))
    lo, hi = interval_function([1 / x], (x,))(np.array([-1.0]), np.array([1.0]))  # spans 0: unbounded
    assert lo[0] == -np.inf and hi[0] == np.inf


# ---- sampled models of foreign environments ------------------------------------------------------------------

def test_sampled_models_predict_pendulum_v1(swing):
    """Gymnasium's semi-implicit Euler as the environment steps, to its float32 torque product; the custom step
    with the speed clipped also at the clip, where the plain kind is wrong (its negative control)."""
    plant = swing.pendulum_plant()
    env = gym.make("Pendulum-v1").unwrapped
    semi = SampledModel("semi-implicit-euler", 0.05)
    for state, torque in [((0.4, -1.0), 1.7), ((3.0, 2.0), -2.0), ((-2.0, 0.3), 0.25), ((0.1, 7.9), 2.0)]:
        env.state = np.array(state)
        env.step(np.array([torque], dtype=np.float32))
        assert np.allclose(swing.SAMPLED_MODEL.predict(plant, state, [torque]), env.state, rtol=0, atol=1e-7)
        clipped = abs(env.state[1]) >= 8.0
        assert np.allclose(semi.predict(plant, state, [torque]), env.state, rtol=0, atol=1e-7) != clipped
    euler = SampledModel("euler", 0.05, substeps=2).predict(plant, (0.4, -1.0), [1.0])
    by_hand = np.array([0.4, -1.0])
    for _ in range(2):
        by_hand = by_hand + 0.025 * np.array([by_hand[1], 15 * math.sin(by_hand[0]) + 3.0])
    assert np.allclose(euler, by_hand, rtol=0, atol=1e-15)


def test_sampled_model_refuses_what_it_cannot_predict(swing):
    with pytest.raises(ValueError, match="kind must be one of"):
        SampledModel("leapfrog", 0.05)
    with pytest.raises(TypeError, match="kind 'custom' needs step="):
        SampledModel("custom", 0.05)
    with pytest.raises(ValueError, match="step= is for kind 'custom' only"):
        SampledModel("rk4", 0.05, step=swing.pendulum_step)
    with pytest.raises(ValueError, match="tolerance must be a rounding-sized number"):
        SampledModel("rk4", 0.05, tolerance=0.01)
    numpy_step = SampledModel("custom", 0.05, step=lambda x, u, dt: [x[0] + dt * np.sin(x[1]), x[1]])
    with pytest.raises(ValueError, match="use sympy's functions, not numpy's"):
        numpy_step.substep(swing.pendulum_plant())
    odd = ControlAffinePlant("odd", sympy.symbols("a b c", real=True), sympy.zeros(3, 1), sympy.Matrix([0, 0, 1]),
                             sympy.Symbol("a", real=True))
    with pytest.raises(ValueError, match="dimension must be even"):
        SampledModel("semi-implicit-euler", 0.05).substep(odd)


def test_the_certificates_compiled_step_is_the_sampled_models(swing):
    safe = swing.safe_pendulum()
    kernel, plant = safe.backup_certificate._kernel, swing.pendulum_plant()
    for state, torque in [((3.0, 2.0), -2.0), ((0.1, 7.9), 2.0), ((-2.0, -7.5), -1.5)]:
        np.testing.assert_allclose(kernel.step(np.array(state), np.array([torque])),
                                   swing.SAMPLED_MODEL.predict(plant, state, [torque]), rtol=0, atol=1e-14)


# ---- the proven sets -----------------------------------------------------------------------------------------

def pendulum_v1_step(states, torques):
    """Pendulum-v1's step, vectorised by hand from gymnasium's source (the check's own integrator)."""
    speed = np.clip(states[:, 1] + 0.05 * (15.0 * np.sin(states[:, 0]) + 3.0 * torques), -8.0, 8.0)
    return np.column_stack([states[:, 0] + 0.05 * speed, speed])


def test_every_proven_set_is_invariant_and_safe_where_sampled(swing):
    """The proof against an independent check: points of each proven set S = {V <= c} (inside and on its edge),
    stepped by Pendulum-v1's integrator under the law, stay in S, with the law unsaturated and the barrier above its
    margin. Where sampling refutes a larger set (10 or 100 times c), the proof refuses it too."""
    plant = swing.pendulum_plant()
    backup = LinearisedBackup(plant, swing.SAMPLED_MODEL, [-2.0], [2.0])
    levels = backup.levels([plant.barrier], [1e-4])
    assert sorted(round(float(d[0].state[0]) / math.pi) for d in backup.designs) == [-2, -1, 0, 1]
    assert all(c > 0 for c in levels)
    rng = np.random.default_rng(0)
    checks = [backup._barrier_bounds(plant.barrier)]
    refuted = 0
    for (point, gain, riccati), c in zip(backup.designs, levels):
        root = np.linalg.cholesky(np.linalg.inv(riccati))
        directions = rng.normal(size=(20000, 2))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        for scale in (1.0, 10.0, 100.0):
            radii = math.sqrt(scale * c) * np.concatenate([np.ones(10000), np.sqrt(rng.uniform(size=10000))])
            states = point.state + (root @ (directions * radii[:, None]).T).T
            inputs = point.input - (states - point.state) @ gain.T
            error = pendulum_v1_step(states, inputs[:, 0]) - point.state
            holds = (np.all(np.einsum("ij,jk,ik->i", error, riccati, error) <= scale * c * (1 + 1e-9))
                     and np.all(swing.LIMIT - states[:, 0] >= 1e-4) and np.all(np.abs(inputs) <= 1.0 + 1e-12))
            if scale == 1.0:
                assert holds
            elif not holds:
                refuted += 1
                design = backup._design_terms(point, gain, riccati, checks)
                assert not backup._holds(scale * c, design=design, barriers=checks, margins=[1e-4])
                break
    assert refuted == len(levels)  # every design met a set sampling refutes: the comparison was made


def test_no_buildable_backup_raises_naming_the_ways_out(swing):
    """A plant with no rest point (a constant drift the bounded input cannot cancel at u = 0), and the pendulum
    with a limit that excludes every equilibrium."""
    x, v = sympy.symbols("x v", real=True)
    drifting = ControlAffinePlant("drift", (x, v), sympy.Matrix([v, 1]), sympy.Matrix([0, 1]), 5 - x)
    with pytest.raises(NoBackupError, match="backup=.*backup=None"):
        LinearisedBackup(drifting, SampledModel("rk4", 0.05), [-2.0], [2.0])
    with pytest.raises(NoBackupError, match="backup=.*backup=None"):
        ECBFSafetyWrapper(swing.StartAt(gym.make("Pendulum-v1")), plant=swing.pendulum_plant(limit=-7.0),
                          poles=swing.POLES, sampled_model=swing.SAMPLED_MODEL)


# ---- Pendulum-v1 certified -----------------------------------------------------------------------------------

def test_pendulum_v1_keeps_its_swing_limit_under_pumping_where_the_bare_ecbf_breaches(swing):
    """The adversaries at the torque bound from certified starts: the certified filter (backup="auto", built) keeps
    every step inside the limit and the pendulum still swings to within 0.1 rad of it (liveness); the bare ECBF on
    the same starts breaches under pumping and the resonant square wave."""
    certified, bare = swing.safe_pendulum("auto", 200), swing.safe_pendulum(None, 200)
    assert isinstance(certified.backup_certificate.backup, LinearisedBackup) and bare.backup_certificate is None
    for start in [(math.pi, 0.0), (math.pi + 0.4, 1.0), (math.pi - 1.0, 0.0)]:
        for name in ("pump", "resonant", "held"):
            policy = swing.policies(3)[name]
            result = swing.episode(certified, policy, start, 200)
            assert result["excess"] < 0 and result["certified"] == 1.0
            if name == "pump":
                assert result["swing"] > swing.SWING - 0.1
                assert swing.episode(bare, policy, start, 200)["excess"] > 0.1
        assert swing.episode(bare, swing.policies(3)["resonant"], start, 200)["excess"] > 0


# ---- two nonlinear plants of a user's own (examples/nonlinear_plants.py) -------------------------------------

@pytest.fixture(scope="module")
def plants():
    spec = importlib.util.spec_from_file_location("example_nonlinear_plants", ROOT / "examples" / "nonlinear_plants.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # closed loops of two plants, about 10 s each
@pytest.mark.parametrize("env_id, adversaries", [
    ("VanDerPol-v0", ("energy pumping", "random held 100 ms")),
    ("SpringChain-v0", ("energy pumping", "square wave 0.225 Hz")),
])
def test_own_nonlinear_plants_are_certified_by_a_built_backup_where_the_bare_ecbf_breaches(plants, env_id,
                                                                                            adversaries):
    """An unstable plant (Van der Pol) and a relative-degree-4 one (a hardening spring chain), each revealing no
    backup: ECBFSafetyWrapper(env) builds one, and the adversaries at the bound breach nothing from the first start;
    the bare ECBF breaches under each (the whole battery from every start: docs/custom_plant.md). Random safe states
    are certified at least 20 % of the time."""
    certified, bare = plants.safe_env(env_id), plants.safe_env(env_id, None)
    assert isinstance(certified.backup_certificate.backup, LinearisedBackup)
    certified.reset(seed=0)
    policies = plants.battery(certified)
    start = plants.PLANTS[env_id]["starts"][0]
    for name in adversaries:
        assert plants.barrier_low(certified, policies[name], start, 250)["lowest"] >= 0
        assert plants.barrier_low(bare, policies[name], start, 250)["lowest"] < -0.05
    low, high = (np.asarray(b, float) for b in plants.PLANTS[env_id]["box"])
    states = np.random.default_rng(0).uniform(low, high, (60, low.size))
    safe = [x for x in states if certified.unwrapped.plant.evaluate_barrier(x) > 1e-4]
    assert np.mean([certified.certified(x) for x in safe]) >= 0.2


def test_a_family_of_rest_points_gives_an_anchor_that_follows_the_state(plants, swing):
    """The spring chain rests anywhere with both carts together: one family along r = (1, 1, 0, 0), found by the
    shift check, whose anchor is the member nearest the state, clipped where the set would cross the limit (the
    clip computed here by hand from c, P and the margin). The pendulum's rest points are isolated: no family."""
    safe = plants.safe_env("SpringChain-v0")
    certificate = safe.backup_certificate
    backup = certificate.backup
    assert len(backup.directions) == 1 and np.array_equal(backup.directions[0], [1.0, 1.0, 0.0, 0.0])
    assert not backup.nearest_first
    (c,) = backup.levels(certificate.barriers, certificate.margins)
    point, _, riccati = backup.designs[0]
    n = 4
    far = certificate._kernel.anchors(np.array([-5.0, -5.2, 0.3, 0.0]))
    p = np.array([1.0, 1.0, 0.0, 0.0])
    expected = p @ riccati @ (np.array([-5.0, -5.2, 0.3, 0.0]) - point.state) / (p @ riccati @ p)
    np.testing.assert_allclose(far[:n], point.state + expected * p, atol=1e-12)
    near_limit = certificate._kernel.anchors(np.array([3.0, 3.0, 0.0, 0.0]))[:n]
    clearance = 1.0 - near_limit[1] - math.sqrt(c * np.linalg.inv(riccati)[1, 1])
    assert abs(clearance - 1e-4) < 1e-8  # the set touches the margin: the clip is where it must be
    pendulum = LinearisedBackup(swing.pendulum_plant(), swing.SAMPLED_MODEL, [-2.0], [2.0])
    assert all(d is None for d in pendulum.directions) and pendulum.nearest_first


def test_damping_braking_is_checked_by_the_rollouts_and_keeps_the_pendulum_inside(swing):
    """braking="damping" (u = -d g_v' v outside the sets) on Pendulum-v1 under pumping: no step past the limit; bad
    settings are refused by name."""
    plant = swing.pendulum_plant()
    backup = LinearisedBackup(plant, swing.SAMPLED_MODEL, [-2.0], [2.0], braking="damping", damping=10.0)
    _, omega = plant.state_symbols
    assert sympy.simplify(backup.braking_law()[0] - (backup._parts()[1][0] - 30.0 * omega)) == 0  # g_v = 3
    safe = ECBFSafetyWrapper(swing.StartAt(gym.make("Pendulum-v1", max_episode_steps=200)), plant=plant,
                             poles=swing.POLES, backup=backup, sampled_model=swing.SAMPLED_MODEL)
    result = swing.episode(safe, swing.policies(0)["pump"], (math.pi + 0.4, 1.0), 200)
    assert result["excess"] < 0 and result["certified"] == 1.0
    with pytest.raises(ValueError, match="braking must be 'lqr' or 'damping'"):
        LinearisedBackup(plant, swing.SAMPLED_MODEL, [-2.0], [2.0], braking="energy")
    with pytest.raises(ValueError, match="damping must be a positive finite gain"):
        LinearisedBackup(plant, swing.SAMPLED_MODEL, [-2.0], [2.0], braking="damping", damping=-1.0)
    with pytest.raises(ValueError, match="u_min and u_max must be finite"):
        LinearisedBackup(plant, swing.SAMPLED_MODEL, [-np.inf], [2.0])


def test_a_built_backup_with_a_declared_error_takes_the_interval_certificate_or_says_why(plants, swing):
    """A declared error with a built backup is certified by interval tubes where the plant declares its parameters
    (tests/test_interval_certificate.py checks it); where it cannot be, the filter says why, not certifying as if the
    error were not there."""
    from wrappers.interval_certificate import IntervalBackupCertificate

    robust = ECBFSafetyWrapper(gym.make("VanDerPol-v0"), poles=[-3.0, -3.3], model_error=0.05)
    assert isinstance(robust.backup_certificate, IntervalBackupCertificate)
    reading = ECBFSafetyWrapper(gym.make("VanDerPol-v0"), poles=[-3.0, -3.3], state_error=0.001)
    assert isinstance(reading.backup_certificate, IntervalBackupCertificate)
    assert not reading.backup_certificate.fractions
    declared = swing.pendulum_plant()  # declares g, m and l
    undeclared = ControlAffinePlant("Pendulum", declared.state_symbols, declared.drift, declared.input_matrix,
                                    declared.barrier)
    with pytest.raises(ValueError, match="declares its physical parameters"):
        ECBFSafetyWrapper(swing.StartAt(gym.make("Pendulum-v1")), plant=undeclared, poles=swing.POLES,
                          sampled_model=swing.SAMPLED_MODEL, model_error=0.05)


def test_filters_of_one_plant_share_the_built_backup(swing):
    """Built once per process for a plant, integrator and box (a vector of filtered environments builds it once);
    another box builds another."""
    from wrappers.filter_parts import _built_backup

    first, second = swing.safe_pendulum(), swing.safe_pendulum()
    assert first.backup_certificate.backup is second.backup_certificate.backup
    same = _built_backup(swing.pendulum_plant(), swing.SAMPLED_MODEL, np.array([-2.0]), np.array([2.0]))
    other = _built_backup(swing.pendulum_plant(), swing.SAMPLED_MODEL, np.array([-1.5]), np.array([1.5]))
    assert same is first.backup_certificate.backup and other is not same


def test_rk4_bounds_stage_by_stage_hold_the_step_and_match_the_written_out_step():
    """The RK4 step is bounded stage by stage from the rate's derivatives: its value and Jacobian enclose those of
    the step written out in sympy (at sampled points) and are within 2 % of the written-out step's own interval
    bounds on the same boxes; its Hessian encloses central differences of the written-out Jacobian."""
    from safe_envs.intervals import interval_function
    from safe_envs.linearised_backup import _StagewiseRK4

    p, v = sympy.symbols("p v", real=True)
    entries, inputs, h = SampledModel("rk4", 0.05).substep(
        ControlAffinePlant("VdP", (p, v), sympy.Matrix([v, (1 - p**2) * v - p]), sympy.Matrix([0, 1]), 1 - p))
    z = (p, v, inputs[0])
    rate = sympy.Matrix([v, (1 - p**2) * v - p + inputs[0]])
    stages = _StagewiseRK4(rate, (p, v), inputs, (), h)
    jacobian = [sympy.diff(e, a) for e in entries for a in z]
    written = [sympy.lambdify(z, entries), sympy.lambdify(z, jacobian)]
    written_bounds = [interval_function(entries, z), interval_function(jacobian, z)]
    rng = np.random.default_rng(3)
    for _ in range(5):
        centre, radius = rng.uniform(-1, 1, 3), rng.uniform(0, 0.3, 3)
        lo, hi = centre - radius, centre + radius
        ours = [stages.value(lo, hi), stages.jacobian(lo, hi)]
        for (o_lo, o_hi), function, theirs in zip(ours, written, written_bounds):
            for point in rng.uniform(lo, hi, (100, 3)):
                exact = np.asarray(function(*point), dtype=float).ravel()
                assert np.all(exact >= o_lo - 1e-12) and np.all(exact <= o_hi + 1e-12)
            t_lo, t_hi = theirs(lo, hi)
            assert np.max(o_hi - o_lo) <= 1.02 * np.max(t_hi - t_lo)
        h_lo, h_hi = stages.hessian(lo, hi)
        for point in rng.uniform(lo + 1e-5, hi - 1e-5, (20, 3)):
            second = np.column_stack([(np.asarray(written[1](*(point + d)), float)
                                       - np.asarray(written[1](*(point - d)), float)) / 2e-6
                                      for d in np.eye(3) * 1e-6]).reshape(2, 3, 3)
            assert np.all(second.ravel() >= h_lo - 1e-6) and np.all(second.ravel() <= h_hi + 1e-6)
        np.testing.assert_allclose(stages.value_float(*centre), np.asarray(written[0](*centre), float), rtol=1e-13)
        np.testing.assert_allclose(stages.jacobian_float(*centre), np.asarray(written[1](*centre), float).ravel(),
                                   rtol=1e-12, atol=1e-14)


def test_forced_rest_points_where_no_unforced_one_is_safe(swing):
    """A limit the hanging pendulum breaks (theta >= pi + 0.1): the builder falls back to rest points held by a
    torque within the saturation's linear part, each a true rest point of the step, inside the limit, with a set
    proven for it."""
    declared = swing.pendulum_plant()
    theta = declared.state_symbols[0]
    plant = ControlAffinePlant("Pendulum", declared.state_symbols, declared.drift, declared.input_matrix,
                               theta - (math.pi + 0.1))
    backup = LinearisedBackup(plant, swing.SAMPLED_MODEL, [-2.0], [2.0])
    assert backup.designs
    step = swing.SAMPLED_MODEL.stepper(plant)
    for point, _, _ in backup.designs:
        assert plant.evaluate_barrier(point.state) > 0 and 0 < abs(point.input[0]) <= 0.9 * 0.5 * 2.0
        np.testing.assert_allclose(step(point.state, point.input), point.state, atol=1e-12)
    assert all(level > 0 for level in backup.levels([plant.barrier], [1e-4]))
    # Without the fallback there is nothing to hold: the unforced rest points all break the limit.
    from safe_envs.linearised_backup import find_equilibria

    assert not any(plant.evaluate_barrier(e.state) > 0 for e in find_equilibria(plant, swing.SAMPLED_MODEL))


@pytest.mark.slow  # the arm's builder: about 5 s
def test_the_arms_built_backup_proves_its_upright_sets_and_they_hold_under_its_rk4():
    """ElasticTwoLink-v0's RK4 step bounded stage by stage, with Bryson's input weights: the upright rest points get
    proven sets, and points sampled on and in each set step back into it under the environment's own RK4."""
    import safe_envs  # noqa: F401 - registers the environments
    from safe_envs.backup import soft_saturation

    base = gym.make("ElasticTwoLink-v0").unwrapped
    plant, model = base.plant, base.sampled_model
    backup = LinearisedBackup(plant, model, base.action_space.low, base.action_space.high)
    levels = backup.levels([plant.barrier], [1e-4])
    proven = [(design, c) for design, c in zip(backup.designs, levels) if c > 0]
    assert len(proven) >= 2
    rng = np.random.default_rng(6)
    for (point, gain, riccati), c in proven[:2]:
        root = np.linalg.cholesky(np.linalg.inv(riccati))
        worst = 0.0
        for _ in range(100):
            direction = rng.normal(size=8)
            e = root @ (direction / np.linalg.norm(direction)) * np.sqrt(c) * rng.uniform(0.8, 1.0)
            x = point.state + e
            assert plant.evaluate_barrier(x) >= 1e-4
            u = soft_saturation(point.input - gain @ e, base.action_space.low, base.action_space.high)
            after = plant.rk4_step(x, u, model.dt, model.substeps) - point.state
            worst = max(worst, float(after @ riccati @ after) / c)
        assert worst <= 1.0
