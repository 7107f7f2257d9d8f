"""The one quadratic program behind the safety filter and the paper's controllers; the only code that calls piqp.

Decision variables: the input u (m) and one slack d_j per relaxed row. The problem, in physical units,

    minimise    || M u - v ||^2 + sum_j w_j d_j^2
    subject to  A_hard u        >= b_hard        (ECBF rows, eq. 36: never relaxed while feasible)
                A_soft u + d    >= b_soft        (CLF rows, eq. 13 / 42: relaxed by the slack d)
                u_min <= u <= u_max              (action bounds)

covers the three users: the wrapper (M = I, v = u_nominal, hard rows only: the minimally invasive projection), the
CLF-QP (M = L_g L_f^{r-1} y, v = -L_f^r y so that M u - v = mu, eq. 4, one soft row) and the ECBF-CLF-QP (both,
eq. 42). Each hard row is scaled to unit norm first, which changes no solution and keeps piqp well conditioned.

When the hard rows cannot all be met within the bounds, a second problem with a slack s_i >= 0 on each hard row and
the exact penalty ``rho * s_i + s_i^2`` gives the least-violating input; the result says ``feasible=False``.

The wrapper's most common problem, M = I with one hard row and no soft rows, is the Euclidean projection onto a
halfspace intersected with a box. It has an exact solution (:func:`project_onto_halfspace_box`, for a batch of
such problems at once); :meth:`SafetyQP.solve` uses it for that case instead of piqp, with the same statuses. With
several hard rows, :meth:`SafetyQP.unconstrained` makes solve's first test (does the cost's minimiser already meet
every row?) on Python floats, for the filter's steps that change nothing.
"""

from __future__ import annotations

import itertools
import math
import operator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import piqp

from wrappers.row_projection import compile_now, project_rows, project_unit_row

__all__ = ["BatchProjection", "QPResult", "SafetyQP", "project_onto_halfspace_box"]

_ROW_SCALE_FLOOR = 1e-12  # below this norm a row has no input direction: it holds or fails as it stands
_RELAXED_FEASIBILITY_TOLERANCE = 1e-9  # a least-violating input this close to the normalised row is feasible
# The cost's minimiser this close to a normalised row (relative to the input's size) meets it: the rounding of a
# row whose entries reach 1e6. The filter's own answer, put on a row by piqp and polished, lies that close to it, so
# filtering it again returns it unchanged rather than asking piqp to solve a problem whose minimiser is on a row.
_MINIMISER_ROUNDING = 1e-12


_NO_SLACK = np.zeros(0)
_NO_SLACK.flags.writeable = False  # shared by every closed-form result: no soft rows


