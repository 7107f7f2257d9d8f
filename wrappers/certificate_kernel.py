"""The certificate's kernel: the backup rollouts and the decision's compiled parts, in numba.

This file is a template as much as a module. Each certificate's generated module (:mod:`wrappers.certificate_codegen`)
is the plant's own functions, printed from sympy, followed by this file's source, so that numba compiles both as
one module and inlines across them. The names below that this file does not define come from that generated part:

- ``step_into(x, u, out, work)``, ``step(x, u)``: the environment's integrator over one control period;
- ``law_into(x, a, out)``, ``brake_into(x, a, out)``: the backup law on its set S(a), its braking law outside;
- ``lyapunov(x, a)``, ``level(a)``: V and the level c(a) of S(a) = {V <= c(a)};
- ``anchors_into(x, out)``: the candidate anchors (``N_CANDIDATES`` of ``N_ANCHOR`` entries) for a plan from x;
- ``barriers_into(x, out)``, ``rates_into(x, u, out)``: every barrier and its rate under a held input;
- ``DT``: the control period [s].

Imported on its own (as linters and coverage read it) it defines the dispatchers and compiles nothing.
"""

# ruff: noqa: F821 - the plant's functions are defined by the generated part of each module (see above)
# The decorator of every function (also printed by the code generator): numpy's error model, so that a division by
# zero gives inf or nan, which every check here counts as unsafe, rather than raising from inside a rollout;
# without Python's checks the arm's rollout step is about twice as fast (benchmarks/rollout_compilers.py). Not
# fastmath: it would let the compiler assume no nan and drop those checks.

import math

import numpy as np
from numba import njit

CERTIFIED, HORIZON_EXCEEDED, BREACHED = 1, 0, -1  # rollout outcomes


@njit(cache=True, nogil=True, error_model='numpy')
def saturate_into(z, centre, half, fraction):
    """safe_envs.backup.soft_saturation, in place."""
    for i in range(z.shape[0]):
        if math.isfinite(half[i]):
            e = z[i] - centre[i]
            knee = fraction * half[i]
            if abs(e) > knee:
                outer = knee + (half[i] - knee) * math.tanh((abs(e) - knee) / (half[i] - knee))
                e = outer if e > 0 else -outer
            z[i] = centre[i] + e


@njit(cache=True, nogil=True, error_model='numpy')
def backup_law_into(x, a, c, out):
    """The backup's law on its set S(a, c) = {V <= c}, its braking law outside."""
    if lyapunov(x, a) <= c:
        law_into(x, a, out)
    else:
        brake_into(x, a, out)


@njit(cache=True, nogil=True, error_model='numpy')
def saturated_law(x, a, centre, half, fraction):
    """The backup action at x for anchor a, through safe_envs.backup.soft_saturation."""
    z = np.empty(centre.shape[0])
    backup_law_into(x, a, level(a), z)
    saturate_into(z, centre, half, fraction)
    return z


@njit(cache=True, nogil=True, error_model='numpy')
def hermite_minimum(b0, r0, b1, r1):
    """The least value over one control period of the cubic Hermite interpolant of a barrier through its values b0,
    b1 and rates r0, r1 [per s] at the period's ends (nan if any is not finite)."""
    if not (math.isfinite(b0) and math.isfinite(b1) and math.isfinite(r0) and math.isfinite(r1)):
        return math.nan
    d0, d1 = DT * r0, DT * r1
    # H(s) = b0 + d0 s + c2 s^2 + c3 s^3 on s in [0, 1]
    c2 = 3.0 * (b1 - b0) - 2.0 * d0 - d1
    c3 = 2.0 * (b0 - b1) + d0 + d1
    lowest = min(b0, b1)
    qa, qb, qc = 3.0 * c3, 2.0 * c2, d0  # H'(s) = qa s^2 + qb s + qc
    if qa == 0.0:
        roots = (-qc / qb if qb != 0.0 else -1.0, -1.0)
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            roots = (-1.0, -1.0)
        else:
            root = math.sqrt(disc)
            roots = ((-qb - root) / (2.0 * qa), (-qb + root) / (2.0 * qa))
    for s in roots:
        if 0.0 < s < 1.0:
            lowest = min(lowest, b0 + s * (d0 + s * (c2 + s * c3)))
    return lowest


@njit(cache=True, nogil=True, error_model='numpy')
def interval_clear(x, nxt, u, b0, b1, r0, r1):
    """Whether every barrier's Hermite interpolant over the period from x to nxt under u stays >= 0 (b0, b1: the
    barriers at x and nxt, given; r0, r1: scratch for their rates)."""
    rates_into(x, u, r0)
    rates_into(nxt, u, r1)
    for i in range(b0.shape[0]):
        if not (hermite_minimum(b0[i], r0[i], b1[i], r1[i]) >= 0.0):
            return False
    return True


@njit(cache=True, nogil=True, error_model='numpy')
def rollout_with(x0, a, c, margins, max_steps, centre, half, fraction, between, x, nxt, work, u, b):
    """(outcome, steps) of the backup from x0 for anchor a: CERTIFIED (1) once V <= c with every barrier >= its
    margin at every sample so far (and, with ``between``, every interpolant between samples >= 0), BREACHED (-1) at
    the first sample below a margin (nan counts) or period whose interpolant dips below 0, else HORIZON_EXCEEDED
    (0). x, nxt, work, u and b (shape (4, number of barriers)) are scratch arrays (reused across a batch)."""
    x[:] = x0
    here, there, r0, r1 = b[0], b[1], b[2], b[3]
    barriers_into(x, here)
    for j in range(max_steps + 1):
        for i in range(here.shape[0]):
            if not (here[i] >= margins[i]):
                return BREACHED, j
        if lyapunov(x, a) <= c:
            return CERTIFIED, j
        if j == max_steps:
            break
        brake_into(x, a, u)  # V > c here: the braking law
        saturate_into(u, centre, half, fraction)
        step_into(x, u, nxt, work)
        barriers_into(nxt, there)
        if between and not interval_clear(x, nxt, u, here, there, r0, r1):
            return BREACHED, j + 1
        x, nxt = nxt, x
        here, there = there, here
    return HORIZON_EXCEEDED, max_steps


