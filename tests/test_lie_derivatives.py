"""Lie derivatives and relative degree, checked against the paper's matrices (eq. 46) and finite differences."""

import sys

import numpy as np
import pytest
import sympy

from safe_envs import CartSpringParams, ControlAffinePlant, cart_spring_plant
from wrappers import RelativeDegreeError, lie_derivatives

SEED = 20160706

# (masses, stiffness, x3_max, x3_target) for chains of 1, 2, 3 and 4 carts.
CHAINS = [
    ((1.0, 1.0, 1.0), (1.0, 1.0), 3.15, 3.0),
    ((1.0, 2.0, 0.5), (3.0, 0.25), 3.0, 2.5),
    ((0.3, 4.0, 1.7), (2.0, 5.0), -1.0, 0.4),
    ((2.0,), (), 0.5, 0.0),
    ((1.0, 3.0), (0.7,), 1.2, 1.0),
    ((1.0, 2.0, 3.0, 4.0), (1.0, 2.0, 3.0), 4.5, 4.0),
    ((0.5, 0.5, 2.0, 1.5), (4.0, 1.0, 0.5), 10.0, 9.0),
]
THREE_CARTS = [chain for chain in CHAINS if len(chain[0]) == 3]


def chain_ids(chain):
    masses, stiffness, x_max, _ = chain
    return f"N{len(masses)}-m{'_'.join(map(str, masses))}-k{'_'.join(map(str, stiffness))}-max{x_max}"


def make_plant(chain):
    masses, stiffness, x_max, target = chain
    return cart_spring_plant(CartSpringParams(masses=masses, stiffness=stiffness, x3_max=x_max, x3_target=target))


def eq46(m1, m2, m3, k1, k2):
    """Paper eq. (46) written out by hand (k1 = k2 = k in the paper; one k per spring here)."""
    a = np.array(
        [
            [0, 0, 0, 1, 0, 0],
            [0, 0, 0, 0, 1, 0],
            [0, 0, 0, 0, 0, 1],
            [-k1 / m1, k1 / m1, 0, 0, 0, 0],
            [k1 / m2, -(k1 + k2) / m2, k2 / m2, 0, 0, 0],
            [0, k2 / m3, -k2 / m3, 0, 0, 0],
        ],
        dtype=float,
    )
    b = np.array([[0], [0], [0], [1 / m1], [0], [0]], dtype=float)
    return a, b


def chain_matrices(masses, stiffness):
    """A, B of an N-cart chain from the incidence matrix D of the springs: M x'' = -D' diag(k) D x + e_1 u."""
    n = len(masses)
    incidence = np.zeros((n - 1, n))
    for i in range(n - 1):
        incidence[i, i], incidence[i, i + 1] = -1.0, 1.0
    laplacian = incidence.T @ np.diag(stiffness) @ incidence if n > 1 else np.zeros((1, 1))
    inv_mass = np.diag(1.0 / np.asarray(masses, dtype=float))
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-inv_mass @ laplacian, np.zeros((n, n))]])
    b = np.zeros((2 * n, 1))
    b[n, 0] = 1.0 / masses[0]
    return a, b


def random_states(n_states, count=5, seed=SEED):
    return np.random.default_rng(seed).uniform(-3.0, 3.0, size=(count, n_states))


# --------------------------------------------------------------------------------------------------------------
# The plant itself: f(x) = A x, g(x) = B.


@pytest.mark.parametrize("chain", THREE_CARTS, ids=chain_ids)
def test_cart_spring_matches_eq46(chain):
    masses, stiffness, _, _ = chain
    plant = make_plant(chain)
    a_ref, b_ref = eq46(*masses, *stiffness)
    assert plant.n_states == 6 and plant.n_inputs == 1
    for x in random_states(6):
        np.testing.assert_allclose(plant.f(x), a_ref @ x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plant.g(x), b_ref, rtol=1e-12, atol=0)
        u = np.array([0.7])
        np.testing.assert_allclose(plant.dynamics(x, u), a_ref @ x + b_ref @ u, rtol=1e-12, atol=1e-12)
    assert plant.is_linear
    a, b = plant.linear_matrices()
    np.testing.assert_allclose(a, a_ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=0)


@pytest.mark.parametrize("chain", CHAINS, ids=chain_ids)
def test_cart_spring_matches_incidence_model(chain):
    masses, stiffness, x_max, _ = chain
    plant = make_plant(chain)
    a_ref, b_ref = chain_matrices(masses, stiffness)
    a, b = plant.linear_matrices()
    np.testing.assert_allclose(a, a_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=0)
    for x in random_states(plant.n_states):
        np.testing.assert_allclose(plant.f(x), a_ref @ x, rtol=1e-12, atol=1e-12)
        assert plant.evaluate_barrier(x) == pytest.approx(x_max - x[len(masses) - 1], abs=1e-12)