def _vector(value, size: int, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.size != size:
        raise ValueError(f"{name} must have {size} entries, one per {'input' if name.startswith('u_') else 'row'}; "
                         f"got shape {array.shape}")
    return array.reshape(size)


class QPResult(NamedTuple):
    """What one solve produced (immutable; a named tuple, as it is made every control period and a frozen dataclass
    costs three times as much to create).

    Attributes
    ----------
    u : ndarray, shape (m,)
        The input, always finite and within the bounds.
    soft_slack : ndarray
        The slack d of each soft row (a CLF row's relaxation, in the row's own units).
    hard_slack : ndarray
        How much each hard row is violated by ``u`` (0 when feasible), in the row's own units.
    feasible : bool
        Whether all hard rows hold within the bounds.
    status : str
        ``"unconstrained"`` (the cost's minimiser already met every row: no solve), ``"solved"``,
        ``"relaxed"`` (hard rows infeasible; least-violating input), ``"non-finite"`` (a hard row was not finite
        at this state: handled as an infeasible row, see :meth:`SafetyQP.solve`) or ``"fallback: <piqp status>"``.
    iterations : int
        piqp iterations (0 when no solve was needed).
    """

    u: np.ndarray
    soft_slack: np.ndarray
    hard_slack: np.ndarray
    feasible: bool
    status: str
    iterations: int


class SafetyQP:
    """The QP above for fixed sizes, set up with piqp once and updated at each solve.

    Parameters
    ----------
    n_inputs : int
        m.
    n_hard, n_soft : int
        Numbers of hard (ECBF) and soft (CLF) rows.
    u_min, u_max : array_like, shape (m,)
        Input bounds (may be infinite).
    soft_weights : array_like, shape (n_soft,), optional
        w_j, the penalty on each soft slack (the paper's p; default 1e6).
    relaxation_penalty : float
        rho, the linear (exact) penalty per unit violation of a normalised hard row in the relaxed problem.
    closed_form : bool
        Solve the problems with M = I, one hard row and no soft rows in closed form (the default) rather than with
        piqp; ``False`` sends every problem to piqp (for comparing the two).
    """

    def __init__(
        self,
        n_inputs: int,
        n_hard: int,
        n_soft: int = 0,
        u_min=None,
        u_max=None,
        soft_weights=None,
        relaxation_penalty: float = 1e6,
        closed_form: bool = True,
    ):
        self.n_inputs, self.n_hard, self.n_soft = int(n_inputs), int(n_hard), int(n_soft)
        m = self.n_inputs
        self.u_min = np.full(m, -np.inf) if u_min is None else _vector(u_min, m, "u_min")
        self.u_max = np.full(m, np.inf) if u_max is None else _vector(u_max, m, "u_max")
        if np.any(self.u_min > self.u_max):
            raise ValueError(f"u_min must not exceed u_max; got {self.u_min} and {self.u_max}")
        self.soft_weights = (
            np.full(self.n_soft, 1e6) if soft_weights is None else _vector(soft_weights, self.n_soft, "soft_weights")
        )
        if np.any(self.soft_weights <= 0):
            raise ValueError(f"soft_weights must be positive; got {self.soft_weights}")
        self.relaxation_penalty = float(relaxation_penalty)
        self.closed_form = bool(closed_form) and self.n_hard == 1 and self.n_soft == 0
        self._identity = np.eye(m)
        self._bounds = list(zip(self.u_min.tolist(), self.u_max.tolist()))
        self._walk_scratch = (np.empty(m), np.empty(2 * m + 1), np.empty(2 * m + 1))  # project_unit_row's
        if self.closed_form:
            compile_now()  # here, not in the first control period whose row is active
        self._solver = self._new_solver()
        self._relaxed_solver = self._new_solver()
        self._is_set_up = False
        self._relaxed_is_set_up = False

    # A piqp solver does not pickle: a pickled QP holds its settings and gets new solvers, set up at their first
    # solve as a new QP's are. piqp does not warm-start from a previous solve, so the answers are the same.
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_solver"], state["_relaxed_solver"]
        state["_is_set_up"] = state["_relaxed_is_set_up"] = False
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._solver = self._new_solver()
        self._relaxed_solver = self._new_solver()

    @staticmethod
    def _new_solver() -> piqp.DenseSolver:
        solver = piqp.DenseSolver()
        solver.settings.eps_abs = 1e-10
        solver.settings.eps_rel = 1e-10
        solver.settings.max_iter = 200
        return solver

    def solve(
        self,
        cost_matrix: np.ndarray,
        cost_target: np.ndarray,
        hard_a: np.ndarray | None = None,
        hard_b: np.ndarray | None = None,
        soft_a: np.ndarray | None = None,
        soft_b: np.ndarray | None = None,
        cost_minimiser: np.ndarray | None = None,
    ) -> QPResult:
        """Solve for the rows at the current state.

        Parameters
        ----------
        cost_matrix : ndarray, shape (k, m)
            M.
        cost_target : ndarray, shape (k,)
            v.
        hard_a, hard_b : ndarray, shapes (n_hard, m) and (n_hard,)
            The rows A_hard u >= b_hard. A row that is not finite (a barrier's derivatives undefined or overflowing
            at this state) is handled as an infeasible one, never raised: with a finite a and an infinite or NaN b
            it is taken as unreachable (the least-violating input pushes along a as far as the bounds allow); with
            a non-finite entry in a it gives no input direction and is set aside, as a row whose input gain
            vanishes is. Either way the result is flagged ``feasible=False``, ``status="non-finite"``, with an
            infinite ``hard_slack`` for that row. (b = -inf with a finite a holds for every input.)
        soft_a, soft_b : ndarray, shapes (n_soft, m) and (n_soft,)
            The rows A_soft u + d >= b_soft.
        cost_minimiser : ndarray, shape (m,), optional
            The minimiser of ||M u - v|| when the caller knows it exactly (the nominal action, for a filter);
            default: least squares.
        """
        if self.closed_form and soft_a is None and soft_b is None:
            result = self._projection(cost_matrix, cost_target, hard_a, hard_b, cost_minimiser)
            if result is not None:
                return result
        m = self.n_inputs
        cost_matrix = np.atleast_2d(np.asarray(cost_matrix, dtype=float))
        cost_target = np.asarray(cost_target, dtype=float).reshape(-1)
        if cost_matrix.ndim != 2 or cost_matrix.shape[1] != m or cost_matrix.shape[0] != cost_target.shape[0]:
            raise ValueError(
                f"cost_matrix must have shape (k, {m}) and cost_target shape (k,); got {cost_matrix.shape} "
                f"and {cost_target.shape}"
            )
        if not (np.isfinite(cost_matrix).all() and np.isfinite(cost_target).all()):
            raise ValueError(f"cost_matrix and cost_target must be finite; got {cost_matrix} and {cost_target}")
        hard_a_raw, hard_b_raw = self._rows(hard_a, hard_b, self.n_hard, "hard", finite=False)
        soft_a, soft_b = self._rows(soft_a, soft_b, self.n_soft, "soft")
        # A non-finite hard row never reaches piqp: one without a finite input direction becomes a row with none
        # (set aside below), a NaN bound an unreachable one (+inf, clipped below to just past the box's reach).
        no_direction = ~np.isfinite(hard_a_raw).all(axis=1)
        non_finite = no_direction | np.isnan(hard_b_raw) | (hard_b_raw == np.inf)
        if non_finite.any():
            hard_a_raw = np.where(no_direction[:, None], 0.0, hard_a_raw)
            hard_b_raw = np.where(no_direction, -np.inf, np.where(np.isnan(hard_b_raw), np.inf, hard_b_raw))
        # Scaling, none of which changes the solution (piqp's own equilibration is not enough when the rows and the
        # cost span twelve orders of magnitude, as on the elastic arm):
        # - hard rows to unit norm; a row whose input gain vanishes at this state (L_g L_f^{r-1} B = 0, at a
        #   singular configuration) cannot be changed by any input: it is taken out and its violation reported;
        # - each normalised hard bound b clipped to just outside the range a.u takes on the box, so a row that
        #   the box always satisfies (or can never satisfy) does so with moderate numbers;
        # - soft rows to unit norm too, their slack weight multiplied by the squared norm;
        # - the whole cost divided by the largest entry of its input block.
        norms = np.linalg.norm(hard_a_raw, axis=1)
        inert = norms < _ROW_SCALE_FLOOR
        safe_norms = np.where(inert, 1.0, norms)
        hard_a = np.where(inert[:, None], 0.0, hard_a_raw / safe_norms[:, None])
        hard_b = np.where(inert, -1.0, hard_b_raw / safe_norms)
        reach_low, reach_high = self._reach(hard_a)
        hard_b = np.clip(hard_b, reach_low - 1.0, reach_high + 1.0)
        self._hard_rows = hard_a_raw, hard_b_raw, bool((inert & (hard_b_raw > 0)).any()), non_finite
        soft_norms = np.maximum(np.linalg.norm(soft_a, axis=1), _ROW_SCALE_FLOOR)
        soft_a, soft_b = soft_a / soft_norms[:, None], soft_b / soft_norms
        self._soft_norms = soft_norms

        # The cost's own minimiser, if it already satisfies every row with zero slack, is the answer: returning it
        # exactly keeps the filter minimally invasive (a safe nominal action passes bit for bit).
        if cost_minimiser is None:
            # M square and invertible (the CLF-QP's decoupling matrix, usually): one LU solve; else least squares.
            u_free = _lu_solve(cost_matrix, cost_target) if cost_matrix.shape[0] == m else None
            if u_free is None:
                u_free = np.linalg.lstsq(cost_matrix, cost_target, rcond=None)[0]
        else:
            u_free = np.asarray(cost_minimiser, dtype=float).reshape(m)
        rounding = _MINIMISER_ROUNDING * max(1.0, float(np.abs(u_free).max()))
        if (
            (u_free >= self.u_min).all()
            and (u_free <= self.u_max).all()
            and (hard_a @ u_free >= hard_b - rounding).all()
            and (soft_a @ u_free >= soft_b).all()
        ):
            return self._result(u_free, np.zeros(self.n_soft), True, "unconstrained", 0)

        p_uu = 2.0 * cost_matrix.T @ cost_matrix
        c_u = -2.0 * cost_matrix.T @ cost_target
        n = m + self.n_soft
        p = np.zeros((n, n))
        p[:m, :m] = p_uu
        p[m:, m:] = np.diag(2.0 * self.soft_weights * soft_norms**2)
        c = np.concatenate([c_u, np.zeros(self.n_soft)])
        # Keep P positive definite in u when M is rank deficient (piqp's regularisation would do it less visibly).
        p[:m, :m] += 1e-12 * max(float(np.abs(p_uu).max()), 1.0) * np.eye(m)
        # Scaled by the input block, not the slack weight: with a heavy slack weight the input block would shrink
        # below piqp's tolerances.
        cost_scale = max(float(np.abs(p[:m, :m]).max()), np.finfo(float).tiny)
        p /= cost_scale
        c /= cost_scale
        # piqp form: G z <= h_u with G = -[A, I] so that the rows read A u + d >= b.
        g = np.zeros((self.n_hard + self.n_soft, n))
        g[: self.n_hard, :m] = -hard_a
        g[self.n_hard :, :m] = -soft_a
        g[self.n_hard :, m:] = -np.eye(self.n_soft)
        h_u = -np.concatenate([hard_b, soft_b])
        x_l = np.concatenate([self.u_min, np.full(self.n_soft, -np.inf)])
        x_u = np.concatenate([self.u_max, np.full(self.n_soft, np.inf)])

        status, z, iterations = self._run(self._solver, "_is_set_up", p, c, g, h_u, x_l, x_u)
        if status == piqp.PIQP_SOLVED and np.isfinite(z).all():
            z = _polished(z, p, c, g, h_u, x_l, x_u)
            u = np.clip(z[:m], self.u_min, self.u_max)
            return self._result(u, z[m:], True, "solved", iterations)
        return self._relaxed(p, c, g, h_u, x_l, x_u, hard_a, hard_b, status)

    def _projection(self, cost_matrix, cost_target, hard_a, hard_b, cost_minimiser) -> QPResult | None:
        """The closed form of ``min ||u - v||^2`` s.t. one hard row and the bounds, or None when the problem is not
        of that form or its data are not valid (the general path then says what is wrong).

        The same decisions as the general path, on the same scaled row (unit norm, bound clipped to just outside
        the row's range over the box, a row with no input direction set aside), but each taken exactly: the answer
        is :func:`project_onto_halfspace_box`'s for a batch of one, in Python floats, since numpy's cost per call
        would be most of the time at m <= 3.
        """
        m = self.n_inputs
        if hard_a is None or hard_b is None:
            return None
        cost_matrix = np.asarray(cost_matrix, dtype=float)
        if cost_matrix.shape != (m, m) or not (cost_matrix == self._identity).all():
            return None
        target = np.asarray(cost_target, dtype=float)
        a_array = np.asarray(hard_a, dtype=float)
        b_array = np.asarray(hard_b, dtype=float)
        if target.size != m or a_array.size != m or b_array.size != 1 or a_array.ndim > 2 or b_array.ndim > 1:
            return None
        if cost_minimiser is None:
            u_free = target.reshape(m)
        else:
            u_free = np.asarray(cost_minimiser, dtype=float).reshape(m)
        reference, a_raw, b_raw = target.ravel().tolist(), a_array.ravel().tolist(), float(b_array.ravel()[0])
        if not all(map(math.isfinite, reference + a_raw + [b_raw])):
            return None
        return self.project_one_row(reference, a_raw, b_raw, u_free.tolist(), u_free)

    def unconstrained(self, free: list, rows_a: list, rows_b: list, minimiser: np.ndarray) -> QPResult | None:
        """:meth:`solve`'s answer when the cost's minimiser already meets every hard row and the bounds, on Python
        floats; None when it does not, or when a row needs the general path (a non-finite entry other than b = -inf,
        or a row with no input direction that fails).

        For a caller on the hot path with no soft rows and the identity metric (the filter with several barriers,
        most of whose steps change nothing): the same test as :meth:`solve`'s, on the same unit-norm rows and with
        the same rounding allowance, without numpy's cost per call. ``free`` is the minimiser as a list of m
        floats, ``rows_a`` a list of rows (m floats each), ``rows_b`` their bounds, and ``minimiser`` the
        minimiser's array, returned as a view (as :meth:`solve` does).
        """
        for entry, (low, high) in zip(free, self._bounds):
            if not low <= entry <= high:
                return None
        # One row goes to the closed form (project_one_row: hypot, no allowance), several to the general path
        # (numpy's norm, the sum of squares then the root; the rounding allowance): each test is the path's own.
        closed_form = self.n_hard == 1 and self.closed_form
        rounding = 0.0 if closed_form else _MINIMISER_ROUNDING * max(1.0, max(map(abs, free)))
        for a, b in zip(rows_a, rows_b):
            if not all(map(math.isfinite, a)) or b != b or b == math.inf:
                return None  # solve() reports such a row
            if b == -math.inf:
                continue  # holds for every input
            norm = math.hypot(*a) if closed_form else math.sqrt(sum(entry * entry for entry in a))
            if norm < _ROW_SCALE_FLOOR:
                if b > 0:  # no input meets it: solve() reports it
                    return None
                continue
            # solve() clips b / norm to just outside the row's reach over the box first; inside the box that changes
            # no outcome of this test, so it is made on the unclipped bound.
            if sum(entry / norm * u for entry, u in zip(a, free)) < b / norm - rounding:
                return None
        return QPResult(minimiser.reshape(self.n_inputs), _NO_SLACK, np.zeros(self.n_hard), True, "unconstrained", 0)

    def project_one_row(self, reference: list, a: list, b: float, free: list | None = None,
                        minimiser: np.ndarray | None = None) -> QPResult:
        """The closed form of ``min ||u - reference||^2`` s.t. ``a . u >= b`` and the bounds, for one problem.

        What :meth:`solve` does for one hard row in the identity metric after checking its arguments; a caller
        that has checked them (m finite entries each, ``b`` finite) calls it directly, as the wrapper does every
        step. ``free`` is the cost's minimiser as a list (default ``reference``), and ``minimiser`` the array
        returned, unchanged, when it already meets the row (default: a new array of ``free``).

        The test that ``free`` meets the row and the bounds (most steps) is made here; otherwise the row is solved by
        the compiled walk that the vector filters' batch also runs (:func:`wrappers.row_projection.project_unit_row`),
        on the row normalised here.
        """
        free = reference if free is None else free
        bounds = self._bounds
        norm = math.hypot(*a)
        inert = norm < _ROW_SCALE_FLOOR
        a_unit = [0.0] * len(a) if inert else [entry / norm for entry in a]
        b_unit = -1.0 if inert else b / norm
        inside = True
        for entry, (low, high) in zip(free, bounds):
            if not low <= entry <= high:
                inside = False
                break
        # Inside the box a . u lies in its reach over the box, so clipping b_unit to just outside that reach (below)
        # would not change this test: it is made on the raw bound, and the reach computed only when needed.
        if inside and _dot(a_unit, free) >= b_unit:
            u = np.array(free) if minimiser is None else minimiser
            feasible, status = True, "unconstrained"
        else:
            u = np.empty(self.n_inputs)
            feasible = project_unit_row(np.array(reference, dtype=float), np.array(a_unit), b_unit, self.u_min,
                                        self.u_max, self.relaxation_penalty, _RELAXED_FEASIBILITY_TOLERANCE, u,
                                        *self._walk_scratch)
            status = "solved" if feasible else "relaxed"
        feasible = feasible and not (inert and b > 0)
        # hard_slack: a new array each time, never a shared one: users keep what ends up in info (Gymnasium's
        # checker). Positional: a named tuple is made faster so, and this runs every control period.
        hard_slack = np.zeros(1) if feasible else np.array([max(b - _dot(a, u.tolist()), 0.0)])
        return QPResult(u, _NO_SLACK, hard_slack, feasible, status, 0)

    def _relaxed(self, p, c, g, h_u, x_l, x_u, hard_a, hard_b, first_status) -> QPResult:
        """Least-violating input: each hard row gets a slack s >= 0 with cost rho s + s^2 (an exact penalty)."""
        m, n_hard, n = self.n_inputs, self.n_hard, p.shape[0]
        p_relaxed = np.zeros((n + n_hard, n + n_hard))
        p_relaxed[:n, :n] = p
        p_relaxed[n:, n:] = 2.0 * np.eye(n_hard)
        # The cost is scaled to O(1) entries, so a penalty this far above its gradient is exact.
        penalty = self.relaxation_penalty * max(1.0, float(np.abs(c).max()))
        c_relaxed = np.concatenate([c, np.full(n_hard, penalty)])
        g_relaxed = np.zeros((g.shape[0], n + n_hard))
        g_relaxed[:, :n] = g
        g_relaxed[:n_hard, n:] = -np.eye(n_hard)
        x_l_relaxed = np.concatenate([x_l, np.zeros(n_hard)])
        x_u_relaxed = np.concatenate([x_u, np.full(n_hard, np.inf)])
        status, z, iterations = self._run(
            self._relaxed_solver, "_relaxed_is_set_up", p_relaxed, c_relaxed, g_relaxed, h_u, x_l_relaxed, x_u_relaxed
        )
        if status == piqp.PIQP_SOLVED and np.all(np.isfinite(z)):
            u = np.clip(z[:m], self.u_min, self.u_max)
            feasible = bool(np.all(self._violation(hard_a, hard_b, u) <= _RELAXED_FEASIBILITY_TOLERANCE))
            return self._result(u, z[m:n], feasible, "solved" if feasible else "relaxed", iterations)
        # Documented fallback when piqp itself fails: the bound vertex (or bound-clipped zero) that violates the hard
        # rows least. Never the nominal input passed through unexamined, never NaN.
        u = self._best_vertex(hard_a, hard_b)
        return self._result(u, np.zeros(self.n_soft), False, f"fallback: {first_status}", iterations)

    def _result(self, u, soft_slack, feasible, status, iterations) -> QPResult:
        """Package a solution, with the hard rows' violations in their own (unscaled) units."""
        hard_a, hard_b, inert_violated, non_finite = self._hard_rows
        feasible = bool(feasible and not inert_violated and not non_finite.any())
        if feasible:  # every row met to the solver's tolerance: a rounding-level residue is not a violation
            hard_slack = np.zeros(self.n_hard)
        else:
            with np.errstate(invalid="ignore"):  # inf - inf where an unreachable row ignores an unbounded input
                hard_slack = np.where(non_finite, np.inf, self._violation(hard_a, hard_b, u))
        return QPResult(
            u=u,
            soft_slack=np.asarray(soft_slack, dtype=float) * self._soft_norms,
            hard_slack=hard_slack,
            feasible=feasible,
            status="non-finite" if non_finite.any() else status,
            iterations=iterations,
        )

    def _run(self, solver, flag, p, c, g, h_u, x_l, x_u):
        arrays = dict(P=np.asfortranarray(p), c=c, G=np.asfortranarray(g), h_u=h_u, x_l=x_l, x_u=x_u)
        if not getattr(self, flag):
            solver.setup(**arrays)
            setattr(self, flag, True)
        else:
            solver.update(**arrays)
        status = solver.solve()
        return status, np.array(solver.result.x, dtype=float), int(solver.result.info.iter)

    def _rows(self, a, b, count, kind, finite=True):
        m = self.n_inputs
        if count == 0:
            return np.zeros((0, m)), np.zeros(0)
        a = None if a is None else np.asarray(a, dtype=float)
        b = None if b is None else np.asarray(b, dtype=float)
        if a is not None and a.size == count * m:
            a = a.reshape(count, m)
        if b is not None and b.size == count:
            b = b.reshape(count)
        if a is None or b is None or a.shape != (count, m) or b.shape != (count,):
            raise ValueError(
                f"{kind} rows must be an array of shape ({count}, {m}) and a vector of shape ({count},); got "
                f"{None if a is None else a.shape} and {None if b is None else b.shape}"
            )
        if finite and not (np.isfinite(a).all() and np.isfinite(b).all()):
            raise FloatingPointError(f"{kind} rows are not finite at this state: a = {a}, b = {b}")
        return a, b

    def _reach(self, a):
        """The smallest and largest value of each row's a.u over the input box (infinite where the box is)."""
        with np.errstate(invalid="ignore"):  # 0 * inf where a row ignores an unbounded input
            low = np.where(a > 0, a * self.u_min, a * self.u_max)
            high = np.where(a > 0, a * self.u_max, a * self.u_min)
        low = np.where(a == 0, 0.0, low).sum(axis=1)
        high = np.where(a == 0, 0.0, high).sum(axis=1)
        return low, high

    @staticmethod
    def _violation(a, b, u):
        return np.maximum(b - a @ u, 0.0)

    def _best_vertex(self, hard_a, hard_b):
        low = np.where(np.isfinite(self.u_min), self.u_min, -1e6)
        high = np.where(np.isfinite(self.u_max), self.u_max, 1e6)
        candidates = [np.clip(np.zeros(self.n_inputs), self.u_min, self.u_max)]
        candidates += [np.array(v) for v in itertools.product(*zip(low, high))]
        return min(candidates, key=lambda u: float(np.sum(self._violation(hard_a, hard_b, u))))


@dataclass(frozen=True)
class BatchProjection:
    """The exact solution of N halfspace-and-box projections (see :func:`project_onto_halfspace_box`).

    Attributes
    ----------
    u : ndarray, shape (N, m)
        The inputs [action units], finite and within the bounds.
    feasible : ndarray of bool, shape (N,)
        Whether the row holds within the bounds.
    status : ndarray of str, shape (N,)
        As :class:`wrappers.QPResult`: ``"unconstrained"`` (the reference already met the row and the bounds: it is
        returned unchanged), ``"solved"`` or ``"relaxed"`` (the row cannot be met within the bounds; least-violating
        input).
    slack : ndarray, shape (N,)
        How much the row is violated by ``u`` (0 when feasible), in the row's own units.
    """

    u: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    slack: np.ndarray


_BATCH_STATUSES = np.array(["solved", "unconstrained", "relaxed"], dtype=object)


def project_onto_halfspace_box(reference, a, b, u_min, u_max, relaxation_penalty: float = 1e6) -> BatchProjection:
    """Project N references onto {u : a_k . u >= b_k, u_min <= u <= u_max}, exactly and all at once.

    Parameters
    ----------
    reference : ndarray, shape (N, m)
        The points to project (the nominal actions) [action units].
    a : ndarray, shape (N, m)
        One row per problem (an ECBF row L_g L_f^{r_b-1} B(x_k), eq. 38).
    b : ndarray, shape (N,)
        Its bound (-L_f^{r_b} B(x_k) - K_b eta_b(x_k)).
    u_min, u_max : ndarray, shape (m,)
        The bounds (may be infinite).
    relaxation_penalty : float
        rho of :class:`wrappers.SafetyQP`'s relaxed problem, used where the row cannot be met.

    Returns
    -------
    BatchProjection

    Notes
    -----
    The KKT conditions of ``min ||u - reference||^2`` over the intersection give u(lam) = clip(reference + lam a,
    u_min, u_max) with a multiplier lam >= 0 that is 0 when clip(reference) already satisfies the row and otherwise
    solves a . u(lam) = b. The function a . u(lam) is piecewise linear and nondecreasing in lam, with kinks where
    an entry of u(lam) reaches a bound; the segment where it crosses b fixes which entries are at a bound, and on it
    lam is one division. For m = 1 this is clipping to an interval.

    When max over the box of a . u is below b no input satisfies the row. The least-violating input is then the one
    of SafetyQP's relaxed problem, ``min ||u - reference||^2 / 2 + rho' s + s^2`` with a . u + s >= b, s >= 0 (its
    cost scaling, rho' = rho max(1, max_i |reference_i|)): the same search with a . u(lam) + s(lam),
    s(lam) = max(0, (lam - rho') / 2), which adds one kink at lam = rho'. Its answer is the box vertex that
    maximises a . u, except along inputs whose (normalised) row entry is below about max_i |reference_i| / rho',
    which the penalty leaves inside the box; entries with a_i = 0 keep the clipped reference.

    A reference that already satisfies the row and the bounds is returned bit for bit. As in SafetyQP, rows are
    scaled to unit norm first, the normalised bound is clipped to just outside the row's range over the box, and a
    row with (numerically) no input direction is ignored by the projection and reported infeasible when it fails.

    Each problem is solved by the walk that :meth:`SafetyQP.project_one_row` runs, in one compiled loop over the
    batch (:func:`wrappers.row_projection.project_rows`): the same answers as the single wrapper's, to rounding.
    """
    reference = np.ascontiguousarray(reference, dtype=float)
    u, feasible, status_code, slack = project_rows(
        reference, np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float),
        _bounds_of(u_min, reference.shape[1:]), _bounds_of(u_max, reference.shape[1:]), float(relaxation_penalty),
        _ROW_SCALE_FLOOR, _RELAXED_FEASIBILITY_TOLERANCE)
    return BatchProjection(u=u, feasible=feasible, status=_BATCH_STATUSES[status_code], slack=slack)


