"""Exact Lie derivatives and relative degree of scalar functions along a plant, derived once and compiled.

This is the only place Lie derivatives are computed. For a scalar h(x) on the plant x' = f(x) + g(x) u the
relative degree r is the first k with L_g L_f^{k-1} h not identically zero, and (paper eq. 3)

    h^{(r)} = L_f^r h(x) + L_g L_f^{r-1} h(x) u.

:func:`lie_derivatives` returns a :class:`LieDerivatives` holding the symbolic chain and one compiled function that
evaluates the whole chain at a state in a single call (``sympy.lambdify`` with common-subexpression elimination):
one compiled for Python floats (the ``math`` module, for one state at a time) and one for numpy (batches, and the
fallback where the float one cannot answer).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import sympy

from safe_envs.compiled import lambdified
from safe_envs.plant import ControlAffinePlant

__all__ = ["LieDerivatives", "RelativeDegreeError", "lie_derivatives"]


class RelativeDegreeError(ValueError):
    """The input never appears in the derivatives of a function: it has no relative degree on the plant."""


@dataclass(frozen=True)
class LieDerivatives:
    """The Lie-derivative chain of a scalar function h along a plant, up to its relative degree.

    Attributes
    ----------
    expression : sympy.Expr
        h(x).
    relative_degree : int
        r >= 1.
    lie_f : tuple of sympy.Expr
        ``lie_f[k]`` = L_f^k h for k = 0..r (``lie_f[0]`` is h).
    lie_g_lie_f : tuple of sympy.Expr
        The m entries of L_g L_f^{r-1} h, the row that multiplies u in h^{(r)}.
    """

    expression: sympy.Expr
    relative_degree: int
    lie_f: tuple
    lie_g_lie_f: tuple
    _evaluate: Callable = field(repr=False, compare=False)
    _n_inputs: int = field(repr=False, compare=False)
    _evaluate_floats: Callable | None = field(default=None, repr=False, compare=False)
    _floats_are_real: bool = field(default=False, repr=False, compare=False)  # no conversion needed (see below)
    _state_symbols: tuple = field(default=(), repr=False, compare=False)  # the compiled functions' arguments

    # A pickle holds the symbolic chain; the functions are compiled again on loading (a lambdified function does
    # not pickle), once per process for a given chain (safe_envs.compiled.lambdified): the same code, bit for bit.
    def __getstate__(self) -> dict:
        compiled = ("_evaluate", "_evaluate_floats", "_floats_are_real")
        return {name: value for name, value in self.__dict__.items() if name not in compiled}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)  # frozen: set through __dict__, as dataclasses' own unpickling does
        evaluate, evaluate_floats, floats_are_real = _compiled_chain(self._state_symbols,
                                                                     [*self.lie_f, *self.lie_g_lie_f])
        self.__dict__.update(_evaluate=evaluate, _evaluate_floats=evaluate_floats, _floats_are_real=floats_are_real)

    def values(self, x) -> list[float]:
        """The whole chain at one state as a flat list of floats: ``[h, L_f h, ..., L_f^{r-1} h, L_f^r h]`` followed
        by the m entries of ``L_g L_f^{r-1} h``.

        ``x`` is a sequence of n floats (a list is fastest). The chain is evaluated on Python floats (the ``math``
        module: about 20 times cheaper per operation than numpy on scalars). Where that cannot answer (a domain
        error such as sqrt of a negative number, a division by zero, an overflow, a complex power), it is evaluated
        with numpy instead, which returns nan or inf there as the batch does; the caller checks finiteness.
        """
        if self._evaluate_floats is not None:
            try:
                values = self._evaluate_floats(*x)
                return values if self._floats_are_real else list(map(float, values))
            except (ArithmeticError, ValueError, TypeError):
                pass
        with np.errstate(all="ignore"):
            return np.asarray(self._evaluate(*np.asarray(x, dtype=float)), dtype=float).reshape(-1).tolist()

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """Evaluate the chain at the state ``x``.

        Returns
        -------
        eta : ndarray, shape (r,)
            [h, L_f h, ..., L_f^{r-1} h] (paper eqs. 6 and 21).
        lie_f_r : float
            L_f^r h.
        lie_g_lie_f_r1 : ndarray, shape (m,)
            L_g L_f^{r-1} h.
        """
        values = self.values(x.tolist() if isinstance(x, np.ndarray) else x)
        r = self.relative_degree
        return np.array(values[:r]), values[r], np.array(values[r + 1 :])

    def evaluate_batch(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate the chain at N states in one call of the compiled function.

        Parameters
        ----------
        states : ndarray, shape (N, n)
            One state per row.

        Returns
        -------
        eta : ndarray, shape (N, r)
            [h, L_f h, ..., L_f^{r-1} h] at each state (paper eqs. 6 and 21).
        lie_f_r : ndarray, shape (N,)
            L_f^r h.
        lie_g_lie_f_r1 : ndarray, shape (N, m)
            L_g L_f^{r-1} h.

        Notes
        -----
        The function lambdify compiled is fed whole columns: numpy broadcasts it over the batch, except that
        entries constant in x come back as scalars (they are broadcast here). An expression whose numpy translation
        does not broadcast (an entry of the wrong shape, or an error) is evaluated state by state instead, with the
        numbers numpy gives one state at a time (equal to :meth:`__call__`'s to rounding). So are batches of fewer
        than 16 states: each array operation costs about a microsecond whatever its length, against tens of
        nanoseconds on scalars, and the elastic arm's chain has hundreds of them.
        """
        states = np.asarray(states, dtype=float)
        if states.ndim != 2:
            raise ValueError(f"states must have shape (N, n), one state per row; got shape {states.shape}")
        n_batch = states.shape[0]
        broadcasts = False
        if n_batch >= _SMALLEST_BROADCAST_BATCH:
            try:
                with np.errstate(all="ignore"):  # as for one state: non-finite values are the caller's to check
                    values = self._evaluate(*states.T)
                columns = [np.asarray(value, dtype=float) for value in values]
                broadcasts = all(column.shape in ((), (n_batch,)) for column in columns)
            except (TypeError, ValueError):
                pass
        if broadcasts:
            table = np.empty((n_batch, len(columns)))
            for index, column in enumerate(columns):  # a constant entry (a 0-d column) fills its whole column
                table[:, index] = column
        else:
            table = np.array([np.asarray(self._evaluate(*x), dtype=float).reshape(-1) for x in states])
            table = table.reshape(n_batch, self.relative_degree + 1 + self._n_inputs)
        r = self.relative_degree
        return table[:, :r].copy(), table[:, r].copy(), table[:, r + 1 :].copy()


