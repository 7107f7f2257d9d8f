"""Exponential CBFs (paper Sec. III.B): gains by pole placement, the row a u >= b, the outputs y_i, Corollary 2."""

import itertools
import warnings

import numpy as np
import pytest
import sympy

from safe_envs import CartSpringParams, ControlAffinePlant, cart_spring_plant
from safe_envs.paper import CART_SPRING_POLES
from wrappers import Corollary2Warning, ExponentialCBF, RelativeDegreeError
from wrappers.ecbf import chain_of_integrators

SEED = 4216
PAPER_POLES = np.array(CART_SPRING_POLES)  # -0.12 [10 ... 15], Sec. IV.A

# (masses, stiffness, x3_max)
CHAINS = [
    ((1.0, 1.0, 1.0), (1.0, 1.0), 3.15),
    ((1.0, 1.0, 1.0), (1.0, 1.0), 3.0),
    ((1.0, 2.0, 0.5), (3.0, 0.25), 2.0),
    ((0.4, 1.5, 2.5), (2.0, 0.6), -0.5),
    ((1.0, 3.0), (0.7,), 1.2),
    ((2.0, 1.0, 1.0, 0.5), (1.0, 2.0, 0.5), 4.0),
]

# Poles for each relative degree r = 2N, in the order they enter y_i (poles[i-1] = -p_i).
POLES = {
    4: [[-1.0, -2.0, -3.0, -4.0], [-0.5, -0.5, -2.0, -2.0]],
    6: [PAPER_POLES, PAPER_POLES[::-1], [-1.0] * 6, [-3.0, -0.2, -1.0, -5.0, -0.7, -2.0]],
    8: [-0.5 * np.arange(1.0, 9.0), [-1.5] * 8],
}
CASES = [(chain, tuple(poles)) for chain in CHAINS for poles in POLES[2 * len(chain[0])]]


def case_id(case):
    (masses, stiffness, x_max), poles = case
    return f"N{len(masses)}-m{'_'.join(map(str, masses))}-max{x_max}-p{'_'.join(f'{p:.3g}' for p in poles)}"


def make_plant(masses, stiffness, x_max):
    return cart_spring_plant(CartSpringParams(masses=masses, stiffness=stiffness, x3_max=x_max, x3_target=x_max - 0.2))


def linear_model(masses, stiffness):
    """A, B of the chain written from M x'' = -L x + e_1 u with L the spring Laplacian, and C with B(x) = C x + c."""
    n = len(masses)
    laplacian = np.zeros((n, n))
    for i, k in enumerate(stiffness):
        laplacian[np.ix_([i, i + 1], [i, i + 1])] += k * np.array([[1.0, -1.0], [-1.0, 1.0]])
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -laplacian / np.asarray(masses)[:, None]
    b = np.zeros((2 * n, 1))
    b[n, 0] = 1.0 / masses[0]
    c = np.zeros(2 * n)
    c[n - 1] = -1.0
    return a, b, c


def barrier_derivatives(a, b, c, x_max, x, u):
    """B, B', ..., B^(r) of B = x_max - x_N along x' = A x + B u, r = 2N; only the last depends on u."""
    r = a.shape[0]
    d = [c @ np.linalg.matrix_power(a, k) @ x for k in range(r)]
    d[0] += x_max
    d.append(c @ np.linalg.matrix_power(a, r) @ x + (c @ np.linalg.matrix_power(a, r - 1) @ b).item() * u)
    return np.array(d)


def output_polynomials(poles):
    """Coefficients (ascending powers of d/dt) of (d/dt + p_1) ... (d/dt + p_i), i = 0..r, with p_i = -poles[i-1]."""
    polynomials = [np.array([1.0])]
    for pole in poles:
        previous = polynomials[-1]
        p_i = -pole
        product = np.zeros(previous.size + 1)
        product[1:] += previous  # d/dt * previous
        product[:-1] += p_i * previous  # p_i * previous
        polynomials.append(product)
    return polynomials


