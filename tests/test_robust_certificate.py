"""The robust certificate (wrappers.robust_certificate): its bounds against exact computations for every plant of the
box, its plans against simulations of the box's plants, and its closed loop against the nominal certificate's on
the same true plant (which breaches)."""

import itertools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
import sympy

import safe_envs  # noqa: F401
from safe_envs import CartSpringParams, cart_spring_plant
from safe_envs.backup import soft_saturation
from safe_envs.plant import ControlAffinePlant, ParametricDynamics
from wrappers import CertificateOptions, ECBFSafetyWrapper, FilterOptions, ModelMismatchWarning
from wrappers.robust_certificate import LinearErrorBounds, RobustBackupCertificate, _monomial_form

NAMES = ("mass_1", "mass_2", "mass_3", "stiffness_1", "stiffness_2")
#: A state riding the limit under a constant push, 400 steps before the nominal certificate (blind to the mismatch)
#: breaches on the chain below (tests/test_model_mismatch.py's worst directions, 2 % off).
EDGE_START = [2.83532, 2.975419, 3.038778, 0.193436, 0.132135, 0.102874]


def chain_off(fraction):
    """Spring 1 softer, masses 2 and 3 heavier by ``fraction``: the cart's worst directions."""
    return dict(masses=(1.0, 1 + fraction, 1 + fraction), stiffness=(1 - fraction, 1.0))


def truths(fraction, n_random=6, seed=0):
    """The box's vertices and random interior points, as parameter dicts."""
    rng = np.random.default_rng(seed)
    vertices = [dict(zip(NAMES, 1 + fraction * np.array(signs))) for signs in itertools.product((-1, 1), repeat=5)]
    return vertices + [dict(zip(NAMES, 1 + fraction * rng.uniform(-1, 1, 5))) for _ in range(n_random)]


def exact_step(plant, parameters, dt):
    """expm([[A, B], [0, 0]] dt) of the chain with ``parameters``, from its parametric form (scipy)."""
    a, b = _numeric_matrices(plant)(parameters)
    n, m = b.shape
    full = np.zeros((n + m, n + m))
    full[:n, :n], full[:n, n:] = a, b
    return scipy.linalg.expm(full * dt)


_NUMERIC = {}


def _numeric_matrices(plant):
    """parameters -> (A, B) of the plant's parametric form, lambdified once per plant."""
    if id(plant) not in _NUMERIC:
        names = list(plant.parametric.symbols)
        symbols = [plant.parametric.symbols[name] for name in names]
        a = sympy.lambdify(symbols, plant.parametric.drift.jacobian(plant.state_symbols))
        b = sympy.lambdify(symbols, plant.parametric.input_matrix)
        _NUMERIC[id(plant)] = plant, lambda values: (np.array(a(*[values[k] for k in names]), dtype=float),
                                                    np.array(b(*[values[k] for k in names]), dtype=float))
    return _NUMERIC[id(plant)][1]


def test_the_chains_parametric_form_is_its_plant_and_a_wrong_one_is_refused():
    params = CartSpringParams(masses=(1.3, 0.7, 2.0), stiffness=(0.5, 1.7))
    plant = cart_spring_plant(params)
    drift, input_matrix = plant.parametric.at(plant.parameters)
    assert sympy.simplify(drift - plant.drift).is_zero_matrix
    assert sympy.simplify(input_matrix - plant.input_matrix).is_zero_matrix
    wrong = ParametricDynamics(plant.parametric.symbols, 2 * plant.parametric.drift, plant.parametric.input_matrix)
    with pytest.raises(ValueError, match="parametric does not agree"):
        ControlAffinePlant("chain", plant.state_symbols, plant.drift, plant.input_matrix, plant.barrier,
                           parameters=plant.parameters, parametric=wrong)
    with pytest.raises(ValueError, match="must name the plant's parameters"):
        ControlAffinePlant("chain", plant.state_symbols, plant.drift, plant.input_matrix, plant.barrier,
                           parameters={"mass_1": 1.0}, parametric=plant.parametric)


