"""Compiled numeric functions of symbolic expressions, one per symbolic definition in each process.

:func:`lambdified` is :func:`sympy.lambdify` with common-subexpression elimination behind a per-process cache keyed
by the arguments, the expression and the target module. Plants and Lie-derivative chains compile through it, so
that an object unpickled (in a worker process, a Ray task, a copy) recompiles nothing its process has compiled
already, and environments built N times from one definition compile once.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence

import sympy

__all__ = ["lambdified"]

# Bounded, so that a sweep over many model parameters does not keep every compiled model alive; an entry is a few
# kilobytes of generated code, and a process rarely holds more than a handful of definitions at once.
_MAX_ENTRIES = 256
_FUNCTIONS: OrderedDict = OrderedDict()


def _frozen(expression):
    """A hashable stand-in for ``expression`` that is equal exactly when the expressions are (lists, tuples and
    matrices become tuples; the matrix's shape is kept, so that a 2 x 1 and a 1 x 2 matrix differ)."""
    if isinstance(expression, sympy.MatrixBase):
        return ("matrix", expression.shape, tuple(expression))
    if isinstance(expression, (list, tuple)):
        return (type(expression).__name__, tuple(map(_frozen, expression)))
    return expression


def lambdified(arguments: Sequence[sympy.Symbol], expression, modules: str = "numpy") -> Callable:
    """``sympy.lambdify(arguments, expression, modules=modules, cse=True)``, compiled once per process.

    Parameters
    ----------
    arguments : sequence of sympy.Symbol
        The compiled function's positional arguments, in order.
    expression : sympy.Expr, list, tuple or sympy.Matrix
        What it returns (a list gives a list, as with lambdify).
    modules : {"numpy", "math"}
        The module the function computes with.

    Notes
    -----
    The key compares expressions structurally (sympy's ``==``: ``1`` and ``1.0`` differ, as their code does), so
    two equal definitions share one function. The functions are pure: sharing them changes no result.
    """
    key = (tuple(arguments), _frozen(expression), modules)
    function = _FUNCTIONS.get(key)
    if function is None:
        function = sympy.lambdify(arguments, expression, modules=modules, cse=True)
        _FUNCTIONS[key] = function
        if len(_FUNCTIONS) > _MAX_ENTRIES:
            _FUNCTIONS.popitem(last=False)
    else:
        _FUNCTIONS.move_to_end(key)
    return function