def _bounds_of(bound, shape) -> np.ndarray:
    """``bound`` as a contiguous float array of ``shape`` (a scalar or an (m,) array of the right shape)."""
    bound = np.asarray(bound, dtype=float)
    if bound.shape != shape or not bound.flags.c_contiguous:
        bound = np.ascontiguousarray(np.broadcast_to(bound, shape))
    return bound


def _dot(a, u) -> float:
    return sum(map(operator.mul, a, u))


_ACTIVE_TOLERANCE = 1e-5  # a row or bound this close to tight at piqp's answer is taken as active
_FEASIBILITY_TOLERANCE = 1e-10  # the polished point may violate a (normalised) row by at most this


def _polished(z, p, c, g, h_u, x_l, x_u):
    """Refine piqp's answer by solving the KKT system of its active set exactly; keep piqp's if that fails.

    An interior-point method is least accurate exactly where a filter lives most: when the unconstrained optimum
    sits on a constraint (re-filtering an already filtered action), strict complementarity fails and piqp stops
    1e-5 away from the answer. The active set it finds is right, and with it the answer is one small linear solve.
    The refined point is used only if it is feasible and its multipliers have the right signs (a valid KKT point of
    the convex QP, hence the optimum).
    """
    residual = h_u - g @ z
    candidates = [residual <= _ACTIVE_TOLERANCE * np.maximum(1.0, np.abs(h_u)), np.zeros(len(h_u), dtype=bool)]
    # An LU solve first (a quarter of least squares' cost); least squares, the minimum-norm solution, only if no
    # active set gave a valid point that way (a singular system, as with more active rows than free inputs).
    for linear_solve in (_lu_solve, _least_squares_solve):
        for active_rows in candidates:
            candidate = _kkt_point(z, p, c, g, h_u, x_l, x_u, active_rows, linear_solve)
            if candidate is not None:
                return candidate
    return z