@pytest.mark.parametrize("fraction", [0.02, 0.2])
def test_the_step_bound_covers_every_plant_of_the_box(fraction):
    """e^(A~(theta) dt) - e^(A~_0 dt) - sum dphi_l N_l is within the remainder bound at every vertex and random point;
    the N_l match finite differences; without the remainder some plant is outside (the check has teeth)."""
    plant = cart_spring_plant(CartSpringParams())
    dt = 0.005
    fractions = dict.fromkeys(NAMES, fraction)
    bounds = LinearErrorBounds.of(plant, fractions, dt)
    n = plant.n_states
    full = sympy.zeros(n + 1, n + 1)
    full[:n, :n] = plant.parametric.drift.jacobian(plant.state_symbols)
    full[:n, n:] = plant.parametric.input_matrix
    monomials, coefficients = _monomial_form(full, plant.parametric.symbols, fractions)
    assert tuple(str(m) for m in monomials) == bounds.names
    nominal_values = {plant.parametric.symbols[k]: v for k, v in plant.parameters.items()}
    step0 = exact_step(plant, plant.parameters, dt)
    np.testing.assert_allclose(step0[:n, :n], bounds.ad, atol=1e-14)
    sens = np.concatenate([bounds.sens_a, bounds.sens_b], axis=2)
    for index, monomial in enumerate(monomials):  # N_l against a central difference along phi_l
        a0 = np.array(full.subs(nominal_values), dtype=float)
        h = 1e-6
        difference = (scipy.linalg.expm((a0 + h * coefficients[monomial]) * dt)
                      - scipy.linalg.expm((a0 - h * coefficients[monomial]) * dt)) / (2 * h)
        np.testing.assert_allclose(sens[index], difference[:n], atol=1e-9)
    remainder = np.concatenate([bounds.rem_a, bounds.rem_b], axis=1)
    worst_without = 0.0
    for truth in truths(fraction, n_random=20):
        values = {plant.parametric.symbols[k]: v for k, v in truth.items()}
        dphi = np.array([float(m.subs(values)) - float(m.subs(nominal_values)) for m in monomials])
        assert np.all(np.abs(dphi) <= bounds.half_widths)
        residual = exact_step(plant, truth, dt)[:n] - step0[:n] - np.einsum("l,lij->ij", dphi, sens)
        assert np.all(np.abs(residual) <= remainder), np.max(np.abs(residual) - remainder)
        worst_without = max(worst_without, float(np.max(np.abs(residual) - 1e-13)))
    assert worst_without > 1e-12  # the second-order part is real: a zero remainder would be unsound


def simulate_plan(plant, parameter_sets, dt, state, action, anchor, backup_periods, coast_seconds, backup, u_max,
                  substeps=4):
    """The lowest barrier at the samples and at ``substeps`` points per period of the plan on each true chain of
    ``parameter_sets`` at once: ``action`` for one period, the backup law (at the true state) for
    ``backup_periods``, then zero force for ``coast_seconds``; each stepped exactly (its own matrix exponential)."""
    n = plant.n_states
    steps = np.array([exact_step(plant, truth, dt / substeps)[:n] for truth in parameter_sets])
    ad, bd = steps[:, :, :n], steps[:, :, n:]
    x = np.tile(np.asarray(state, dtype=float), (len(parameter_sets), 1))
    rest = backup.rest_direction * float(anchor[0])
    gain = np.asarray(backup.gain).reshape(1, n)
    lowest_sample, lowest_between = np.inf, np.inf
    for period in range(1 + backup_periods + int(coast_seconds / dt)):
        if period == 0:
            u = np.tile(np.asarray(action, dtype=float), (len(x), 1))
        elif period <= backup_periods:
            u = soft_saturation((x - rest) @ -gain.T, -u_max, u_max, backup.linear_fraction)
        else:
            u = np.zeros((len(x), 1))
        for _ in range(substeps):
            x = np.einsum("tij,tj->ti", ad, x) + np.einsum("tij,tj->ti", bd, u)
            lowest_between = min(lowest_between, float(np.min(3.15 - x[:, 2])))
        lowest_sample = min(lowest_sample, float(np.min(3.15 - x[:, 2])))
    return lowest_sample, lowest_between


def coast_verdicts(cert, states):
    """coast_clear of the robust kernel on single states (no set around them), with the rest state at 0."""
    from wrappers.robust_certificate import _robust_kernel
    t, p, n = cert._terminal, len(cert.bounds.half_widths), cert.plant.n_states
    return [bool(_robust_kernel().coast_clear(
        np.asarray(x, dtype=float), np.zeros((p, n)), cert.bounds.half_widths, 0.0, np.empty(0), cert._winv_diag,
        cert._stretch_winv, cert._pair_winv, np.zeros(n), t.m_lo, t.m_hi, t.k_lo, t.k_hi, t.gamma, cert._beta0,
        t.prefix, t.w_lo, t.w_hi, cert.margins)) for x in states]