_SMALLEST_BROADCAST_BATCH = 16  # below this many states, evaluating one by one is faster (see evaluate_batch)

# Each (plant, expression) pair is derived once: the wrapper and the controllers on the same plant share it.
_CACHE: "weakref.WeakKeyDictionary[ControlAffinePlant, dict]" = weakref.WeakKeyDictionary()


def lie_derivatives(plant: ControlAffinePlant, expression, name: str = "h") -> LieDerivatives:
    """Derive the Lie-derivative chain of a scalar ``expression`` of the plant's state symbols.

    Parameters
    ----------
    plant : ControlAffinePlant
        The model x' = f(x) + g(x) u.
    expression : sympy.Expr
        A scalar function h(x) of ``plant.state_symbols``.
    name : str
        What to call h in error messages (for example ``"barrier 0"``).

    Raises
    ------
    RelativeDegreeError
        If L_g L_f^{k-1} h vanishes identically for every k <= n (the input never appears), so h has no relative
        degree. For a function with a relative degree, r <= n.
    ValueError
        If ``expression`` is not scalar or depends on symbols that are not states.
    """
    expression = sympy.sympify(expression)
    if isinstance(expression, sympy.MatrixBase):
        if expression.shape != (1, 1):
            raise ValueError(f"{name} must be a scalar expression; got a matrix of shape {expression.shape}")
        expression = expression[0, 0]
    unknown = expression.free_symbols - set(plant.state_symbols)
    if unknown:
        raise ValueError(
            f"{name} may depend only on the state symbols {plant.state_symbols}; it also uses "
            f"{sorted(map(str, unknown))}"
        )
    per_plant = _CACHE.setdefault(plant, {})
    if expression in per_plant:
        return per_plant[expression]

    x = sympy.Matrix(plant.state_symbols)
    lie_f = [expression]
    for order in range(1, plant.n_states + 1):
        gradient = sympy.Matrix([lie_f[-1]]).jacobian(x)
        lie_g_row = gradient * plant.input_matrix
        # No expand or simplify here: on a nonlinear plant they swell the expressions that lambdify's common-
        # subexpression elimination handles well as they are.
        lie_f.append((gradient * plant.drift)[0, 0])
        if not _identically_zero(lie_g_row, plant):
            chain = _compile(plant, expression, tuple(lie_f), tuple(lie_g_row), order)
            per_plant[expression] = chain
            return chain
    raise RelativeDegreeError(
        f"{name} = {expression} has no relative degree on plant {plant.name!r}: the input does not appear in any "
        f"of its first {plant.n_states} time derivatives (L_g L_f^k h = 0 for k < {plant.n_states})"
    )


def _compile(plant, expression, lie_f, lie_g_row, relative_degree) -> LieDerivatives:
    evaluate, evaluate_floats, floats_are_real = _compiled_chain(plant.state_symbols, [*lie_f, *lie_g_row])
    return LieDerivatives(
        expression=expression,
        relative_degree=relative_degree,
        lie_f=lie_f,
        lie_g_lie_f=lie_g_row,
        _evaluate=evaluate,
        _n_inputs=plant.n_inputs,
        _evaluate_floats=evaluate_floats,
        _floats_are_real=floats_are_real,
        _state_symbols=tuple(plant.state_symbols),
    )