def reference_outputs(a, b, c, x_max, poles, x, u=0.0):
    """y_0 .. y_r at (x, u), applying (d/dt + p_i) to the derivatives of the linear system."""
    d = barrier_derivatives(a, b, c, x_max, x, u)
    return np.array([poly @ d[: poly.size] for poly in output_polynomials(poles)])


def random_states(n_states, count=6, seed=SEED):
    return np.random.default_rng(seed).uniform(-2.0, 2.0, size=(count, n_states))


# --------------------------------------------------------------------------------------------------------------
# Gains.


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_gains_are_characteristic_polynomial(case):
    (masses, stiffness, x_max), poles = case
    plant = make_plant(masses, stiffness, x_max)
    cbf = ExponentialCBF(plant, plant.barrier, poles)
    r = 2 * len(masses)
    assert cbf.relative_degree == r
    np.testing.assert_array_equal(cbf.poles, np.asarray(poles, dtype=float))
    # prod (s - pole_i) = s^r + c_1 s^{r-1} + ... + c_r with c_j = e_j(-poles), the elementary symmetric sums
    # (Vieta, summed here over subsets, not by np.poly, which the code uses); the last row of F - G K is
    # -[k_1 ... k_r]: K = c reversed.
    p = -np.asarray(poles, dtype=float)
    vieta = [sum(np.prod(subset) for subset in itertools.combinations(p, j)) for j in range(1, r + 1)]
    np.testing.assert_allclose(cbf.gains, vieta[::-1], rtol=1e-9)
    f_b, g_b = chain_of_integrators(r)
    closed = f_b - g_b @ cbf.gains[None, :]
    # det(sI - (F - G K)) = prod (s - pole_i) at r + 1 points determines the monic polynomial of degree r: the
    # eigenvalues are the poles with their multiplicities, repeated ones included.
    for s_point in np.linspace(-1.0, 1.0, r + 1) + 0.3j:
        expected = np.prod(s_point - np.asarray(poles))
        assert np.linalg.det(s_point * np.eye(r) - closed) == pytest.approx(expected, rel=1e-8)
    # And the computed eigenvalues, each pole with its multiplicity k: a root of multiplicity k moves by about
    # (eps |F - G K|)^(1/k) in floating point (0.004 for -1 six times, 0.03 for -1.5 eight times).
    eigenvalues = np.linalg.eigvals(closed)
    scale = np.finfo(float).eps * max(1.0, np.abs(closed).max())
    for pole in np.unique(poles):
        multiplicity = int(np.sum(np.asarray(poles) == pole))
        nearest = np.sort(np.abs(eigenvalues - pole))[:multiplicity]
        tolerance = 1e-6 * abs(pole) if multiplicity == 1 else 10.0 * scale ** (1.0 / multiplicity)
        assert nearest.max() <= tolerance, (pole, nearest)


def test_chain_of_integrators():
    f, g = chain_of_integrators(4)
    eta = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(f @ eta, [2.0, 3.0, 4.0, 0.0])
    np.testing.assert_array_equal(g[:, 0], [0.0, 0.0, 0.0, 1.0])


def test_repeated_poles_gains_by_hand():
    plant = make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)
    cbf = ExponentialCBF(plant, plant.barrier, [-2.0] * 6)
    # (s + 2)^6 = s^6 + 12 s^5 + 60 s^4 + 160 s^3 + 240 s^2 + 192 s + 64.
    np.testing.assert_allclose(cbf.gains, [64.0, 192.0, 240.0, 160.0, 60.0, 12.0], rtol=1e-10)


def test_paper_gains_by_hand():
    plant = make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)
    cbf = ExponentialCBF(plant, plant.barrier, PAPER_POLES)
    p = -PAPER_POLES
    # k_1 = prod p_i and k_r = sum p_i. python-control places the six poles numerically: 1.4e-10 of k_1 on some
    # machines.
    assert cbf.gains[0] == pytest.approx(np.prod(p), rel=1e-9)
    assert cbf.gains[-1] == pytest.approx(np.sum(p), rel=1e-9)
    assert cbf.gains[-2] == pytest.approx(sum(p[i] * p[j] for i in range(6) for j in range(i + 1, 6)), rel=1e-9)


