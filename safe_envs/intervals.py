"""Interval arithmetic on sympy expressions: sound enclosures of a function's values over boxes.

:func:`interval_function` turns expressions into a function of boxes [lo, hi] (one per symbol, vectorised over a
batch of boxes) that returns, for each expression, an interval containing every value it takes on the box. Each
operation rounds outward by one ulp after numpy's float arithmetic (two for the libm functions, which are accurate
to within an ulp), so the enclosure holds in floating point as well. A backup builder uses it to bound a closed
loop's derivatives over a set (:mod:`safe_envs.linearised_backup`), where samples alone would prove nothing.

Supported: numbers, symbols, ``+``, ``*``, powers (integer exponents; other real exponents of positive bases),
``sin``, ``cos``, ``exp``, ``log``, ``tanh``, ``atan``, ``sqrt``, ``Abs``, ``Min``, ``Max``, and the derivatives sympy
gives the last three, ``Heaviside`` and ``DiracDelta`` (unbounded where its argument can be 0). Anything else raises
:class:`UnsupportedExpressionError`. An interval that an operation cannot bound (a division by an interval
containing 0, the log of one reaching 0) comes out as (-inf, inf), which every check reads as "not proven".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import sympy

__all__ = ["UnsupportedExpressionError", "interval_function"]

_TWO_PI = 2.0 * math.pi


class UnsupportedExpressionError(ValueError):
    """An expression holds an operation the interval evaluator cannot bound."""


def _down(v, ulps: int = 1):
    for _ in range(ulps):
        v = np.nextafter(v, -np.inf)
    return v


def _up(v, ulps: int = 1):
    for _ in range(ulps):
        v = np.nextafter(v, np.inf)
    return v


def _number(value, shape):
    """A constant as an interval: exact where the float is, else widened by an ulp each way."""
    as_float = float(value)
    exact = sympy.Rational(value) == sympy.Rational(as_float) if value.is_Rational else False
    lo, hi = (as_float, as_float) if exact else (_down(as_float), _up(as_float))
    return np.full(shape, lo), np.full(shape, hi)


def _mul(a, b):
    products = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    with np.errstate(invalid="ignore"):  # 0 * inf: the nan is replaced by the unbounded interval below
        lo, hi = np.minimum.reduce(products), np.maximum.reduce(products)
    bad = np.isnan(lo) | np.isnan(hi)
    return np.where(bad, -np.inf, _down(lo)), np.where(bad, np.inf, _up(hi))


def _reciprocal(a):
    lo, hi = a
    spans_zero = (lo <= 0) & (hi >= 0)
    with np.errstate(divide="ignore"):
        new_lo, new_hi = _down(1.0 / hi), _up(1.0 / lo)
    return np.where(spans_zero, -np.inf, new_lo), np.where(spans_zero, np.inf, new_hi)


def _integer_power(a, k: int):
    lo, hi = a
    if k == 0:
        return np.ones_like(lo), np.ones_like(hi)
    if k < 0:
        return _reciprocal(_integer_power(a, -k))
    if k % 2:  # odd: increasing
        return _down(lo**k, 2), _up(hi**k, 2)
    low_abs = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    high_abs = np.maximum(np.abs(lo), np.abs(hi))
    return np.maximum(0.0, _down(low_abs**k, 2)), _up(high_abs**k, 2)


def _increasing(function, a, domain_low=-np.inf):
    lo, hi = a
    outside = lo < domain_low
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        new_lo, new_hi = _down(function(np.where(outside, domain_low, lo)), 2), _up(function(hi), 2)
    return np.where(outside, -np.inf, new_lo), np.where(outside | np.isnan(new_hi), np.inf, new_hi)


def _sin(a):
    """sin over [lo, hi]: the ends' values, and +-1 where the interval holds a crest or a trough."""
    lo, hi = a
    wide = ~(hi - lo < _TWO_PI) | ~np.isfinite(lo) | ~np.isfinite(hi)
    lo_safe, hi_safe = np.where(wide, 0.0, lo), np.where(wide, 0.0, hi)
    ends = np.sin(lo_safe), np.sin(hi_safe)
    low, high = _down(np.minimum(*ends), 2), _up(np.maximum(*ends), 2)
    # A crest pi/2 + 2 pi k or trough -pi/2 + 2 pi k in the interval (widened a little against pi's rounding).
    slack = 1e-9 * (1.0 + np.abs(lo_safe) + np.abs(hi_safe))
    for centre, value in ((0.5 * math.pi, 1.0), (-0.5 * math.pi, -1.0)):
        k = np.ceil((lo_safe - slack - centre) / _TWO_PI)
        inside = centre + _TWO_PI * k <= hi_safe + slack
        if value > 0:
            high = np.where(inside, 1.0, high)
        else:
            low = np.where(inside, -1.0, low)
    return np.where(wide, -1.0, np.maximum(low, -1.0)), np.where(wide, 1.0, np.minimum(high, 1.0))