def _compiled_chain(state_symbols, outputs) -> tuple[Callable, Callable | None, bool]:
    """The chain's numpy function, its float function (or None) and whether the latter returns floats as they are.

    Compiled through :func:`safe_envs.compiled.lambdified`: once per process for a given chain.
    """
    evaluate = lambdified(state_symbols, outputs)
    # For the float version, constant entries as 17-digit Floats (printed as float literals that round-trip the
    # double): lambdify would print Integer -1 as the int -1.
    float_outputs = [_as_float_literal(entry) for entry in outputs]
    evaluate_floats = _compile_for_floats(state_symbols, float_outputs, evaluate)
    return evaluate, evaluate_floats, evaluate_floats is not None and all(map(_real_on_floats, float_outputs))


def _as_float_literal(entry):
    """A constant entry (1, 1/3, 1.2 pi) as a 17-digit Float; anything else as it is."""
    if entry.is_number:
        value = entry.evalf(17)
        if value.is_Float:
            return value
    return entry


# Functions the math module computes as floats from floats (or raises: a domain error, an overflow).
_REAL_FUNCTIONS = (sympy.sin, sympy.cos, sympy.tan, sympy.exp, sympy.log, sympy.asin, sympy.acos, sympy.atan,
                   sympy.atan2, sympy.sinh, sympy.cosh, sympy.tanh, sympy.Abs)


def _real_on_floats(expression) -> bool:
    """Whether the math translation of ``expression`` returns a Python float whenever its arguments are floats.

    True for sums and products of the states and float constants, integer powers, square roots and the functions
    above. Anything else may return an int (Max(x, 0) at x < 0 gives 0) or a complex number (a negative float to
    a power 1/3), and the chain's values are then converted to float one by one.
    """
    if expression.has(sympy.I):
        return False
    for node in sympy.preorder_traversal(expression):
        # A number inside a sum or product (printed 2 or 1/3) meets a float there: the result is a float. (A whole
        # entry that is a number was made a Float before compiling.)
        if node.is_Symbol or node.is_Number or node.is_NumberSymbol or node.is_Add or node.is_Mul:
            continue
        if node.is_Pow:
            if node.exp.is_Integer or node.exp in (sympy.S.Half, -sympy.S.Half):
                continue
            return False
        if isinstance(node, _REAL_FUNCTIONS):
            continue
        return False
    return True


def _compile_for_floats(state_symbols, outputs, evaluate_numpy, n_probes: int = 4) -> Callable | None:
    """The chain compiled for Python floats (``math``), or None where that translation cannot be trusted.

    lambdify's ``math`` printer has no translation for some functions numpy has, and may print them unresolved; so
    the float version is used only if it agrees with the numpy one (to 1e-9, relative) at every probe state where
    both answer, and answers at one at least.
    """
    try:
        evaluate_floats = lambdified(state_symbols, outputs, modules="math")
    except Exception:  # noqa: BLE001 - any failure to translate means: use numpy
        return None
    rng = np.random.default_rng(1)
    answered = 0
    for _ in range(n_probes):
        state = rng.uniform(-2.0, 2.0, len(state_symbols))
        try:
            floats = np.array([float(value) for value in evaluate_floats(*state.tolist())])
        except (ArithmeticError, ValueError, TypeError):
            continue
        except Exception:  # noqa: BLE001 - a name the math module lacks (NameError), or worse
            return None
        with np.errstate(all="ignore"):
            reference = np.asarray(evaluate_numpy(*state), dtype=float).reshape(-1)
        finite = np.isfinite(reference)
        if not np.array_equal(finite, np.isfinite(floats)) or not np.allclose(
                floats[finite], reference[finite], rtol=1e-9, atol=1e-12):
            return None
        answered += 1
    return evaluate_floats if answered else None


def _identically_zero(row: sympy.Matrix, plant: ControlAffinePlant, n_samples: int = 4) -> bool:
    """Whether every entry of ``row`` is identically zero in the state: a sound test both ways.

    A nonzero value at any sampled state proves the row is not identically zero (cheap, and the usual answer);
    only when all samples vanish is the row simplified symbolically to confirm it, so the relative degree is never
    guessed from samples alone.
    """
    entries = list(row)
    if all(e == 0 for e in entries):  # structurally zero: the usual case below the relative degree
        return True
    rng = np.random.default_rng(0)
    evaluate = sympy.lambdify(plant.state_symbols, entries, modules="numpy")
    for _ in range(n_samples):
        with np.errstate(all="ignore"):
            values = np.asarray(evaluate(*rng.uniform(-2.0, 2.0, plant.n_states)), dtype=float)
        if np.any(np.isfinite(values) & (np.abs(values) > 1e-12)):
            return False
    return all(sympy.simplify(e) == 0 for e in entries)