# --------------------------------------------------------------------------------------------------------------
# The row and the outputs y_i.


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_row_is_last_output(case):
    (masses, stiffness, x_max), poles = case
    plant = make_plant(masses, stiffness, x_max)
    a_mat, b_mat, c_row = linear_model(masses, stiffness)
    cbf = ExponentialCBF(plant, plant.barrier, poles)
    r = cbf.relative_degree
    gain = (c_row @ np.linalg.matrix_power(a_mat, r - 1) @ b_mat).item()
    rng = np.random.default_rng(SEED + 1)
    for x in random_states(plant.n_states):
        row = cbf.row(x)
        assert row.a.shape == (1,)
        np.testing.assert_allclose(row.a, [gain], rtol=1e-12)
        y_free = reference_outputs(a_mat, b_mat, c_row, x_max, poles, x, 0.0)[r]
        derivatives = barrier_derivatives(a_mat, b_mat, c_row, x_max, x, 0.0)
        scale = 1.0 + np.abs(derivatives).max() * max(1.0, np.abs(cbf.gains).max())
        # a u - b = y_r(x, u) for every u: the row is y_{r_b} >= 0 (Remark 6).
        assert row.b == pytest.approx(-y_free, abs=1e-10 * scale)
        boundary = -y_free / gain
        y_boundary = reference_outputs(a_mat, b_mat, c_row, x_max, poles, x, boundary)[r]
        assert y_boundary == pytest.approx(0.0, abs=1e-9 * scale)
        for u in rng.normal(scale=10.0, size=8):
            y_r = reference_outputs(a_mat, b_mat, c_row, x_max, poles, x, u)[r]
            assert float(row.a @ [u]) - row.b == pytest.approx(y_r, abs=1e-9 * scale)
            if abs(y_r) > 1e-6 * scale:
                assert (float(row.a @ [u]) >= row.b) == (y_r >= 0)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_outputs_match_independent_outputs(case):
    (masses, stiffness, x_max), poles = case
    plant = make_plant(masses, stiffness, x_max)
    a_mat, b_mat, c_row = linear_model(masses, stiffness)
    cbf = ExponentialCBF(plant, plant.barrier, poles)
    r = cbf.relative_degree
    for x in random_states(plant.n_states):
        reference = reference_outputs(a_mat, b_mat, c_row, x_max, poles, x)[:r]
        outputs = cbf.outputs(x)
        assert outputs.shape == (r,)
        scale = 1.0 + np.abs(barrier_derivatives(a_mat, b_mat, c_row, x_max, x, 0.0)).max() * np.prod(1 + np.abs(poles))
        np.testing.assert_allclose(outputs, reference, rtol=0, atol=1e-11 * scale)
        assert outputs[0] == pytest.approx(plant.evaluate_barrier(x), abs=1e-12)
        failures = [i for i in range(r) if reference[i] < -1e-9]
        assert cbf.corollary2_failures(x) == failures


def test_outputs_depend_on_pole_order():
    plant = make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)
    forward = ExponentialCBF(plant, plant.barrier, PAPER_POLES)
    backward = ExponentialCBF(plant, plant.barrier, PAPER_POLES[::-1])
    np.testing.assert_allclose(forward.gains, backward.gains, rtol=1e-9)
    x = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    # y_1 = B' + p_1 B: p_1 = 1.2 forward, 1.8 backward.
    barrier, rate = 3.15 - 0.3, -0.6
    assert forward.outputs(x)[1] == pytest.approx(rate + 1.2 * barrier, rel=1e-12)
    assert backward.outputs(x)[1] == pytest.approx(rate + 1.8 * barrier, rel=1e-12)
    # The row is the same: y_{r_b} does not depend on the order.
    assert forward.row(x).b == pytest.approx(backward.row(x).b, rel=1e-9)