# --------------------------------------------------------------------------------------------------------------
# Lie derivatives on the chain: L_f^k h = C A^k x (+ constant), L_g L_f^{r-1} h = C A^{r-1} B.


def check_linear_chain(plant, expression, a, b, c_row, constant):
    n_carts = plant.n_states // 2
    lie = lie_derivatives(plant, expression)
    r = 2 * n_carts
    assert lie.relative_degree == r
    assert len(lie.lie_f) == r + 1 and len(lie.lie_g_lie_f) == 1
    powers = [np.linalg.matrix_power(a, k) for k in range(r + 1)]
    # Below the relative degree the input does not appear: C A^k B = 0 for k < r - 1.
    for k in range(r - 1):
        assert abs((c_row @ powers[k] @ b).item()) < 1e-12
    lie_g_ref = (c_row @ powers[r - 1] @ b).item()
    assert abs(lie_g_ref) > 1e-9
    for x in random_states(plant.n_states):
        reference = np.array([c_row @ powers[k] @ x for k in range(r + 1)])
        reference[0] += constant
        eta, lie_f_r, lie_g = lie(x)
        assert eta.shape == (r,) and lie_g.shape == (1,)
        scale = 1.0 + np.abs(reference)
        np.testing.assert_allclose(eta, reference[:r], rtol=0, atol=1e-10 * scale[:r].max())
        assert lie_f_r == pytest.approx(reference[r], rel=1e-10, abs=1e-10)
        np.testing.assert_allclose(lie_g, [lie_g_ref], rtol=1e-12)
        # The symbolic chain itself, evaluated by substitution rather than through the compiled function.
        subs = dict(zip(plant.state_symbols, x))
        symbolic = np.array([float(term.subs(subs)) for term in lie.lie_f])
        np.testing.assert_allclose(symbolic, reference, rtol=0, atol=1e-10 * scale.max())
        assert float(sympy.sympify(lie.lie_g_lie_f[0]).subs(subs)) == pytest.approx(lie_g_ref, rel=1e-12)


@pytest.mark.parametrize("chain", CHAINS, ids=chain_ids)
def test_barrier_chain_is_linear_output_chain(chain):
    masses, stiffness, x_max, _ = chain
    plant = make_plant(chain)
    n = len(masses)
    c_row = np.zeros(2 * n)
    c_row[n - 1] = -1.0  # B = x_max - x_N = C x + x_max with C = -e_N
    check_linear_chain(plant, plant.barrier, *chain_matrices(masses, stiffness), c_row, x_max)


@pytest.mark.parametrize("chain", CHAINS, ids=chain_ids)
def test_tracking_output_chain(chain):
    masses, stiffness, _, target = chain
    plant = make_plant(chain)
    n = len(masses)
    c_row = np.zeros(2 * n)
    c_row[n - 1] = 1.0  # y = x_N - x3d
    check_linear_chain(plant, plant.output[0], *chain_matrices(masses, stiffness), c_row, -target)


def test_relative_degree_of_other_carts():
    # Cart k (1-based) on a 4-cart chain: the force reaches it through k - 1 springs, relative degree 2 k.
    plant = cart_spring_plant(CartSpringParams(masses=(1.0, 2.0, 3.0, 4.0), stiffness=(1.0, 2.0, 3.0)))
    positions = plant.state_symbols[:4]
    velocities = plant.state_symbols[4:]
    for k, (pos, vel) in enumerate(zip(positions, velocities), start=1):
        assert lie_derivatives(plant, 5 - pos).relative_degree == 2 * k
        assert lie_derivatives(plant, vel).relative_degree == 2 * k - 1


def test_cache_is_per_plant():
    # Two plants with the same symbols but different masses must not share a derivation.
    light = cart_spring_plant(CartSpringParams(masses=(1.0, 1.0, 1.0)))
    heavy = cart_spring_plant(CartSpringParams(masses=(2.0, 1.0, 1.0)))
    x = np.zeros(6)
    _, _, g_light = lie_derivatives(light, light.barrier)(x)
    _, _, g_heavy = lie_derivatives(heavy, heavy.barrier)(x)
    # x3^(6) = k1 k2 / (m1 m2 m3) u, so L_g L_f^5 B = -k1 k2 / (m1 m2 m3).
    np.testing.assert_allclose(g_light, [-1.0], rtol=1e-12)
    np.testing.assert_allclose(g_heavy, [-0.5], rtol=1e-12)
    assert lie_derivatives(light, light.barrier) is lie_derivatives(light, light.barrier, name="other")


