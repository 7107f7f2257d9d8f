"""Exponential control barrier functions (paper Sec. III): barrier + poles -> K_b -> the QP row a(x) u >= b(x).

For a barrier B(x) of relative degree r_b, eta_b = [B, L_f B, ..., L_f^{r_b-1} B] (eq. 21) obeys the chain of
integrators eta_b' = F_b eta_b + G_b mu_b (eq. 34-35) with mu_b = B^{(r_b)} = L_f^{r_b} B + L_g L_f^{r_b-1} B u
(eq. 32-33). Pole placement gives K_b with eig(F_b - G_b K_b) = poles, and the ECBF condition (eq. 36, 38)

    L_f^{r_b} B(x) + L_g L_f^{r_b-1} B(x) u >= -K_b eta_b(x)

is one linear inequality on u. It keeps B(x) >= 0 when the initial state satisfies Corollary 2: every output
y_i = (d/dt + p_i) y_{i-1}, y_0 = B, i = 1..r_b-1, is >= 0 at x0, with p_i = -poles[i-1] (eqs. 39-41).
"""

from __future__ import annotations

import operator
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from safe_envs.plant import ControlAffinePlant
from wrappers.caller import user_stacklevel
from wrappers.lie_derivatives import LieDerivatives, lie_derivatives

__all__ = ["BarrierRows", "Corollary2Warning", "ExponentialCBF", "chain_of_integrators", "validated_poles"]


class Corollary2Warning(UserWarning):
    """An initial state fails Corollary 2 for the chosen poles: safety is no longer guaranteed from it."""


def chain_of_integrators(order: int) -> tuple[np.ndarray, np.ndarray]:
    """The matrices (F, G) of an order-``order`` chain of integrators (paper eqs. 8 and 35)."""
    f = np.eye(order, k=1)
    g = np.zeros((order, 1))
    g[-1, 0] = 1.0
    return f, g


def validated_poles(poles, relative_degree: int, name: str = "barrier") -> np.ndarray:
    """The poles as a float array, or a ValueError that says what was expected.

    Poles must be real, finite and strictly negative, one per derivative of the barrier.
    """
    try:
        array = np.asarray(poles)
    except (TypeError, ValueError) as error:
        raise ValueError(f"poles for {name} must be a sequence of {relative_degree} real numbers; got "
                         f"{poles!r}") from error
    if array.ndim != 1 or array.shape[0] != relative_degree:
        raise ValueError(
            f"poles for {name} must have {relative_degree} entries, one per derivative of the barrier "
            f"(its relative degree); got {array.size if array.ndim else 'a scalar'}"
        )
    if np.iscomplexobj(array):
        if np.any(np.abs(np.imag(array)) > 0):
            raise ValueError(f"poles for {name} must be real (Theorem 2 needs real eigenvalues); got {array}")
        array = np.real(array)
    array = array.astype(float)
    if not np.all(np.isfinite(array)) or np.any(array >= 0):
        raise ValueError(f"poles for {name} must be finite and strictly negative; got {array}")
    return array


@dataclass(frozen=True)
class BarrierRow:
    """The ECBF inequality at one state, ``a @ u >= b``, and the terms it was built from."""

    a: np.ndarray  # L_g L_f^{r_b-1} B(x), shape (m,)
    b: float  # -L_f^{r_b} B(x) - K_b eta_b(x)
    eta: np.ndarray  # eta_b(x), shape (r_b,)


@dataclass(frozen=True)
class BarrierRows:
    """The ECBF inequality at N states, ``a[k] @ u_k >= b[k]`` for state k (eq. 38 with eq. 32, batched)."""

    a: np.ndarray  # L_g L_f^{r_b-1} B(x_k), shape (N, m)
    b: np.ndarray  # -L_f^{r_b} B(x_k) - K_b eta_b(x_k), shape (N,)
    eta: np.ndarray  # eta_b(x_k), shape (N, r_b)


