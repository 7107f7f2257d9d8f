"""Exact Lie derivatives and relative degree of scalar functions along a plant, derived once and compiled.

This is the only place Lie derivatives are computed. For a scalar h(x) on the plant x' = f(x) + g(x) u the
relative degree r is the first k with L_g L_f^{k-1} h not identically zero, and (paper eq. 3)

    h^{(r)} = L_f^r h(x) + L_g L_f^{r-1} h(x) u.

:func:`lie_derivatives` returns a :class:`LieDerivatives` holding the symbolic chain and one compiled function that
evaluates the whole chain at a state in a single call (``sympy.lambdify`` with common-subexpression elimination).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import sympy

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
        values = self._evaluate(*x)
        r = self.relative_degree
        eta = np.array(values[:r], dtype=float)
        return eta, float(values[r]), np.array(values[r + 1 :], dtype=float).reshape(self._n_inputs)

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
        same numbers as :meth:`__call__`. So are batches of fewer than 16 states: each array operation costs about
        a microsecond whatever its length, against tens of nanoseconds on scalars, and the elastic arm's chain has
        hundreds of them.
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
            table = np.stack([np.broadcast_to(column, (n_batch,)) for column in columns], axis=1)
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
            f"{name} may depend only on the state symbols {plant.state_symbols}; it also uses {sorted(map(str, unknown))}"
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
    outputs = [*lie_f, *lie_g_row]
    evaluate = sympy.lambdify(plant.state_symbols, outputs, modules="numpy", cse=True)
    return LieDerivatives(
        expression=expression,
        relative_degree=relative_degree,
        lie_f=lie_f,
        lie_g_lie_f=lie_g_row,
        _evaluate=evaluate,
        _n_inputs=plant.n_inputs,
    )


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