def _cos(a):
    half_pi = (_down(0.5 * math.pi), _up(0.5 * math.pi))
    return _sin((_down(a[0] + half_pi[0]), _up(a[1] + half_pi[1])))


def _abs(a):
    lo, hi = a
    spans = (lo <= 0) & (hi >= 0)
    low = np.where(spans, 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return low, np.maximum(np.abs(lo), np.abs(hi))


#: The one-argument functions, by sympy head.
_FUNCTIONS: dict[type, Callable] = {
    sympy.sin: _sin, sympy.cos: _cos, sympy.Abs: _abs,
    sympy.exp: lambda a: _increasing(np.exp, a),
    sympy.log: lambda a: _increasing(np.log, a, 0.0),
    sympy.tanh: lambda a: _increasing(np.tanh, a),
    sympy.atan: lambda a: _increasing(np.arctan, a),
}


def _evaluate(expression, values: dict, shape):
    if expression in values:
        return values[expression]
    if expression.is_Number:
        if not expression.is_finite:
            raise UnsupportedExpressionError(f"the interval evaluator needs finite constants; got {expression}")
        return _number(expression, shape)
    if expression is sympy.pi:
        return np.full(shape, _down(math.pi)), np.full(shape, _up(math.pi))
    if expression is sympy.E:
        return np.full(shape, _down(math.e)), np.full(shape, _up(math.e))
    args = [_evaluate(arg, values, shape) for arg in expression.args]
    if expression.is_Add:
        lo = args[0][0].copy()
        hi = args[0][1].copy()
        for a in args[1:]:
            lo, hi = _down(lo + a[0]), _up(hi + a[1])
        return lo, hi
    if expression.is_Mul:
        out = args[0]
        for a in args[1:]:
            out = _mul(out, a)
        return out
    if expression.is_Pow:
        base, exponent = expression.args
        if exponent.is_Integer:
            return _integer_power(args[0], int(exponent))
        if exponent == sympy.Rational(1, 2):
            return _increasing(np.sqrt, args[0], 0.0)
        if exponent.is_Number:
            k = float(exponent)
            log = _increasing(np.log, args[0], 0.0)
            return _increasing(np.exp, _mul(log, (np.full(shape, k), np.full(shape, k))))
        return _increasing(np.exp, _mul(args[1], _increasing(np.log, args[0], 0.0)))
    head = type(expression)
    if head is sympy.Heaviside:  # the derivative of Min, Max and Abs: 0 below, 1 above, anything in [0, 1] at 0
        lo, hi = args[0]
        return np.where(lo > 0, 1.0, 0.0), np.where(hi < 0, 0.0, 1.0)
    if head is sympy.DiracDelta:  # their second derivative: 0 away from the kink, unbounded on it
        lo, hi = args[0]
        if len(expression.args) > 1:
            raise UnsupportedExpressionError(f"the interval evaluator bounds DiracDelta itself, not its derivatives "
                                             f"(in {expression})")
        on = (lo <= 0) & (hi >= 0)
        return np.where(on, -np.inf, 0.0), np.where(on, np.inf, 0.0)
    if head in _FUNCTIONS:
        return _FUNCTIONS[head](args[0])
    if head in (sympy.Min, sympy.Max):
        pick = np.minimum if head is sympy.Min else np.maximum
        return pick.reduce([a[0] for a in args]), pick.reduce([a[1] for a in args])
    raise UnsupportedExpressionError(f"the interval evaluator cannot bound {head.__name__} (in {expression}); "
                                     "supported: + * ** sin cos exp log tanh atan sqrt Abs Min Max Heaviside "
                                     "DiracDelta")


# ---- one box at a time: the same operations on Python floats, in generated straight-line code -----------------
# A single box is the common call (a proof's box, a tube's period); numpy's per-call overhead on one-element arrays
# was most of its cost. Every operation below rounds as its numpy twin above does.

_INF = math.inf


def _s_down(v, ulps=1):
    for _ in range(ulps):
        v = math.nextafter(v, -_INF)
    return v


def _s_up(v, ulps=1):
    for _ in range(ulps):
        v = math.nextafter(v, _INF)
    return v


_nextafter = math.nextafter


def _s_add(al, ah, bl, bh):
    return _nextafter(al + bl, -_INF), _nextafter(ah + bh, _INF)


def _s_mul(al, ah, bl, bh):
    if al == ah and bl == bh:  # two numbers: one product
        p = al * bl
        return (_nextafter(p, -_INF), _nextafter(p, _INF)) if p == p else (-_INF, _INF)
    p0, p1, p2, p3 = al * bl, al * bh, ah * bl, ah * bh
    if p0 != p0 or p1 != p1 or p2 != p2 or p3 != p3:  # 0 * inf
        return -_INF, _INF
    return _nextafter(min(p0, p1, p2, p3), -_INF), _nextafter(max(p0, p1, p2, p3), _INF)


def _s_reciprocal(lo, hi):
    if lo <= 0 <= hi:
        return -_INF, _INF
    return _s_down(1.0 / hi), _s_up(1.0 / lo)


def _s_power(lo, hi, k):
    if k == 0:
        return 1.0, 1.0
    if k < 0:
        return _s_reciprocal(*_s_power(lo, hi, -k))
    try:
        if k % 2:
            return _s_down(lo**k, 2), _s_up(hi**k, 2)
        low_abs = 0.0 if lo <= 0 <= hi else min(abs(lo), abs(hi))
        return max(0.0, _s_down(low_abs**k, 2)), _s_up(max(abs(lo), abs(hi)) ** k, 2)
    except OverflowError:
        return -_INF, _INF


def _s_increasing(function, lo, hi, domain_low=-_INF):
    if lo < domain_low or lo != lo or hi != hi:
        return -_INF, _INF
    try:
        new_lo = -_INF if lo == 0.0 and function is math.log else _s_down(function(lo), 2)
        new_hi = _s_up(function(hi), 2)
    except (OverflowError, ValueError):  # exp of a large number, log of 0 by rounding: unbounded
        return -_INF, _INF
    return new_lo, new_hi


def _s_sin(lo, hi):
    if not (hi - lo < _TWO_PI) or not (math.isfinite(lo) and math.isfinite(hi)):
        return -1.0, 1.0
    a, b = math.sin(lo), math.sin(hi)
    low, high = _s_down(min(a, b), 2), _s_up(max(a, b), 2)
    slack = 1e-9 * (1.0 + abs(lo) + abs(hi))
    if 0.5 * math.pi + _TWO_PI * math.ceil((lo - slack - 0.5 * math.pi) / _TWO_PI) <= hi + slack:
        high = 1.0
    if -0.5 * math.pi + _TWO_PI * math.ceil((lo - slack + 0.5 * math.pi) / _TWO_PI) <= hi + slack:
        low = -1.0
    return max(low, -1.0), min(high, 1.0)


def _s_cos(lo, hi):
    return _s_sin(_s_down(lo + _s_down(0.5 * math.pi)), _s_up(hi + _s_up(0.5 * math.pi)))


def _s_abs(lo, hi):
    return (0.0 if lo <= 0 <= hi else min(abs(lo), abs(hi))), max(abs(lo), abs(hi))


def _s_heaviside(lo, hi):
    return (1.0 if lo > 0 else 0.0), (0.0 if hi < 0 else 1.0)


def _s_dirac(lo, hi):
    return (-_INF, _INF) if lo <= 0 <= hi else (0.0, 0.0)


_S_INCREASING = {sympy.exp: ("math.exp", "-_INF"), sympy.log: ("math.log", "0.0"),
                 sympy.tanh: ("math.tanh", "-_INF"), sympy.atan: ("math.atan", "-_INF")}
_S_FUNCTIONS = {sympy.sin: "_s_sin", sympy.cos: "_s_cos", sympy.Abs: "_s_abs", sympy.Heaviside: "_s_heaviside",
                sympy.DiracDelta: "_s_dirac"}


def _scalar_source(replacements, reduced, symbols) -> str:
    """Straight-line Python enclosing ``reduced`` (after the cse ``replacements``) over one box, the same
    operations as :func:`_evaluate`; raises UnsupportedExpressionError for what that refuses."""
    names: dict = {s: (f"l{i}", f"h{i}") for i, s in enumerate(symbols)}
    lines: list[str] = []
    count = [0]

    def fresh():
        count[0] += 1
        return f"a{count[0]}", f"b{count[0]}"

    def emit(expression):
        if expression in names:
            return names[expression]
        if expression.is_Number:
            if not expression.is_finite:
                raise UnsupportedExpressionError(f"the interval evaluator needs finite constants; got {expression}")
            lo, hi = _number(expression, ())
            out = fresh()
            lines.append(f"{out[0]}, {out[1]} = {float(lo)!r}, {float(hi)!r}")
        elif expression is sympy.pi or expression is sympy.E:
            value = math.pi if expression is sympy.pi else math.e
            out = fresh()
            lines.append(f"{out[0]}, {out[1]} = {_s_down(value)!r}, {_s_up(value)!r}")
        else:
            args = [emit(arg) for arg in expression.args]
            out = fresh()
            head = type(expression)
            target = f"{out[0]}, {out[1]}"
            if expression.is_Add or expression.is_Mul:
                op = "_s_add" if expression.is_Add else "_s_mul"
                current = args[0]
                for a in args[1:-1]:
                    step = fresh()
                    lines.append(f"{step[0]}, {step[1]} = {op}({current[0]}, {current[1]}, {a[0]}, {a[1]})")
                    current = step
                if len(args) == 1:
                    lines.append(f"{target} = {current[0]}, {current[1]}")
                else:
                    lines.append(f"{target} = {op}({current[0]}, {current[1]}, {args[-1][0]}, {args[-1][1]})")
            elif expression.is_Pow:
                base, exponent = expression.args
                a = args[0]
                if exponent.is_Integer:
                    lines.append(f"{target} = _s_power({a[0]}, {a[1]}, {int(exponent)})")
                elif exponent == sympy.Rational(1, 2):
                    lines.append(f"{target} = _s_increasing(math.sqrt, {a[0]}, {a[1]}, 0.0)")
                else:
                    log = fresh()
                    lines.append(f"{log[0]}, {log[1]} = _s_increasing(math.log, {a[0]}, {a[1]}, 0.0)")
                    if exponent.is_Number:
                        k = float(exponent)
                        lines.append(f"{log[0]}, {log[1]} = _s_mul({log[0]}, {log[1]}, {k!r}, {k!r})")
                    else:
                        e = args[1]
                        lines.append(f"{log[0]}, {log[1]} = _s_mul({e[0]}, {e[1]}, {log[0]}, {log[1]})")
                    lines.append(f"{target} = _s_increasing(math.exp, {log[0]}, {log[1]})")
            elif head is sympy.DiracDelta and len(expression.args) > 1:
                raise UnsupportedExpressionError(f"the interval evaluator bounds DiracDelta itself, not its "
                                                 f"derivatives (in {expression})")
            elif head in _S_FUNCTIONS:
                lines.append(f"{target} = {_S_FUNCTIONS[head]}({args[0][0]}, {args[0][1]})")
            elif head in _S_INCREASING:
                function, domain = _S_INCREASING[head]
                lines.append(f"{target} = _s_increasing({function}, {args[0][0]}, {args[0][1]}, {domain})")
            elif head in (sympy.Min, sympy.Max):
                pick = "min" if head is sympy.Min else "max"
                lines.append(f"{target} = {pick}({', '.join(a[0] for a in args)}), "
                             f"{pick}({', '.join(a[1] for a in args)})")
            else:
                raise UnsupportedExpressionError(
                    f"the interval evaluator cannot bound {head.__name__} (in {expression}); supported: + * ** sin "
                    "cos exp log tanh atan sqrt Abs Min Max Heaviside DiracDelta")
        names[expression] = out
        return out

    for symbol, value in replacements:
        names[symbol] = emit(value)
    outputs = [emit(e) for e in reduced]
    arguments = ", ".join(f"l{i}, h{i}" for i in range(len(symbols)))
    body = "\n".join("    " + line for line in lines) or "    pass"
    return (f"def enclose_one({arguments}):\n{body}\n"
            f"    return [{', '.join(o[0] for o in outputs)}], [{', '.join(o[1] for o in outputs)}]\n")


def interval_function(expressions: Sequence, symbols: Sequence[sympy.Symbol]):
    """A function ``(lo, hi) -> (out_lo, out_hi)`` enclosing ``expressions`` over boxes.

    ``lo`` and ``hi`` have shape (len(symbols),) or (len(symbols), batch): each column a box. The outputs have
    shape (len(expressions),) or (len(expressions), batch): for every point of each box, every expression's value
    lies in [out_lo, out_hi]. Common subexpressions are shared (sympy.cse), which also tightens the enclosure
    where a subexpression repeats.

    Raises
    ------
    UnsupportedExpressionError
        If an expression holds an operation outside the supported list, or a symbol not in ``symbols``.
    """
    symbols = tuple(symbols)
    expressions = [sympy.sympify(e) for e in expressions]
    for e in expressions:
        extra = e.free_symbols - set(symbols)
        if extra:
            raise UnsupportedExpressionError(f"expression {e} has symbols {sorted(map(str, extra))} that are not "
                                             f"among the box's {[str(s) for s in symbols]}")
    replacements, reduced = sympy.cse(expressions, symbols=sympy.numbered_symbols("_iv"))
    namespace = {name: value for name, value in globals().items() if name.startswith("_s_") or name == "_INF"}
    namespace["math"] = math
    exec(_scalar_source(replacements, reduced, symbols), namespace)  # noqa: S102 - our own generated code
    enclose_one = namespace["enclose_one"]

    def enclose(lo, hi):
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if lo.shape != hi.shape or lo.shape[:1] != (len(symbols),):
            raise ValueError(f"lo and hi must have shape ({len(symbols)},) or ({len(symbols)}, batch); got "
                             f"{lo.shape} and {hi.shape}")
        if np.any(lo > hi):
            raise ValueError("every box needs lo <= hi")
        if lo.ndim == 1:
            arguments = [v for pair in zip(lo.tolist(), hi.tolist()) for v in pair]
            out_lo, out_hi = enclose_one(*arguments)
            return np.array(out_lo, dtype=float), np.array(out_hi, dtype=float)
        shape = lo.shape[1:]
        values = {s: (lo[i], hi[i]) for i, s in enumerate(symbols)}
        for symbol, value in replacements:
            values[symbol] = _evaluate(value, values, shape)
        out = [_evaluate(e, values, shape) for e in reduced]
        return (np.array([np.broadcast_to(o[0], shape) for o in out]),
                np.array([np.broadcast_to(o[1], shape) for o in out]))

    return enclose