def test_nonlinear_barrier_row():
    # A pendulum with B = cos(theta) - cos(theta_max), relative degree 2: the row is B'' + k_2 B' + k_1 B >= 0.
    theta, omega = sympy.symbols("theta omega", real=True)
    drift = sympy.Matrix([omega, -3.0 * sympy.sin(theta)])
    plant = ControlAffinePlant("Pendulum", (theta, omega), drift, sympy.Matrix([[0], [2.0]]), sympy.cos(theta) - 0.2)
    cbf = ExponentialCBF(plant, plant.barrier, [-1.5, -4.0])
    th, om = 0.7, -1.3
    b0 = np.cos(th) - 0.2
    b1 = -np.sin(th) * om
    b2_free = -np.cos(th) * om**2 - np.sin(th) * (-3.0 * np.sin(th))
    gain = -np.sin(th) * 2.0
    row = cbf.row(np.array([th, om]))
    np.testing.assert_allclose(row.a, [gain], rtol=1e-12)
    # (s + 1.5)(s + 4) = s^2 + 5.5 s + 6.
    assert row.b == pytest.approx(-(b2_free + 5.5 * b1 + 6.0 * b0), rel=1e-12)
    np.testing.assert_allclose(cbf.outputs(np.array([th, om])), [b0, b1 + 1.5 * b0], rtol=1e-12)


# --------------------------------------------------------------------------------------------------------------
# Corollary 2.


@pytest.mark.parametrize("chain", CHAINS, ids=lambda c: f"N{len(c[0])}-max{c[2]}")
def test_corollary2_fails_when_last_cart_rushes_at_limit(chain):
    masses, stiffness, x_max = chain
    plant = make_plant(masses, stiffness, x_max)
    n = len(masses)
    poles = POLES[2 * n][0]
    cbf = ExponentialCBF(plant, plant.barrier, poles)
    a_mat, b_mat, c_row = linear_model(masses, stiffness)
    x = np.zeros(2 * n)
    x[n - 1] = x_max - 0.1  # just inside the safe set
    x[2 * n - 1] = 5.0  # ... and moving fast toward the limit
    reference = reference_outputs(a_mat, b_mat, c_row, x_max, poles, x)
    assert reference[0] > 0 and reference[1] < 0
    failures = cbf.corollary2_failures(x)
    assert 1 in failures and 0 not in failures
    assert failures == [i for i in range(2 * n) if reference[i] < -1e-9]
    with pytest.warns(Corollary2Warning, match=rf"fails Corollary 2 for barrier .*y_1 = {reference[1]:.4g}"):
        assert cbf.check_initial_state(x) is False
    with pytest.raises(ValueError, match=r"y_1 = -[0-9.]+.* < 0"):
        cbf.check_initial_state(x, on_failure="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cbf.check_initial_state(x, on_failure="ignore") is False


@pytest.mark.parametrize("chain", CHAINS, ids=lambda c: f"N{len(c[0])}-max{c[2]}")
def test_corollary2_silent_at_rest(chain):
    masses, stiffness, x_max = chain
    plant = make_plant(masses, stiffness, x_max)
    n = len(masses)
    cbf = ExponentialCBF(plant, plant.barrier, POLES[2 * n][0], name="limit")
    x = np.zeros(2 * n)
    x[:n] = min(0.0, x_max - 1.0)  # all carts at rest, inside the safe set
    # At rest every derivative of B vanishes, so y_i = p_1 ... p_i B > 0.
    expected = np.cumprod(np.concatenate([[1.0], -np.asarray(POLES[2 * n][0])[:-1]])) * plant.evaluate_barrier(x)
    np.testing.assert_allclose(cbf.outputs(x), expected, rtol=1e-10)
    assert cbf.corollary2_failures(x) == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cbf.check_initial_state(x) is True
        assert cbf.check_initial_state(x, on_failure="raise") is True


def test_corollary2_unsafe_state_names_y0():
    plant = make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)
    cbf = ExponentialCBF(plant, plant.barrier, PAPER_POLES, name="x3 limit")
    x = np.array([0.0, 0.0, 3.5, 0.0, 0.0, 0.0])
    assert 0 in cbf.corollary2_failures(x)
    with pytest.raises(ValueError, match=r"for x3 limit with poles .*y_0 = -0\.35"):
        cbf.check_initial_state(x, on_failure="raise")


