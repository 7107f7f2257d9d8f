"""The closed-form projection onto one halfspace and a box, compiled with numba.

``min ||u - reference||^2`` s.t. ``a . u >= b`` and ``u_min <= u <= u_max`` (one ECBF row, eq. 38, in the input
metric) is solved by a walk along the multiplier lam of u(lam) = clip(reference + lam a, u_min, u_max), kink by kink
(:func:`project_unit_row`). Both callers use it: :meth:`wrappers.SafetyQP.project_one_row`, the single wrapper's
closed form every control period, and :func:`wrappers.qp.project_onto_halfspace_box`, the vector filters' batch,
which runs it over the rows in one compiled loop (:func:`project_rows`). The two normalise the row themselves (the
single wrapper by Python's ``math.hypot``, the batch by C's ``hypot``), so their answers agree to rounding.

Compiled by :func:`compile_now` (which :class:`wrappers.SafetyQP` calls when it is built for the closed form, so that
no control period pays for it) and cached by numba beside this file, or in numba's user cache where that is not
writable, so that later processes load it: about 5 s cold on a 2-core machine with other work running, a fraction of
a second from the cache.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

__all__ = ["SOLVED", "UNCONSTRAINED", "RELAXED", "compile_now", "project_rows", "project_unit_row"]

SOLVED, UNCONSTRAINED, RELAXED = 0, 1, 2  # status codes, indices into wrappers.qp's status names
_JIT = dict(cache=True, nogil=True, error_model="numpy")  # numpy's error model: x / 0 gives inf (a kink never met)


@njit(**_JIT)
def _dot(a, u):
    total = 0.0
    for i in range(a.shape[0]):
        total += a[i] * u[i]
    return total


@njit(**_JIT)
def _best_vertex_within(reference, a, u_min, u_max, penalty, out):
    """The relaxed problem's usual answer written into ``out`` and True, or False. Where every entry the row uses
    reaches the bound it points to at a multiplier lam below the penalty's kink, :func:`_projection_onto_row`'s walk
    ends past all of them, at the box vertex that maximises a . u (entries the row ignores keep the clipped
    reference): the same answer, to the bit, without the walk."""
    for i in range(a.shape[0]):
        if a[i] == 0:
            out[i] = min(max(reference[i], u_min[i]), u_max[i])
            continue
        toward = u_max[i] if a[i] > 0 else u_min[i]
        if not (reference[i] - toward) / a[i] >= -penalty:  # reached only past the penalty's kink, or never
            return False
        out[i] = toward
    return True


@njit(**_JIT)
def _projection_onto_row(reference, a, b, u_min, u_max, penalty, out, kinks, changes):
    """clip(reference + lam a) at the lam > 0 where a . u(lam) + max(0, (lam - penalty) / 2) = b, into ``out``
    (``kinks``, ``changes``: scratch of length 2 m + 1).

    One walk along lam: the left side is piecewise linear with slope sum(a_i^2) over the entries inside their
    bounds (plus 1/2 past the penalty), so it is followed kink by kink, from its value at lam = 0, to the segment
    where it reaches b; there lam is one division.
    """
    m = a.shape[0]
    # The usual case first: the projection onto the row's hyperplane, lam = (b - a . reference) / |a|^2, already
    # inside the box. Then it is the answer (the walk would end on the segment where every entry is free, with
    # this same division), and no bound is touched.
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
        # The entry moves from its start toward `toward` (the bound a_i points to) and stops there.
        start, toward = (u_min[i], u_max[i]) if a_i > 0 else (u_max[i], u_min[i])
        if (r - start) * a_i < 0:  # below the box on a_i's side: enters it at lam = (start - r) / a_i
            value += a_i * start
            kinks[count], changes[count] = (start - r) / a_i, weight
            count += 1
        elif (r - toward) * a_i < 0:  # inside the box: moves from lam = 0
            value += a_i * r
            slope += weight
        else:  # already at (or past) the far bound: stays there
            value += a_i * toward
            continue
        leave = (toward - r) / a_i
        if math.isfinite(leave):
            kinks[count], changes[count] = leave, -weight
            count += 1
    if math.isfinite(penalty):
        kinks[count], changes[count] = penalty, 0.5
        count += 1
    # Sorted by kink, then by change (at a shared kink the slope's losses first). Insertion sort: at most 2 m + 1.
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
    # The segment [lam, end] crosses b. The walk's running sums carry rounding from every kink before it, so the
    # line on the segment is recomputed from the entries: which move with lam there (and the slack, past its
    # kink), and what the others contribute.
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
    if gain > 0:  # no gain is left only past every kink of a row the box meets exactly at its best vertex: that one
        lam = (b - fixed_part) / gain
    for i in range(m):
        out[i] = min(max(reference[i] + lam * a[i], u_min[i]), u_max[i])


@njit(**_JIT)
def project_unit_row(reference, a_unit, b_unit, u_min, u_max, relaxation_penalty, relaxed_tolerance, out, vertex,
                     kinks, changes):
    """The closed form of ``min ||u - reference||^2`` s.t. ``a_unit . u >= b_unit`` and the bounds, into ``out``,
    for a row of unit norm (or all zeros, with b_unit = -1: a row without input direction). The callers test first
    whether ``reference`` satisfies both; here the answer is clip(reference) where that meets the row, else the
    walk's. Returns whether the answer meets the row (True) or is the relaxed problem's least-violating input
    (False).

    ``u_min``, ``u_max`` (m,) may be infinite; ``vertex`` (m,), ``kinks`` and ``changes`` (2 m + 1,) are scratch.
    ``relaxation_penalty`` is rho of :class:`wrappers.SafetyQP`'s relaxed problem, scaled here by
    max(1, max_i |reference_i|); ``relaxed_tolerance`` the violation of the normalised row still counted as met.
    """
    m = reference.shape[0]
    reach_low, reach_high = 0.0, 0.0
    for i in range(m):
        if a_unit[i] > 0:
            reach_low, reach_high = reach_low + a_unit[i] * u_min[i], reach_high + a_unit[i] * u_max[i]
        elif a_unit[i] < 0:
            reach_low, reach_high = reach_low + a_unit[i] * u_max[i], reach_high + a_unit[i] * u_min[i]
    b_unit = min(max(b_unit, reach_low - 1.0), reach_high + 1.0)
    for i in range(m):
        out[i] = min(max(reference[i], u_min[i]), u_max[i])
    infeasible = reach_high < b_unit
    if _dot(a_unit, out) < b_unit:
        # A hard row where the box can meet it, the relaxed problem's exact penalty where it cannot.
        penalty = math.inf
        if infeasible:
            largest = 1.0
            for i in range(m):
                largest = max(largest, abs(reference[i]))
            penalty = relaxation_penalty * largest
        if infeasible and _best_vertex_within(reference, a_unit, u_min, u_max, penalty, vertex):
            out[:] = vertex
        else:
            _projection_onto_row(reference, a_unit, b_unit, u_min, u_max, penalty, out, kinks, changes)
    return not infeasible or b_unit - _dot(a_unit, out) <= relaxed_tolerance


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
            ok = project_unit_row(ref, a_unit, b_unit, u_min, u_max, relaxation_penalty, relaxed_tolerance, out,
                                  vertex, kinks, changes)
            code = SOLVED if ok else RELAXED
        ok = ok and not (inert and b[k] > 0)
        feasible[k], status[k] = ok, code
        if not ok:
            slack[k] = max(b[k] - _dot(a[k], out), 0.0)
    return u, feasible, status, slack


@functools.cache
def compile_now() -> None:
    """Compile both entry points (or load them from numba's cache) for the argument types their callers pass, once
    per process: numba compiles on the first call, and a first call inside a control loop would stall that period
    by seconds."""
    reference, a = np.zeros(1), np.ones(1)
    bounds, scratch = (np.full(1, -1.0), np.ones(1)), (np.empty(1), np.empty(3), np.empty(3))
    project_unit_row(reference, a, 0.5, *bounds, 1e6, 1e-9, np.empty(1), *scratch)
    project_rows(reference[None], a[None], np.full(1, 0.5), *bounds, 1e6, 1e-12, 1e-9)