# --------------------------------------------------------------------------------------------------------------
# Nonlinear plants: finite differences of h along the flow.


def pendulum():
    theta, omega = sympy.symbols("theta omega", real=True)
    gravity, length, mass, damping = 9.81, 0.8, 1.3, 0.4
    drift = sympy.Matrix([omega, -gravity / length * sympy.sin(theta) - damping * omega])
    input_matrix = sympy.Matrix([[0], [1 / (mass * length**2)]])
    plant = ControlAffinePlant("Pendulum", (theta, omega), drift, input_matrix, barrier=sympy.cos(theta) + 0.5)
    return plant, (theta, omega)


def unicycle():
    px, py, heading, speed = sympy.symbols("px py heading speed", real=True)
    drift = sympy.Matrix([speed * sympy.cos(heading), speed * sympy.sin(heading), 0, -0.3 * speed])
    input_matrix = sympy.Matrix([[0, 0], [0, 0], [1, 0], [0, 1]])  # turn rate, acceleration
    plant = ControlAffinePlant("Unicycle", (px, py, heading, speed), drift, input_matrix, barrier=4 - px**2 - py**2)
    return plant, (px, py, heading, speed)


def flexible_joint():
    q, qm, w, wm = sympy.symbols("q qm w wm", real=True)
    mgl, inertia, motor, k = 2.0, 0.7, 0.2, 5.0
    drift = sympy.Matrix([w, wm, (-mgl * sympy.sin(q) - k * (q - qm)) / inertia, k * (q - qm) / motor])
    input_matrix = sympy.Matrix([[0], [0], [0], [1 / motor]])
    plant = ControlAffinePlant("FlexibleJoint", (q, qm, w, wm), drift, input_matrix, barrier=sympy.cos(q) + 0.2)
    return plant, (q, qm, w, wm)


def numeric(plant, expression):
    function = sympy.lambdify(plant.state_symbols, expression, modules="numpy")
    return lambda x: float(function(*x))


def along(function, field, step):
    """x -> d/dt function(x(t)) at t = 0 along x' = field(x): a central-difference Jacobian-vector product,
    Richardson-extrapolated (steps ``step`` and ``step / 2``) to fourth order."""

    def derivative(x):
        direction = field(x)

        def central(e):
            return (function(x + e * direction) - function(x - e * direction)) / (2.0 * e)

        return (4.0 * central(step / 2.0) - central(step)) / 3.0

    return derivative


def nested_lie_f(plant, function, order, step):
    for _ in range(order):
        function = along(function, plant.f, step)
    return function


# (plant factory, barrier builder, expected relative degree, finite-difference step)
NONLINEAR = [
    ("pendulum-cos", pendulum, lambda s: sympy.cos(s[0]) + 0.5, 2, 1e-3),
    ("pendulum-speed", pendulum, lambda s: 4 - s[1] ** 2 + sympy.sin(s[0]), 1, 1e-4),
    ("unicycle-disc", unicycle, lambda s: 4 - s[0] ** 2 - s[1] ** 2, 2, 1e-3),
    ("unicycle-heading", unicycle, lambda s: sympy.cos(s[2]) * s[3] + s[0], 1, 1e-4),
    ("flexible-joint", flexible_joint, lambda s: sympy.cos(s[0]) + 0.2, 4, 1e-2),
]


