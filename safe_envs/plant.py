"""The revealed plant: a control-affine model x' = f(x) + g(x) u (paper eq. 1), symbolic and numeric.

Every environment in :mod:`safe_envs` exposes one :class:`ControlAffinePlant` as ``env.unwrapped.plant``. It holds
the symbolic model (for exact Lie derivatives), numeric ``f`` and ``g`` compiled once, the safety constraint
``B(x) >= 0`` and the tracking output ``y = h(x)`` (paper eq. 2) that the paper's controllers regulate to zero.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import sympy

from safe_envs.compiled import lambdified

__all__ = ["ControlAffinePlant", "ParametricDynamics", "zoh_matrices"]


def zoh_matrices(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold matrices (Ad, Bd) of x' = A x + B u over ``dt`` [s]:
    expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    phi = scipy.linalg.expm(block * dt)
    return phi[:n, :n], phi[:n, n:]


@dataclass(frozen=True)
class ParametricDynamics:
    """The model as a function of its physical parameters: f(x, theta) and g(x, theta) with theta symbolic, so that
    a certificate can bound how the dynamics move when the parameters do (a declared model error).

    Attributes
    ----------
    symbols : mapping of str to sympy.Symbol
        One symbol per physical parameter, under the names of ``plant.parameters``.
    drift : sympy.Matrix, shape (n, 1)
        f(x, theta), in the plant's state symbols and ``symbols``.
    input_matrix : sympy.Matrix, shape (n, m)
        g(x, theta).
    """

    symbols: Mapping[str, sympy.Symbol]
    drift: sympy.Matrix
    input_matrix: sympy.Matrix

    def at(self, values: Mapping[str, float]) -> tuple[sympy.Matrix, sympy.Matrix]:
        """(f, g) with the parameters set to ``values`` (every name of :attr:`symbols`)."""
        substitution = {self.symbols[name]: sympy.nsimplify(values[name]) for name in self.symbols}
        return self.drift.subs(substitution), self.input_matrix.subs(substitution)


class ControlAffinePlant:
    """A control-affine model ``x' = f(x) + g(x) u`` with its safety constraint and tracking output.

    Parameters
    ----------
    name : str
        Short name of the model, for example ``"CartSpring"``.
    state_symbols : sequence of sympy.Symbol
        The n state variables, in the order of the state vector.
    drift : sympy.Matrix, shape (n, 1)
        f(x), the drift vector field.
    input_matrix : sympy.Matrix, shape (n, m)
        g(x), one column per input.
    barrier : sympy.Expr
        The environment's safety constraint B(x); the safe set is ``B(x) >= 0``.
    output : sympy.Matrix, shape (p, 1), optional
        The tracking output y = h(x) whose zero is the control goal (paper eq. 2).
    state_labels, state_units, input_labels, input_units : sequence of str, optional
        Names and units of the state and input entries, for plots and docs.
    parameters : mapping of str to float, optional
        The physical parameters the model was built from, by name (the environment's keyword names), with their
        values in the model: what a declared model error refers to. Default: none declared.
    parametric : ParametricDynamics, optional
        The same f and g with the parameters symbolic (names of ``parameters``), checked to agree with ``drift``
        and ``input_matrix`` at ``parameters``: what a robust certificate bounds the model error with.

    Notes
    -----
    The numeric functions are compiled with :func:`sympy.lambdify` once, here (once per process for equal
    definitions, :func:`safe_envs.compiled.lambdified`); they are evaluated every step. A plant pickles as its
    symbolic definition and compiles again when loaded, so environments and filters holding one pickle too.
    """

    def __init__(
        self,
        name: str,
        state_symbols: Sequence[sympy.Symbol],
        drift: sympy.Matrix,
        input_matrix: sympy.Matrix,
        barrier: sympy.Expr,
        output: sympy.Matrix | None = None,
        *,
        state_labels: Sequence[str] | None = None,
        state_units: Sequence[str] | None = None,
        input_labels: Sequence[str] | None = None,
        input_units: Sequence[str] | None = None,
        parameters: Mapping[str, float] | None = None,
        parametric: ParametricDynamics | None = None,
    ):
        self.name = name
        self.state_symbols = tuple(state_symbols)
        self.drift = sympy.Matrix(drift)
        self.input_matrix = sympy.Matrix(input_matrix)
        n = len(self.state_symbols)
        if self.drift.shape != (n, 1):
            raise ValueError(f"drift must have shape ({n}, 1), one row per state; got {self.drift.shape}")
        if self.input_matrix.shape[0] != n:
            raise ValueError(
                f"input_matrix must have {n} rows, one per state; got shape {self.input_matrix.shape}"
            )
        self.barrier = sympy.sympify(barrier)
        self.output = None if output is None else sympy.Matrix(output)
        self.state_labels = tuple(state_labels) if state_labels else tuple(str(s) for s in self.state_symbols)
        self.state_units = tuple(state_units) if state_units else ("",) * n
        m = self.input_matrix.shape[1]
        self.input_labels = tuple(input_labels) if input_labels else tuple(f"u{i + 1}" for i in range(m))
        self.input_units = tuple(input_units) if input_units else ("",) * m
        self.parameters = {str(key): float(value) for key, value in (parameters or {}).items()}
        self.parametric = parametric

        self._compile()
        if parametric is not None:
            self._check_parametric(parametric)

    def _check_parametric(self, parametric: ParametricDynamics) -> None:
        """The parametric form must name exactly the plant's parameters and agree with it at their values (checked
        at probe states, to rounding)."""
        if set(parametric.symbols) != set(self.parameters):
            raise ValueError(f"parametric must name the plant's parameters {sorted(self.parameters)}; got "
                             f"{sorted(parametric.symbols)}")
        # Compiled once per parametric definition (not per parameter set): f and g of (x, theta).
        theta = [parametric.symbols[name] for name in parametric.symbols]
        f = lambdified((*self.state_symbols, *theta), list(parametric.drift))
        g = lambdified((*self.state_symbols, *theta), parametric.input_matrix.tolist())
        values = [self.parameters[name] for name in parametric.symbols]
        rng = np.random.default_rng(0)
        for _ in range(4):
            x = rng.normal(size=self.n_states)
            if not (np.allclose(np.asarray(f(*x, *values), float).ravel(), self.f(x), rtol=1e-12, atol=1e-12)
                    and np.allclose(np.asarray(g(*x, *values), float).ravel(), self.g(x).ravel(), rtol=1e-12,
                                    atol=1e-12)):
                raise ValueError(f"parametric does not agree with the plant's drift and input matrix at its "
                                 f"parameters (probe state {x})")

    # The compiled functions: left out of a pickle (a lambdified function does not pickle) and compiled again on
    # loading from the symbolic definition, which is what a pickled plant holds.
    _COMPILED = ("_f", "_g", "_barrier", "_dynamics", "_output")
    parametric: ParametricDynamics | None = None  # plants pickled before it existed have none

    def _compile(self) -> None:
        self._f = lambdified(self.state_symbols, list(self.drift))
        self._g = lambdified(self.state_symbols, self.input_matrix.tolist())
        self._barrier = lambdified(self.state_symbols, self.barrier)
        self._output = None if self.output is None else lambdified(self.state_symbols, list(self.output))
        # f + g u as one compiled function of (x, u): the integrators call it several times per step.
        inputs = sympy.symbols(f"_u0:{self.n_inputs}", real=True)
        closed = self.drift + self.input_matrix * sympy.Matrix(inputs)
        self._dynamics = lambdified((*self.state_symbols, *inputs), list(closed))

    def __getstate__(self) -> dict:
        return {name: value for name, value in self.__dict__.items() if name not in self._COMPILED}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._compile()  # once per definition and process (safe_envs.compiled): the same code, bit for bit

    @property
    def n_states(self) -> int:
        """Dimension n of the state."""
        return len(self.state_symbols)

    @property
    def n_inputs(self) -> int:
        """Dimension m of the input."""
        return self.input_matrix.shape[1]

    @property
    def state_vector(self) -> sympy.Matrix:
        """The state symbols as an (n, 1) sympy column, the argument of user-written barriers."""
        return sympy.Matrix(self.state_symbols)

    def f(self, x: np.ndarray) -> np.ndarray:
        """Drift f(x), shape (n,)."""
        return np.asarray(self._f(*x), dtype=float).reshape(self.n_states)

    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix g(x), shape (n, m)."""
        return np.asarray(self._g(*x), dtype=float).reshape(self.n_states, self.n_inputs)

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State derivative f(x) + g(x) u, shape (n,)."""
        return np.array(self._dynamics(*x, *np.asarray(u, dtype=float).reshape(self.n_inputs)), dtype=float)

    def rk4_step(self, x: np.ndarray, u: np.ndarray, dt: float, substeps: int = 1) -> np.ndarray:
        """The state after ``dt`` [s] with ``u`` held (zero-order hold), by ``substeps`` classical RK4 steps."""
        h = dt / substeps
        x = np.asarray(x, dtype=float)
        # The compiled f + g u called directly, with u unpacked once: the same arithmetic as :meth:`dynamics`
        # (bit for bit), without re-validating the held input four times per substep.
        closed_loop = self._dynamics
        inputs = tuple(np.asarray(u, dtype=float).reshape(self.n_inputs))
        for _ in range(substeps):
            k1 = np.array(closed_loop(*x, *inputs), dtype=float)
            k2 = np.array(closed_loop(*(x + 0.5 * h * k1), *inputs), dtype=float)
            k3 = np.array(closed_loop(*(x + 0.5 * h * k2), *inputs), dtype=float)
            k4 = np.array(closed_loop(*(x + h * k3), *inputs), dtype=float)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def evaluate_barrier(self, x: np.ndarray) -> float:
        """The safety constraint B(x); the state is safe when it is >= 0."""
        return float(self._barrier(*x))

    def evaluate_output(self, x: np.ndarray) -> np.ndarray:
        """The tracking output y = h(x) (paper eq. 2), shape (p,); ``ValueError`` if the plant declares none."""
        if self._output is None:
            raise ValueError(f"plant {self.name!r} has no tracking output (output=None)")
        return np.asarray(self._output(*x), dtype=float).reshape(self.output.shape[0])

    @property
    def is_linear(self) -> bool:
        """True when f is linear in x and g is constant (f may have no constant term)."""
        x = self.state_symbols
        jac = self.drift.jacobian(x)
        return (
            all(sympy.Matrix(jac).diff(s).is_zero_matrix for s in x)
            and all(self.input_matrix.diff(s).is_zero_matrix for s in x)
            and (self.drift - jac * self.state_vector).applyfunc(sympy.expand).is_zero_matrix
        )

    def linear_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """The matrices (A, B) of x' = A x + B u, for a linear plant.

        Raises
        ------
        ValueError
            If the plant is not linear (see :attr:`is_linear`).
        """
        if not self.is_linear:
            raise ValueError(f"plant {self.name!r} is not linear: it has no constant (A, B) matrices")
        a = np.array(self.drift.jacobian(self.state_symbols), dtype=float)
        b = np.array(self.input_matrix, dtype=float)
        return a, b

    def __repr__(self) -> str:
        return f"ControlAffinePlant({self.name!r}, n_states={self.n_states}, n_inputs={self.n_inputs})"
