"""The batched closed-form projection onto a halfspace and a box, compiled with numba.

:func:`wrappers.qp.project_onto_halfspace_box` solves N problems ``min ||u - reference_k||^2`` s.t.
``a_k . u >= b_k`` and ``u_min <= u <= u_max`` at once for the vector filters. In numpy the batch costs a few
hundred array operations of about a microsecond each, whatever N: at 256 environments that is most of a batched
filter call on CartSpring-v0 (docs/performance.md). Here each problem is solved by the same walk along the
multiplier as :meth:`wrappers.SafetyQP.project_one_row` (the single wrapper's closed form), on scalars, in one
compiled loop over the batch; the answers equal the single wrapper's to rounding (the row's norm is computed by
C's ``hypot`` here and by Python's ``math.hypot`` there).

Compiled on the first batch (about 7 s on a loaded 2-core machine) and cached by numba beside this file, or in
numba's user cache where that is not writable, so that later processes load it (about 1 s with numba's import).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["SOLVED", "UNCONSTRAINED", "RELAXED", "project_rows"]

SOLVED, UNCONSTRAINED, RELAXED = 0, 1, 2  # status codes, indices into wrappers.qp's status names
_JIT = dict(cache=True, nogil=True, error_model="numpy")  # numpy's error model: x / 0 gives inf, as in Python's walk


@njit(**_JIT)
def _dot(a, u):
    total = 0.0
    for i in range(a.shape[0]):
        total += a[i] * u[i]
    return total


@njit(**_JIT)
def _best_vertex_within(reference, a, u_min, u_max, penalty, out):
    """The relaxed problem's usual answer written into ``out`` and True, or False: see
    ``wrappers.qp._best_vertex_within``."""
    for i in range(a.shape[0]):
        if a[i] == 0:
            out[i] = min(max(reference[i], u_min[i]), u_max[i])
            continue
        toward = u_max[i] if a[i] > 0 else u_min[i]
        if not (reference[i] - toward) / a[i] >= -penalty:
            return False
        out[i] = toward
    return True


@njit(**_JIT)
def _projection_onto_row(reference, a, b, u_min, u_max, penalty, out, kinks, changes):
    """clip(reference + lam a) at the lam > 0 where a . u(lam) + max(0, (lam - penalty) / 2) = b, into ``out``:
    the walk of ``wrappers.qp._projection_onto_row`` (``kinks``, ``changes``: scratch of length 2 m + 1)."""
    m = a.shape[0]
    lam = (b - _dot(a, reference)) / _dot(a, a)
    if lam > 0:
        inside = True
        for i in range(m):
            out[i] = reference[i] + lam * a[i]
            if not (u_min[i] <= out[i] <= u_max[i]):
                inside = False
        if inside:
            return
    value, slope, count = 0.0, 0.0, 0
    for i in range(m):
        a_i, r = a[i], reference[i]
        if a_i == 0:
            continue
        weight = a_i * a_i
        start, toward = (u_min[i], u_max[i]) if a_i > 0 else (u_max[i], u_min[i])
        if (r - start) * a_i < 0:
            value += a_i * start
            kinks[count], changes[count] = (start - r) / a_i, weight
            count += 1
        elif (r - toward) * a_i < 0:
            value += a_i * r
            slope += weight
        else:
            value += a_i * toward
            continue
        leave = (toward - r) / a_i
        if math.isfinite(leave):
            kinks[count], changes[count] = leave, -weight
            count += 1
    if math.isfinite(penalty):
        kinks[count], changes[count] = penalty, 0.5
        count += 1
    # Sorted as Python sorts the (kink, change) pairs: by kink, then by change. Insertion sort: at most 2 m + 1.
    for j in range(1, count):
        kink, change = kinks[j], changes[j]
        i = j - 1
        while i >= 0 and (kinks[i] > kink or (kinks[i] == kink and changes[i] > change)):
            kinks[i + 1], changes[i + 1] = kinks[i], changes[i]
            i -= 1
        kinks[i + 1], changes[i + 1] = kink, change
    lam, end = 0.0, math.inf
    for j in range(count):
        if kinks[j] > lam:
            reached = value + slope * (kinks[j] - lam)
            if reached >= b:
                end = kinks[j]
                break
            value, lam = reached, kinks[j]
        slope += changes[j]
    probe = 0.5 * (lam + end) if end < math.inf else lam + 1.0
    fixed_part, gain = 0.0, 0.0
    for i in range(m):
        if a[i] != 0:
            moved = reference[i] + probe * a[i]
            if u_min[i] < moved < u_max[i]:
                fixed_part += a[i] * reference[i]
                gain += a[i] * a[i]
            else:
                fixed_part += a[i] * min(max(moved, u_min[i]), u_max[i])
    if probe > penalty:
        fixed_part -= 0.5 * penalty
        gain += 0.5
    if gain > 0:
        lam = (b - fixed_part) / gain
    for i in range(m):
        out[i] = min(max(reference[i] + lam * a[i], u_min[i]), u_max[i])


@njit(**_JIT)
def project_rows(reference, a, b, u_min, u_max, relaxation_penalty, row_scale_floor, relaxed_tolerance):
    """:meth:`wrappers.SafetyQP.project_one_row` for each row k of ``reference`` (N, m), ``a`` (N, m) and ``b``
    (N,), all finite; ``u_min``, ``u_max`` (m,) may be infinite. Returns (u, feasible, status, slack): status as
    :data:`SOLVED`, :data:`UNCONSTRAINED` or :data:`RELAXED`, slack the raw row's violation where infeasible."""
    n, m = reference.shape
    u = np.empty((n, m))
    feasible = np.empty(n, dtype=np.bool_)
    status = np.empty(n, dtype=np.int64)
    slack = np.zeros(n)
    a_unit, vertex = np.empty(m), np.empty(m)
    kinks, changes = np.empty(2 * m + 1), np.empty(2 * m + 1)
    for k in range(n):
        ref, out = reference[k], u[k]
        norm = 0.0
        for i in range(m):
            norm = math.hypot(norm, a[k, i])
        inert = norm < row_scale_floor
        for i in range(m):
            a_unit[i] = 0.0 if inert else a[k, i] / norm
        b_unit = -1.0 if inert else b[k] / norm
        inside = True
        for i in range(m):
            if not (u_min[i] <= ref[i] <= u_max[i]):
                inside = False
                break
        if inside and _dot(a_unit, ref) >= b_unit:
            out[:] = ref
            ok, code = True, UNCONSTRAINED
        else:
            reach_low, reach_high = 0.0, 0.0
            for i in range(m):
                if a_unit[i] > 0:
                    reach_low, reach_high = reach_low + a_unit[i] * u_min[i], reach_high + a_unit[i] * u_max[i]
                elif a_unit[i] < 0:
                    reach_low, reach_high = reach_low + a_unit[i] * u_max[i], reach_high + a_unit[i] * u_min[i]
            b_unit = min(max(b_unit, reach_low - 1.0), reach_high + 1.0)
            for i in range(m):
                out[i] = min(max(ref[i], u_min[i]), u_max[i])
            infeasible = reach_high < b_unit
            if _dot(a_unit, out) < b_unit:
                penalty = math.inf
                if infeasible:
                    largest = 1.0
                    for i in range(m):
                        largest = max(largest, abs(ref[i]))
                    penalty = relaxation_penalty * largest
                if infeasible and _best_vertex_within(ref, a_unit, u_min, u_max, penalty, vertex):
                    out[:] = vertex
                else:
                    _projection_onto_row(ref, a_unit, b_unit, u_min, u_max, penalty, out, kinks, changes)
            ok = not infeasible or b_unit - _dot(a_unit, out) <= relaxed_tolerance
            code = SOLVED if ok else RELAXED
        ok = ok and not (inert and b[k] > 0)
        feasible[k], status[k] = ok, code
        if not ok:
            slack[k] = max(b[k] - _dot(a[k], out), 0.0)
    return u, feasible, status, slack