@pytest.mark.parametrize("case", NONLINEAR, ids=[case[0] for case in NONLINEAR])
def test_nonlinear_lie_derivatives_match_finite_differences(case):
    _, factory, build, degree, step = case
    plant, symbols = factory()
    h_expr = build(symbols)
    lie = lie_derivatives(plant, h_expr)
    assert lie.relative_degree == degree
    h = numeric(plant, h_expr)
    rng = np.random.default_rng(SEED)
    tolerance = 1e-7 if degree <= 2 else 1e-5
    for x in rng.uniform(-1.5, 1.5, size=(4, plant.n_states)):
        eta, lie_f_r, lie_g = lie(x)
        assert eta.shape == (degree,) and lie_g.shape == (plant.n_inputs,)
        assert eta[0] == pytest.approx(h(x), rel=1e-12, abs=1e-12)
        for k in range(1, degree + 1):
            fd = nested_lie_f(plant, h, k, step)(x)
            value = eta[k] if k < degree else lie_f_r
            assert value == pytest.approx(fd, rel=tolerance, abs=tolerance), f"L_f^{k} h at {x}"
        # h^(r)(x, u) = d/dt L_f^{r-1} h along f + g u; its derivative in u_j is L_g L_f^{r-1} h [j].
        top = nested_lie_f(plant, h, degree - 1, step)
        for j in range(plant.n_inputs):
            unit = np.eye(plant.n_inputs)[j]

            def h_r(x_, delta):
                return along(top, lambda z: plant.dynamics(z, delta * unit), step)(x_)

            fd_gain = (h_r(x, 1.0) - h_r(x, -1.0)) / 2.0
            assert lie_g[j] == pytest.approx(fd_gain, rel=tolerance, abs=tolerance), f"L_g L_f^{degree - 1} h [{j}]"
        # Below the relative degree the input must not change the derivative.
        for k in range(degree - 1):
            low = nested_lie_f(plant, h, k, step)
            for j in range(plant.n_inputs):
                pushed = along(low, lambda z: plant.dynamics(z, 3.0 * np.eye(plant.n_inputs)[j]), step)(x)
                assert pushed == pytest.approx(along(low, plant.f, step)(x), rel=tolerance, abs=tolerance)


def test_unicycle_lie_derivatives_by_hand():
    plant, (px, py, heading, speed) = unicycle()
    lie = lie_derivatives(plant, 4 - px**2 - py**2)
    x = np.array([0.3, -1.1, 0.8, 1.7])
    p, q, th, v = x
    eta, lie_f_2, lie_g = lie(x)
    lf = -2 * v * (p * np.cos(th) + q * np.sin(th))
    # d/dt of lf along f: v' = -0.3 v, p' = v cos, q' = v sin, th' = 0.
    lf2 = -2 * (-0.3 * v) * (p * np.cos(th) + q * np.sin(th)) - 2 * v * (v * np.cos(th) ** 2 + v * np.sin(th) ** 2)
    lg = np.array([-2 * v * (-p * np.sin(th) + q * np.cos(th)), -2 * (p * np.cos(th) + q * np.sin(th))])
    np.testing.assert_allclose(eta, [4 - p**2 - q**2, lf], rtol=1e-12)
    assert lie_f_2 == pytest.approx(lf2, rel=1e-12)
    np.testing.assert_allclose(lie_g, lg, rtol=1e-12)


# --------------------------------------------------------------------------------------------------------------
# Errors.


def decoupled_plant():
    p, v, z = sympy.symbols("p v z", real=True)
    # z' = -z is not reachable from u: no function of z alone has a relative degree.
    plant = ControlAffinePlant("Decoupled", (p, v, z), sympy.Matrix([v, -p, -z]), sympy.Matrix([[0], [1], [0]]), 1 - p)
    return plant, (p, v, z)


def test_relative_degree_error_unreachable_state():
    plant, (p, v, z) = decoupled_plant()
    assert issubclass(RelativeDegreeError, ValueError)
    with pytest.raises(RelativeDegreeError, match=r"barrier 0 = .*z.* has no relative degree on plant 'Decoupled'"):
        lie_derivatives(plant, 1 - z**2, name="barrier 0")
    # The same plant with a reachable function is fine.
    assert lie_derivatives(plant, 1 - p).relative_degree == 2
    assert lie_derivatives(plant, v + z).relative_degree == 1


@pytest.mark.parametrize("expression", [sympy.Integer(3), sympy.Float(0.5)])
def test_relative_degree_error_constant(expression):
    plant = cart_spring_plant(CartSpringParams())
    with pytest.raises(RelativeDegreeError, match=r"my barrier = .* has no relative degree on plant 'CartSpring'"):
        lie_derivatives(plant, expression, name="my barrier")


def test_relative_degree_error_disguised_constant():
    plant, (theta, omega) = pendulum()
    with pytest.raises(RelativeDegreeError, match="barrier"):
        lie_derivatives(plant, sympy.sin(theta) ** 2 + sympy.cos(theta) ** 2, name="barrier")


def test_unknown_symbol_is_rejected():
    plant = cart_spring_plant(CartSpringParams())
    stranger = sympy.Symbol("w", real=True)
    with pytest.raises(ValueError, match=r"barrier 1 may depend only on the state symbols .*\['w'\]"):
        lie_derivatives(plant, plant.barrier + stranger, name="barrier 1")