class ExponentialCBF:
    """An exponential CBF on a plant, designed by pole placement (paper eqs. 36-38, Theorem 2).

    Parameters
    ----------
    plant : ControlAffinePlant
        The model whose state the barrier is a function of.
    barrier : sympy.Expr
        B(x), with safe set B(x) >= 0. Its relative degree r_b is derived symbolically.
    poles : sequence of float
        The r_b closed-loop poles p_b of eta_b (real, strictly negative). The order matters for Corollary 2:
        ``poles[i-1] = -p_i`` in y_i = (d/dt + p_i) y_{i-1}.
    name : str
        Used in messages.
    margin : float
        Tighten the barrier to B(x) - margin (in B's units, >= 0). The ECBF is a continuous-time condition enforced
        at the control instants only; a small margin absorbs what the held input does between them.

    Attributes
    ----------
    gains : ndarray, shape (r_b,)
        K_b, from ``control.place`` (``control.acker`` when poles repeat, which ``place`` does not allow for one
        input); eig(F_b - G_b K_b) = poles. Where they differ from the exact coefficients of prod(s - p_i) by more
        than 1e-9 (relative; from r_b of about 8), the exact coefficients.
    """

    def __init__(
        self, plant: ControlAffinePlant, barrier, poles: Sequence[float], name: str = "barrier", margin: float = 0.0
    ):
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin for {name} must be a non-negative finite number; got {margin!r}")
        self.plant = plant
        self.name = name
        self.margin = float(margin)
        self.lie: LieDerivatives = lie_derivatives(plant, barrier, name=name)
        self.poles = validated_poles(poles, self.relative_degree, name=name)
        # python-control (and matplotlib behind it) costs about a second to import: only placing gains needs it,
        # so that importing wrappers, or unpickling a filter whose gains are already placed, stays light.
        import control

        f_b, g_b = chain_of_integrators(self.relative_degree)
        repeated = len(np.unique(np.round(self.poles, 12))) < len(self.poles)
        place = control.acker if repeated else control.place
        self.gains = np.asarray(place(f_b, g_b, self.poles), dtype=float).reshape(self.relative_degree)
        # For a chain of integrators the exact gains are the characteristic polynomial's coefficients. place drifts
        # from them as r_b grows (1e-10 at r_b = 6, 3e-5 at 12, 3e-2 at 16: benchmarks/growth.py); past a
        # relative 1e-9 the exact ones are used, so high-relative-degree barriers get the poles they ask for.
        exact = np.poly(self.poles)[1:][::-1].real
        if not np.allclose(self.gains, exact, rtol=1e-9, atol=0.0):
            self.gains = exact
        self.gains.flags.writeable = False  # row_values works from this copy on floats: the two must not part
        self._first_gain, *self._other_gains = self.gains.tolist()
        # The coefficients of the outputs y_i in eta_b: y_0 = B = e_1 . eta_b; y_i = shift(y_{i-1}) + p_i y_{i-1}
        # (eq. 41), since d/dt L_f^k B = L_f^{k+1} B for k < r_b - 1.
        coefficients = np.zeros((self.relative_degree, self.relative_degree))
        coefficients[0, 0] = 1.0
        for i in range(1, self.relative_degree):
            coefficients[i, 1:] = coefficients[i - 1, :-1]
            coefficients[i] += -self.poles[i - 1] * coefficients[i - 1]
        self._output_coefficients = coefficients

    @property
    def barrier(self):
        """The symbolic barrier B(x)."""
        return self.lie.expression

    @property
    def relative_degree(self) -> int:
        """r_b, the relative degree of the barrier."""
        return self.lie.relative_degree

    def row(self, x: np.ndarray) -> BarrierRow:
        """The ECBF condition at state ``x`` as ``a @ u >= b`` (eq. 38 with eq. 32)."""
        a, b, values = self.row_values(x.tolist() if isinstance(x, np.ndarray) else x)
        return BarrierRow(a=np.array(a), b=b, eta=np.array(values[: self.relative_degree]))

    def row_values(self, x: list) -> tuple[list, float, list]:
        """:meth:`row` on Python floats, for callers on the hot path: ``(a, b, chain)``.

        ``x`` is the state as a list of n floats; ``a`` is a list of m floats, ``b`` a float and ``chain`` the
        whole Lie-derivative chain of :meth:`LieDerivatives.values` (``chain[0]`` is B(x), untightened).
        """
        values = self.lie.values(x)
        r = self.relative_degree
        # -K_b eta_b of the tightened barrier: eta_b's first entry is B - margin, the others are unchanged.
        feedback = self._first_gain * (values[0] - self.margin) + sum(map(operator.mul, self._other_gains, values[1:r]))
        return values[r + 1 :], -values[r] - feedback, values

    def rows(self, states: np.ndarray) -> BarrierRows:
        """The ECBF condition at each of N states (rows of ``states``, shape (N, n)); row k equals ``row(states[k])``.

        One call of the compiled Lie derivatives for the whole batch (see :meth:`LieDerivatives.evaluate_batch`).
        """
        eta, lie_f_r, lie_g_lie_f = self.lie.evaluate_batch(states)
        tightened = eta.copy()
        tightened[:, 0] -= self.margin
        return BarrierRows(a=lie_g_lie_f, b=-lie_f_r - tightened @ self.gains, eta=eta)

    def outputs(self, x: np.ndarray) -> np.ndarray:
        """The outputs y_0 .. y_{r_b-1} of eq. (39) at ``x`` (of the tightened barrier); Corollary 2 asks them all
        to be >= 0.

        y_{r_b} >= 0 is the ECBF row itself (Remark 6), which the QP enforces.
        """
        eta, _, _ = self.lie(x)
        return self._output_coefficients @ self._tightened(eta)

    def _tightened(self, eta: np.ndarray) -> np.ndarray:
        """eta_b of the tightened barrier B - margin (only its first entry changes)."""
        tightened = eta.copy()
        tightened[0] -= self.margin
        return tightened

    def corollary2_failures(self, x0: np.ndarray, tolerance: float = 1e-9) -> list[int]:
        """Indices i with y_i(x0) < 0 (below ``-tolerance``): empty when Corollary 2 holds at ``x0``."""
        return [int(i) for i in np.flatnonzero(self.outputs(x0) < -tolerance)]

    def check_initial_state(self, x0: np.ndarray, on_failure: str = "warn") -> bool:
        """Check Corollary 2 at ``x0``; warn (``"warn"``), raise ``ValueError`` (``"raise"``) or stay silent.

        Returns True when it holds.
        """
        if on_failure not in ("warn", "raise", "ignore"):
            raise ValueError(f"on_failure must be 'warn', 'raise' or 'ignore'; got {on_failure!r}")
        failures = self.corollary2_failures(x0)
        if not failures:
            return True
        y = self.outputs(x0)
        listed = ", ".join(f"y_{i} = {y[i]:.4g}" for i in failures)
        message = (
            f"the initial state fails Corollary 2 for {self.name} with poles {self.poles.tolist()}: {listed} < 0, "
            "so the ECBF no longer guarantees B(x(t)) >= 0 from it; choose faster (more negative) poles"
        )
        if on_failure == "raise":
            raise ValueError(message)
        if on_failure == "warn":
            warnings.warn(message, Corollary2Warning, stacklevel=user_stacklevel())
        return False