def test_a_clear_coast_is_safe_for_every_plant_and_the_centre_of_mass_frame_clears_more():
    """Coasting judged clear from a state keeps the limit on every plant of the box: each free chain simulated
    exactly (its own matrix exponential, 20 s at dt / 4) from states drawn near the limit, several moving away
    together. The kinetic energy counted is the centre-of-mass frame's: with the whole kinetic energy instead (the
    bound before), a chain moving away rigidly at speed is not cleared; with it, it is."""
    env = gym.make("CartSpring-v0").unwrapped
    fraction = 0.1
    cert = RobustBackupCertificate(env.plant, env.sampled_model, env.backup, [env.plant.barrier],
                                   env.action_space.low, env.action_space.high, model_error=fraction)
    rng = np.random.default_rng(5)
    positions = 3.15 - rng.uniform(0.05, 1.5, (400, 1)) - np.sort(rng.uniform(0.0, 0.6, (400, 3)), axis=1)[:, ::-1]
    velocities = rng.uniform(-1.5, 0.3, (400, 1)) + rng.normal(0.0, 0.3, (400, 3))
    # and hard ones: cart 3 just below the limit and moving toward it, the others away faster
    toward = np.concatenate([np.column_stack([3.15 - rng.uniform(0.3, 0.6, 100), 3.15 - rng.uniform(0.15, 0.3, 100),
                                              3.15 - rng.uniform(0.02, 0.1, 100)]),
                             np.column_stack([rng.uniform(-3.0, -1.5, 100), rng.uniform(-1.0, 0.0, 100),
                                              rng.uniform(0.2, 0.8, 100)])], axis=1)
    states = np.concatenate([np.concatenate([positions, velocities], axis=1), toward])
    clear = np.array(coast_verdicts(cert, states))
    assert 40 <= sum(clear) <= 460, sum(clear)  # both verdicts occur
    plants = truths(fraction, n_random=4, seed=2)
    dt = env.dt / 2
    free = np.array([exact_step(env.plant, truth, dt)[:6, :6] for truth in plants]).transpose(0, 2, 1)

    def lowest_barrier(chosen):
        x = np.tile(states[chosen], (len(plants), 1, 1))
        lowest = np.inf
        for _ in range(int(20.0 / dt)):
            x = np.matmul(x, free)
            lowest = min(lowest, float(np.min(3.15 - x[:, :, 2])))
        return lowest

    assert lowest_barrier(clear) >= cert.margins[0]
    # Negative control: the centre of mass's rule alone (its momentum away, itself below the limit; the springs'
    # share ignored) passes states that breach on some plant
    momentum_away = states[:, 3:] @ cert._terminal.m_lo < 0
    centre_below = states[:, :3].mean(axis=1) <= 3.15 - cert.margins[0]
    assert lowest_barrier(momentum_away & centre_below & ~clear) < 0.0
    # a rigid chain 0.3 m below the limit moving away at 1 m/s: no deformation energy at all
    rigid = [2.85, 2.85, 2.85, -1.0, -1.0, -1.0]
    assert coast_verdicts(cert, [rigid]) == [True]
    kinetic = 0.5 * float(np.sum(cert._terminal.m_hi))  # the whole kinetic energy's bound at 1 m/s
    compliance = sum(max(abs(p - w_lo), abs(p - w_hi)) ** 2 / k for p, w_lo, w_hi, k in zip(
        -np.cumsum(np.array([0, 0, 1.0]))[:-1], -cert._terminal.w_lo, -cert._terminal.w_hi, cert._terminal.k_lo))
    assert 0.3 - np.sqrt(2 * kinetic * compliance) < 0  # which would not have cleared it


