"""An independent reference for the closed-form projection onto a halfspace and a box, for the tests.

The package solves ``min ||u - reference||^2`` s.t. ``a . u >= b``, ``u_min <= u <= u_max`` by a walk along the
multiplier lam, kink by kink (``wrappers.row_projection``: one row for ``SafetyQP.project_one_row``, and a
batch for ``project_onto_halfspace_box``). This is a second algorithm for the same KKT solution: every kink of
u(lam) = clip(reference + lam a) at once, sorted, and the segment that crosses b found by a vectorised search
(with the relaxed problem's slack kink at lam = rho' = rho max(1, max |reference|) where no input meets the row).
Returns (u, feasible, status, slack) as ``wrappers.BatchProjection`` holds them.
"""

import numpy as np

from wrappers.qp import _RELAXED_FEASIBILITY_TOLERANCE, _ROW_SCALE_FLOOR

def kink_search(reference, a, b, u_min, u_max, relaxation_penalty: float = 1e6):
    reference = np.asarray(reference, dtype=float)
    a_raw = np.asarray(a, dtype=float)
    b_raw = np.asarray(b, dtype=float)
    u_min = np.broadcast_to(np.asarray(u_min, dtype=float), reference.shape[1:])
    u_max = np.broadcast_to(np.asarray(u_max, dtype=float), reference.shape[1:])

    norms = np.sqrt((a_raw * a_raw).sum(axis=1))
    inert = norms < _ROW_SCALE_FLOOR
    safe_norms = np.where(inert, 1.0, norms)
    a_unit = np.where(inert[:, None], 0.0, a_raw / safe_norms[:, None])
    b_unit = np.where(inert, -1.0, b_raw / safe_norms)
    with np.errstate(invalid="ignore"):  # 0 * inf where a row ignores an unbounded input
        reach_high = np.where(a_unit == 0, 0.0, a_unit * np.where(a_unit > 0, u_max, u_min)).sum(axis=1)
        reach_low = np.where(a_unit == 0, 0.0, a_unit * np.where(a_unit > 0, u_min, u_max)).sum(axis=1)
    # SafetyQP clips the normalised bound to just outside the row's range over the box; the relaxed answer's
    # feasibility is judged against that bound, so it is used here too.
    b_unit = np.minimum(np.maximum(b_unit, reach_low - 1.0), reach_high + 1.0)

    in_box = ((reference >= u_min) & (reference <= u_max)).all(axis=1)
    unconstrained = in_box & ((a_unit * reference).sum(axis=1) >= b_unit)
    infeasible = reach_high < b_unit
    # A hard row (no slack: infinite penalty) where it can be met, SafetyQP's exact penalty where it cannot.
    penalty = np.where(infeasible, relaxation_penalty * np.maximum(1.0, np.abs(reference).max(axis=1)), np.inf)

    u = np.minimum(np.maximum(reference, u_min), u_max)
    needs_multiplier = ~unconstrained & ((a_unit * u).sum(axis=1) < b_unit)
    if needs_multiplier.any():
        rows = np.flatnonzero(needs_multiplier)
        if reference.shape[1] == 1:
            # One input: the normalised row is a = +-1, and where the box can meet it the answer is the row's
            # boundary u = b / a = a b (inside the box then); the search below is for the relaxed rows only.
            met = rows[~infeasible[rows]]
            u[met] = np.minimum(np.maximum(a_unit[met] * b_unit[met, None], u_min), u_max)
            rows = rows[infeasible[rows]]
        if rows.size:
            u[rows] = _on_row(reference[rows], a_unit[rows], b_unit[rows], u_min, u_max, penalty[rows])
    u[unconstrained] = reference[unconstrained]  # bit for bit, as SafetyQP returns a safe nominal action

    feasible = ~(inert & (b_raw > 0))
    status_code = unconstrained.astype(np.intp)  # an index into _BATCH_STATUSES: filling strings costs more
    if infeasible.any():  # the relaxed answers: those that still meet the row to tolerance count as feasible
        relaxed_feasible = np.maximum(b_unit - (a_unit * u).sum(axis=1), 0.0) <= _RELAXED_FEASIBILITY_TOLERANCE
        feasible &= ~infeasible | relaxed_feasible
        status_code[infeasible & ~relaxed_feasible] = 2
    status = np.array(['solved', 'unconstrained', 'relaxed'], dtype=object)[status_code]
    slack = np.zeros(len(u))  # 0 when feasible
    violated = ~feasible
    if violated.any():
        slack[violated] = np.maximum(b_raw[violated] - (a_raw[violated] * u[violated]).sum(axis=1), 0.0)
    return u, feasible, status, slack


def _on_row(reference, a, b, u_min, u_max, penalty) -> np.ndarray:
    """u(lam) = clip(reference + lam a) with the lam > 0 at which a . u(lam) + max(0, (lam - penalty) / 2) = b.

    Every problem has a . clip(reference) < b; a row that the box can meet has an infinite penalty (no slack).
    """
    n_batch = reference.shape[0]
    # 0 * inf and x / 0 where a row ignores an input or a bound is infinite: masked below (one errstate for all,
    # as each costs a microsecond or two).
    with np.errstate(divide="ignore", invalid="ignore"):
        # Where entry i of reference + lam a meets its lower and upper bound (inf where a_i = 0 or the bound is),
        # and where the slack starts to take up the rest.
        kinks = np.concatenate([(u_min - reference) / a, (u_max - reference) / a, penalty[:, None]], axis=1)
        kinks = np.where(np.isfinite(kinks) & (kinks > 0), kinks, np.inf)
        lams = np.sort(np.concatenate([np.zeros((n_batch, 1)), kinks], axis=1), axis=1)  # (N, 2m + 2)
        at_kinks = np.minimum(np.maximum(reference[:, None, :] + lams[:, :, None] * a[:, None, :], u_min), u_max)
        row_at_kinks = np.where(a[:, None, :] == 0, 0.0, a[:, None, :] * at_kinks).sum(axis=2)
        row_at_kinks += np.maximum(0.0, 0.5 * (lams - penalty[:, None]))
        row_at_kinks = np.where(np.isfinite(lams), row_at_kinks, np.inf)
        # The last kink still below b starts the segment that crosses it (kink 0, lam = 0, always is below).
        segment = (row_at_kinks < b[:, None]).sum(axis=1) - 1
        batch = np.arange(n_batch)
        start = lams[batch, segment]
        end = lams[batch, np.minimum(segment + 1, lams.shape[1] - 1)]
        inside = np.where(np.isfinite(end) & (end > start), 0.5 * (start + end), start + 1.0)
        probe = reference + inside[:, None] * a
        free = (a != 0) & (probe > u_min) & (probe < u_max)
        with_slack = inside > penalty
        at_bound = np.where(free, 0.0, np.minimum(np.maximum(np.where(a == 0, reference, probe), u_min), u_max))
        # On the segment the free entries (and the slack, past its kink) move with lam and the others stay put:
        # a . u(lam) + s(lam) = b is linear in lam there.
        fixed_part = np.where(free, a * reference, a * at_bound).sum(axis=1) - np.where(with_slack, 0.5 * penalty, 0.0)
        gain = np.where(free, a * a, 0.0).sum(axis=1) + np.where(with_slack, 0.5, 0.0)
        # No gain is left only past every kink of a row that the box meets exactly at its best vertex (up to
        # rounding): the answer is that vertex.
        lam = np.where(gain > 0, (b - fixed_part) / np.where(gain > 0, gain, 1.0), 0.0)
        return np.minimum(np.maximum(np.where(free, reference + lam[:, None] * a, at_bound), u_min), u_max)