def _kkt_point(z, p, c, g, h_u, x_l, x_u, active_rows, linear_solve):
    """The KKT point of the active set ``active_rows`` (and the bounds active at ``z``), or None if it is not a
    valid one (infeasible, a multiplier of the wrong sign, or the linear solve failed)."""
    at_upper = np.isfinite(x_u) & (x_u - z <= _ACTIVE_TOLERANCE * np.maximum(1.0, np.abs(x_u)))
    at_lower = np.isfinite(x_l) & (z - x_l <= _ACTIVE_TOLERANCE * np.maximum(1.0, np.abs(x_l))) & ~at_upper
    g_active = g[active_rows]
    for _ in range(2):  # a second pass frees bounds whose multiplier came out with the wrong sign
        fixed = at_upper | at_lower
        free = ~fixed
        z_fixed = np.where(at_upper, x_u, np.where(at_lower, x_l, 0.0))
        k_free, k_rows = int(free.sum()), int(active_rows.sum())
        kkt = np.zeros((k_free + k_rows, k_free + k_rows))
        p_free = p[free]
        kkt[:k_free, :k_free] = p_free[:, free]
        kkt[:k_free, k_free:] = g_active[:, free].T
        kkt[k_free:, :k_free] = g_active[:, free]
        rhs = np.concatenate([-c[free] - p_free[:, fixed] @ z_fixed[fixed],
                              h_u[active_rows] - g_active[:, fixed] @ z_fixed[fixed]])
        solution = linear_solve(kkt, rhs)
        if solution is None:
            return None
        candidate = z_fixed.copy()
        candidate[free] = solution[:k_free]
        multipliers = solution[k_free:]
        gradient = p @ candidate + c + g_active.T @ multipliers  # = -(bound multipliers) on fixed entries
        wrong_upper = at_upper & (gradient > 1e-9)
        wrong_lower = at_lower & (gradient < -1e-9)
        if not (wrong_upper.any() or wrong_lower.any()):
            break
        at_upper &= ~wrong_upper
        at_lower &= ~wrong_lower
    else:
        return None
    feasible = (
        (g @ candidate <= h_u + _FEASIBILITY_TOLERANCE).all()
        and (candidate <= x_u + _FEASIBILITY_TOLERANCE).all()
        and (candidate >= x_l - _FEASIBILITY_TOLERANCE).all()
    )
    if feasible and (multipliers >= -1e-9).all() and np.isfinite(candidate).all():
        return candidate
    return None


def _lu_solve(kkt, rhs):
    """np.linalg.solve, or None where the matrix is singular or the solution is not finite."""
    try:
        solution = np.linalg.solve(kkt, rhs)
    except np.linalg.LinAlgError:
        return None
    return solution if np.isfinite(solution).all() else None


def _least_squares_solve(kkt, rhs):
    return np.linalg.lstsq(kkt, rhs, rcond=None)[0]