def test_non_scalar_expression_is_rejected():
    plant = cart_spring_plant(CartSpringParams())
    with pytest.raises(ValueError, match=r"must be a scalar expression; got a matrix of shape \(2, 1\)"):
        lie_derivatives(plant, sympy.Matrix([plant.barrier, plant.barrier]))
    # A 1x1 matrix is a scalar.
    assert lie_derivatives(plant, sympy.Matrix([plant.barrier])).relative_degree == 6


# --------------------------------------------------------------------------------------------------------------
# The chain on Python floats (math) and with numpy: one expression, two compilations.


@pytest.mark.parametrize("case", NONLINEAR, ids=[case[0] for case in NONLINEAR])
def test_float_chain_matches_numpy_chain(case):
    _, factory, build, _, _ = case
    plant, symbols = factory()
    lie = lie_derivatives(plant, build(symbols))
    assert lie._evaluate_floats is not None  # these plants use only functions the math module has
    rng = np.random.default_rng(SEED)
    for x in rng.uniform(-3.0, 3.0, (20, plant.n_states)):
        floats = lie.values(x.tolist())
        assert all(type(value) is float for value in floats)
        reference = np.asarray(lie._evaluate(*x), dtype=float).reshape(-1)
        np.testing.assert_allclose(floats, reference, rtol=1e-12, atol=1e-12)
        # __call__ packs the same values into eta, L_f^r h and L_g L_f^{r-1} h.
        eta, lie_f_r, lie_g = lie(x)
        np.testing.assert_allclose(np.concatenate([eta, [lie_f_r], lie_g]), reference, rtol=1e-12, atol=1e-12)


def test_float_chain_domain_errors_give_non_finite_values_not_exceptions():
    """log(theta) at theta < 0 (math raises ValueError) and 1/theta at 0 (ZeroDivisionError): the chain answers as
    numpy does, with nan and inf, for the caller (the filter) to find non-finite."""
    plant, (theta, _) = pendulum()
    log_chain = lie_derivatives(plant, sympy.log(theta) + 3)
    values = log_chain.values([-1.5, 0.1])
    assert np.isnan(values[0]) and np.isfinite(values[1:]).all()
    inverse_chain = lie_derivatives(plant, 1 / theta + 2)
    values = inverse_chain.values([0.0, 0.0])
    assert np.isinf(values[0]) and not np.isfinite(values).all()
    eta, _, _ = inverse_chain(np.array([0.0, 0.0]))
    assert np.isinf(eta[0])


def test_untrusted_float_translation_falls_back_to_numpy(monkeypatch):
    """A math translation that cannot run (a function the math module lacks: NameError) is not used at all."""
    module = sys.modules["wrappers.lie_derivatives"]  # the package exports a function of the same name
    real_lambdify = sympy.lambdify

    def lambdify(args, expressions, modules=None, **kwargs):
        if modules == "math":
            return lambda *x: undefined_function(*x)  # noqa: F821 - the NameError a missing name gives
        return real_lambdify(args, expressions, modules=modules, **kwargs)

    monkeypatch.setattr(module.sympy, "lambdify", lambdify)
    plant, (theta, omega) = pendulum()
    lie = lie_derivatives(plant, sympy.cos(theta) + 0.25 * omega)
    assert lie._evaluate_floats is None
    x = [0.3, -0.7]
    np.testing.assert_allclose(lie.values(x), np.asarray(lie._evaluate(*x), dtype=float), rtol=0, atol=0)


def test_float_chain_returns_floats_where_python_would_not():
    """A cube root of a negative float is complex in Python and nan in numpy; a constant entry would print as an
    int: the chain still answers in floats, nan where numpy gives nan, and keeps constants to the last bit."""
    plant, (theta, omega) = pendulum()
    cube_root = lie_derivatives(plant, (theta + 2) ** sympy.Rational(1, 3) + 1 + 0 * omega)
    assert not cube_root._floats_are_real
    inside, outside = cube_root.values([-0.5, 0.2]), cube_root.values([-3.0, 0.2])
    assert all(type(value) is float for value in inside + outside)
    np.testing.assert_allclose(inside, np.asarray(cube_root._evaluate(-0.5, 0.2), dtype=float), rtol=1e-12)
    assert np.isnan(outside).all()
    # The cart chain's L_g L_f^5 B is the constant -k1 k2 / (m1 m2 m3): a float, the exact double.
    chain_plant = cart_spring_plant(CartSpringParams(masses=(1.0, 3.0, 1.0), stiffness=(1.0, 1.0)))
    cart_chain = lie_derivatives(chain_plant, chain_plant.barrier)
    assert cart_chain._floats_are_real
    values = cart_chain.values([0.1] * 6)
    assert all(type(value) is float for value in values) and values[-1] == -1.0 / 3.0