def edge_states(model_error, start, steps):
    """States of the filtered chain under a push, every 40 steps (the filter's own closed loop, on the model)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), model_error=model_error)
        safe.reset(options={"state": start})
    states = []
    for k in range(steps):
        obs, *_ = safe.step(np.array([5.0]))
        if k % 40 == 0:
            states.append(obs.copy())
    return states


@pytest.mark.slow
def test_every_certified_plan_is_safe_for_every_plant_of_the_box_and_a_nominal_plan_is_not():
    """The soundness check, independent of the rollout: plans certified for a 5 % box, simulated on the box's
    vertices and random plants for 15 s of coasting, keep the limit at and between samples. Negative control:
    plans certified for the model alone (model_error=0), from states riding the limit, breach on some plant."""
    env = gym.make("CartSpring-v0").unwrapped
    fraction = 0.05
    rng = np.random.default_rng(3)
    checked = {}
    for declared, start in ((fraction, [2.9, 2.9, 2.9, 0.0, 0.0, 0.0]), (0.0, EDGE_START)):
        cert = RobustBackupCertificate(env.plant, env.sampled_model, env.backup, [env.plant.barrier],
                                       env.action_space.low, env.action_space.high, model_error=declared)
        lowest = np.inf
        n_plans = 0
        for state in edge_states(declared, start, steps=200):
            for action in (np.array([5.0]), rng.uniform(-5, 5, 1)):
                outcome, periods, anchor = cert.robust_plan(state, action)
                if outcome != 1:
                    continue
                n_plans += 1
                sample, between = simulate_plan(env.plant, truths(fraction, n_random=2, seed=n_plans), env.dt,
                                                state, action, anchor, periods, 15.0, env.backup, env.max_force,
                                                substeps=2)
                lowest = min(lowest, sample - cert.margins[0], between)
        checked[declared] = (n_plans, lowest)
    assert checked[fraction][0] >= 5 and checked[fraction][1] >= 0.0, checked
    assert checked[0.0][0] >= 5 and checked[0.0][1] < 0.0, checked  # the nominal plans breach off the model


def test_off_the_model_within_the_declared_box_the_robust_filter_keeps_the_limit_where_the_nominal_breaches():
    fraction = 0.02
    nominal = gym.make("CartSpring-v0").unwrapped
    results = {}
    for declared in (None, fraction):
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", **chain_off(fraction)), plant=nominal.plant,
                                 backup=nominal.backup, model_error=declared)
        if declared is None:
            safe.backup_certificate.MISMATCH_TOLERANCE = np.inf  # blind: trusting its model
        _, info = safe.reset(options={"state": EDGE_START})
        assert info["safety_filter"]["certified"]
        counts = dict(below=0, mismatch=0, backup=0, certified=0)
        lowest, highest_x3 = np.inf, -np.inf
        for _ in range(700):
            obs, _, _, _, info = safe.step(np.array([5.0]))
            record = info["safety_filter"]
            lowest, highest_x3 = min(lowest, info["barrier"]), max(highest_x3, obs[2])
            counts["below"] += info["barrier"] < 0
            for key in ("mismatch", "backup", "certified"):
                counts[key] += record["model_mismatch" if key == "mismatch" else key]
        results[declared] = lowest, highest_x3, counts
    lowest, _, counts = results[None]
    assert counts["below"] > 0 and lowest < -1e-4 and counts["certified"] == 700, results  # the negative control
    lowest, highest_x3, counts = results[fraction]
    assert counts["below"] == 0 and lowest > 0, results
    assert counts["mismatch"] == 0 and counts["certified"] == 700, results  # inside the box: no false alarm
    assert highest_x3 > 3.1, results  # and not frozen: the push still takes cart 3 to within 5 cm of the limit


def test_a_truth_outside_the_declared_box_is_flagged_once():
    nominal = gym.make("CartSpring-v0").unwrapped
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0", **chain_off(0.05)), plant=nominal.plant,
                             backup=nominal.backup, model_error=0.02)
    safe.reset()
    with pytest.warns(ModelMismatchWarning, match="not in the box") as caught:
        flagged = sum(safe.step(np.array([2.0]))[4]["safety_filter"]["model_mismatch"] for _ in range(50))
    assert sum(issubclass(w.category, ModelMismatchWarning) for w in caught) == 1
    assert flagged >= 40


@pytest.mark.parametrize("argument, bad, message", [
    ("model_error", -0.1, r"model_error must be a fraction in \[0, 1\)"),
    ("model_error", float("nan"), "model_error must be a fraction"),
    ("model_error", 1.0, "model_error must be a fraction"),
    ("model_error", "x", "model_error must be a fraction"),
    ("model_error", {"mass_1": 1.5}, r"model_error\['mass_1'\] must be a fraction"),
    ("state_error", -0.1, "state_error must be a bound >= 0"),
    ("state_error", float("nan"), "state_error must be a bound"),
    ("state_error", "x", "state_error must be a bound"),
    ("state_error", [[0.1, 0.1]], "state_error must be a bound"),
    ("state_error", [0.1, True], "state_error must be a bound"),
])
def test_bad_declared_errors_are_refused_with_the_argument_named(argument, bad, message):
    with pytest.raises(ValueError, match=message):
        CertificateOptions(**{argument: bad})


def test_unknown_names_other_plants_and_blends_are_refused_and_nothing_changes():
    env = gym.make("CartSpring-v0")
    obs, _ = env.reset(options={"state": [0.1, 0.2, 0.3, 0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"model_error names unknown parameters \['mass_9'\]"):
        ECBFSafetyWrapper(env, model_error={"mass_9": 0.1})
    with pytest.raises(ValueError, match="blend_steps must be 0 with model_error"):
        ECBFSafetyWrapper(env, model_error=0.1, backup_blend_steps=3)
    np.testing.assert_array_equal(env.unwrapped.state, obs)
    with pytest.raises(ValueError, match="model_error is certified for environments that step a linear plant"):
        ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), model_error=0.05)


def test_the_options_stay_hashable_and_the_robust_filter_pickles_and_decides_alike():
    options = FilterOptions(certificate=CertificateOptions(model_error={"mass_2": 0.01, "mass_1": 0.005}))
    assert options.certificate.model_error == (("mass_1", 0.005), ("mass_2", 0.01))
    hash(options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), options=options)
    safe.reset()
    for _ in range(5):
        safe.step(np.array([5.0]))
    copy = pickle.loads(pickle.dumps(safe))
    for _ in range(10):
        a, b = safe.step(np.array([5.0])), copy.step(np.array([5.0]))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[4]["safety_filter"]["certified"] == b[4]["safety_filter"]["certified"]


@pytest.mark.slow
def test_the_vector_filter_and_the_ecbf_clf_qp_take_the_declared_error():
    from agents import ECBFCLFQP
    from wrappers import ECBFSafetyVectorWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartSpring-v0", **chain_off(0.02))] * 2)
        nominal = gym.make("CartSpring-v0").unwrapped
        vector = ECBFSafetyVectorWrapper(envs, plant=nominal.plant, backup=nominal.backup, model_error=0.02)
        controller = ECBFCLFQP(gym.make("CartSpring-v0"), model_error=0.02)
    assert isinstance(vector.batch_filter.backup_certificate, RobustBackupCertificate)
    assert isinstance(controller.core.backup_certificate, RobustBackupCertificate)
    vector.reset(seed=0)
    for _ in range(30):
        _, _, _, _, infos = vector.step(np.full((2, 1), 5.0))
        record = infos["safety_filter"]
        assert not np.any(record["model_mismatch"]) and np.all(record["certified"])
    obs = np.zeros(6)
    controller.reset()
    for _ in range(30):
        action = controller(obs)
        assert np.all(np.isfinite(action)) and controller.last_decision.certified
        obs = nominal.transition(obs, action)


def test_a_rest_state_that_is_not_every_plants_equilibrium_is_refused():
    """The shifted bounds need A(theta) r = 0 for every plant: a ground spring of nominal stiffness 0 would move the
    rest states of the perturbed plants."""
    from safe_envs import SampledModel
    from safe_envs.backup import CartSpringBackup

    chain = cart_spring_plant(CartSpringParams())
    symbols = dict(chain.parametric.symbols, ground=sympy.Symbol("ground", positive=True))
    drift = chain.parametric.drift.copy()
    drift[3, 0] += (symbols["ground"] - 1) * chain.state_symbols[0]  # zero at the nominal ground = 1
    plant = ControlAffinePlant("grounded chain", chain.state_symbols, chain.drift, chain.input_matrix, chain.barrier,
                               parameters={**chain.parameters, "ground": 1.0},
                               parametric=ParametricDynamics(symbols, drift, chain.parametric.input_matrix))
    backup = CartSpringBackup(plant, 0.005, 5.0)
    with pytest.raises(ValueError, match="rest states to be equilibria of every plant"):
        RobustBackupCertificate(plant, SampledModel("zoh-linear", 0.005), backup, [plant.barrier], [-5.0], [5.0],
                                model_error=0.1)