@njit(cache=True, nogil=True, error_model='numpy')
def rollout(x0, a, c, margins, max_steps, centre, half, fraction, between):
    """rollout_with, with its own scratch arrays."""
    n = x0.shape[0]
    return rollout_with(x0, a, c, margins, max_steps, centre, half, fraction, between, np.empty(n), np.empty(n),
                        np.empty((5, n)), np.empty(centre.shape[0]), np.empty((4, margins.shape[0])))


@njit(cache=True, nogil=True, error_model='numpy')
def certify_state_with(x0, margins, max_steps, centre, half, fraction, between, candidates, a, x, nxt, work, u, b):
    """(outcome, steps) of a plan that starts at x0 itself, its anchor written into a: the first candidate anchor
    whose rollout is certified (steps summed over the candidates tried), else the first candidate."""
    anchors_into(x0, candidates)
    total = 0
    outcome = 0
    for k in range(N_CANDIDATES):
        for i in range(N_ANCHOR):
            a[i] = candidates[k * N_ANCHOR + i]
        outcome, steps = rollout_with(x0, a, level(a), margins, max_steps, centre, half, fraction, between, x, nxt,
                                      work, u, b)
        total += steps
        if outcome == 1:
            return outcome, total
    for i in range(N_ANCHOR):
        a[i] = candidates[i]
    return outcome, total


@njit(cache=True, nogil=True, error_model='numpy')
def certify_state(x, margins, max_steps, centre, half, fraction, between):
    """(outcome, steps, anchor) of a plan that starts at x itself."""
    n = x.shape[0]
    a = np.empty(N_ANCHOR)
    outcome, steps = certify_state_with(x, margins, max_steps, centre, half, fraction, between,
                                        np.empty(N_ANCHOR * N_CANDIDATES), a, np.empty(n), np.empty(n),
                                        np.empty((5, n)), np.empty(centre.shape[0]), np.empty((4, margins.shape[0])))
    return outcome, steps, a


@njit(cache=True, nogil=True, error_model='numpy')
def first_period_clear(x, u, start, b):
    """Whether the period from x to start = step(x, u) keeps every barrier's interpolant >= 0 (b: (4, nb) scratch)."""
    barriers_into(x, b[0])
    barriers_into(start, b[1])
    return interval_clear(x, start, u, b[0], b[1], b[2], b[3])


@njit(cache=True, nogil=True, error_model='numpy')
def certify_action(x, u, margins, max_steps, centre, half, fraction, between):
    """(outcome, steps, anchor) of the plan that applies u at x, then the backup from the next state."""
    start = step(x, u)
    if between and not first_period_clear(x, u, start, np.empty((4, margins.shape[0]))):
        return BREACHED, 0, anchors(start)[:N_ANCHOR].copy()
    return certify_state(start, margins, max_steps, centre, half, fraction, between)


@njit(cache=True, nogil=True, error_model='numpy')
def certify_actions(states, actions, margins, max_steps, centre, half, fraction, between):
    """certify_action for each row of states and actions, with one set of scratch arrays."""
    count, n = states.shape
    outcomes = np.empty(count, dtype=np.int64)
    steps = np.empty(count, dtype=np.int64)
    anchors = np.empty((count, N_ANCHOR))
    candidates = np.empty(N_ANCHOR * N_CANDIDATES)
    start, x, nxt, work = np.empty(n), np.empty(n), np.empty(n), np.empty((5, n))
    u, b = np.empty(centre.shape[0]), np.empty((4, margins.shape[0]))
    for k in range(count):
        step_into(states[k], actions[k], start, work)
        if between and not first_period_clear(states[k], actions[k], start, b):
            outcomes[k], steps[k] = -1, 0
            anchors_into(start, candidates)
            anchors[k] = candidates[:N_ANCHOR]
            continue
        outcomes[k], steps[k] = certify_state_with(start, margins, max_steps, centre, half, fraction, between,
                                                   candidates, anchors[k], x, nxt, work, u, b)
    return outcomes, steps, anchors


@njit(cache=True, nogil=True, error_model='numpy')
def plan_barriers(x, u, a, centre, half, fraction, out):
    """The barriers at every sample of the plan that applies u at x, then the backup for anchor a (its braking law
    outside S(a), its law inside) every period: out, shape (periods + 1, number of barriers), row 0 after u."""
    n = x.shape[0]
    y, nxt, work, v = np.empty(n), np.empty(n), np.empty((5, n)), np.empty(centre.shape[0])
    step_into(x, u, y, work)
    c = level(a)
    barriers_into(y, out[0])
    for j in range(out.shape[0] - 1):
        backup_law_into(y, a, c, v)
        saturate_into(v, centre, half, fraction)
        step_into(y, v, nxt, work)
        barriers_into(nxt, out[j + 1])
        y, nxt = nxt, y


@njit(cache=True, nogil=True, error_model='numpy')
def backup_actions(states, anchors, centre, half, fraction):
    """The saturated backup action for each row of states and anchors."""
    out = np.empty((states.shape[0], centre.shape[0]))
    for k in range(states.shape[0]):
        out[k] = saturated_law(states[k], anchors[k], centre, half, fraction)
    return out
