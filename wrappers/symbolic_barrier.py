"""A barrier argument that pickles: the sympy expression a user's barrier callable returned, callable again.

The filters take barriers as callables of the state vector (``lambda x: 1.0 - x[0]``) and keep only the sympy
expression each returns. Gymnasium's ``RecordConstructorArgs`` records the arguments themselves, though, and a
lambda does not pickle; :func:`recorded_barriers` is what the wrappers record instead, so that a filtered
environment pickles whatever its barriers were written as, and a spec rebuilt from the record builds the same ECBFs.
"""

from __future__ import annotations

import sympy

__all__ = ["SymbolicBarrier", "recorded_barriers"]


class SymbolicBarrier:
    """The barrier B(x) = ``expression``, as a callable of the state vector like the ones the filters take.

    Parameters
    ----------
    expression : sympy.Expr
        B in terms of ``state_symbols``.
    state_symbols : sequence of sympy.Symbol
        The state variables the expression is written in, in the order of the state vector.

    Examples
    --------
    >>> x1, x2 = sympy.symbols("x1 x2", real=True)
    >>> SymbolicBarrier(1 - x1**2, (x1, x2))(sympy.Matrix([x1, x2]))
    1 - x1**2
    """

    def __init__(self, expression, state_symbols):
        self.expression = sympy.sympify(expression)
        self.state_symbols = tuple(state_symbols)

    def __call__(self, x):
        # The filters call it with the plant's own state symbols: the mapping is then the identity and the
        # expression comes back as it was recorded.
        return self.expression.xreplace(dict(zip(self.state_symbols, x)))

    def __eq__(self, other):
        return (isinstance(other, SymbolicBarrier) and self.expression == other.expression
                and self.state_symbols == other.state_symbols)

    def __hash__(self):
        return hash((self.expression, self.state_symbols))

    def __repr__(self) -> str:
        return f"SymbolicBarrier({self.expression})"


def recorded_barriers(barrier, certificates):
    """The ``barrier`` argument with each callable replaced by the :class:`SymbolicBarrier` of the ECBF built from
    it (``certificates[i]`` from entry ``i``, as :func:`wrappers.build_barriers` builds them); ``None`` entries, the
    environment's own barrier, stay ``None``. The argument's form (one entry or a list) is kept."""
    entries = barrier if isinstance(barrier, (list, tuple)) else [barrier]
    recorded = [None if entry is None else SymbolicBarrier(certificate.barrier, certificate.plant.state_symbols)
                for entry, certificate in zip(entries, certificates)]
    return recorded if isinstance(barrier, (list, tuple)) else recorded[0]