def test_corollary2_faster_poles_fix_it():
    # Corollary 2: y_1(x0) >= 0 iff p_1 >= -B'(x0) / B(x0).
    plant = make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)
    x = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 1.0])  # B = 1.15, B' = -1
    threshold = 1.0 / 1.15
    slow = ExponentialCBF(plant, plant.barrier, [-0.99 * threshold, -1, -1, -1, -1, -1])
    fast = ExponentialCBF(plant, plant.barrier, [-1.01 * threshold, -1, -1, -1, -1, -1])
    assert 1 in slow.corollary2_failures(x)
    assert 1 not in fast.corollary2_failures(x)


def test_check_initial_state_rejects_mode():
    plant = make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)
    cbf = ExponentialCBF(plant, plant.barrier, PAPER_POLES)
    with pytest.raises(ValueError, match="on_failure must be 'warn', 'raise' or 'ignore'; got 'loud'"):
        cbf.check_initial_state(np.zeros(6), on_failure="loud")


# --------------------------------------------------------------------------------------------------------------
# Validation.


@pytest.fixture(scope="module")
def paper_plant():
    return make_plant((1.0, 1.0, 1.0), (1.0, 1.0), 3.15)


@pytest.mark.parametrize(
    "poles, message",
    [
        ([-1.0] * 5, r"poles for barrier must have 6 entries.*got 5"),
        ([-1.0] * 7, r"poles for barrier must have 6 entries.*got 7"),
        (-1.0, r"poles for barrier must have 6 entries.*got a scalar"),
        ([[-1.0] * 6], r"poles for barrier must have 6 entries"),
        ([-1.0, -2.0, 0.0, -1.0, -1.0, -1.0], r"poles for barrier must be finite and strictly negative"),
        ([-1.0, -2.0, 0.5, -1.0, -1.0, -1.0], r"poles for barrier must be finite and strictly negative"),
        ([-1 + 1j, -1 - 1j, -1, -1, -1, -1], r"poles for barrier must be real"),
        ([-1.0, np.nan, -1.0, -1.0, -1.0, -1.0], r"poles for barrier must be finite and strictly negative"),
        ([-np.inf, -1.0, -1.0, -1.0, -1.0, -1.0], r"poles for barrier must be finite and strictly negative"),
    ],
    ids=["five", "seven", "scalar", "matrix", "zero", "positive", "complex", "nan", "inf"],
)
def test_invalid_poles(paper_plant, poles, message):
    with pytest.raises(ValueError, match=message):
        ExponentialCBF(paper_plant, paper_plant.barrier, poles)


def test_invalid_poles_name_the_barrier(paper_plant):
    with pytest.raises(ValueError, match=r"poles for x3 limit must have 6 entries"):
        ExponentialCBF(paper_plant, paper_plant.barrier, [-1.0, -2.0], name="x3 limit")


def test_real_valued_complex_poles_accepted(paper_plant):
    cbf = ExponentialCBF(paper_plant, paper_plant.barrier, np.array(PAPER_POLES, dtype=complex))
    assert cbf.poles.dtype == float
    np.testing.assert_allclose(cbf.gains, np.poly(PAPER_POLES)[1:][::-1], rtol=1e-9)


def test_barrier_without_relative_degree(paper_plant):
    with pytest.raises(RelativeDegreeError, match="barrier"):
        ExponentialCBF(paper_plant, sympy.Integer(1), [-1.0])


def test_gains_stay_exact_at_high_relative_degree():
    """A chain of 8 carts (r = 16): place alone is off by about 3e-2; the gains are the exact coefficients."""
    from safe_envs.cart_spring import CartSpringParams, cart_spring_plant

    plant = cart_spring_plant(CartSpringParams(masses=(1.0,) * 8, stiffness=(1.0,) * 7))
    poles = (-1.2 * (1.0 + 0.1 * np.arange(16))).tolist()
    cbf = ExponentialCBF(plant, plant.barrier, poles)
    assert cbf.relative_degree == 16
    exact = np.poly(poles)[1:][::-1]
    np.testing.assert_allclose(cbf.gains, exact, rtol=1e-14)
    assert cbf.gains[0] == pytest.approx(np.prod(-np.array(poles)), rel=1e-12)
