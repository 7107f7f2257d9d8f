"""The robust certificate's kernel: backup rollouts that bound every plant of a declared parameter box at once.

The true plant is one of x+ = Ad(theta) x + Bd(theta) u (a linear plant stepped exactly by zero-order hold) with
theta in the box theta_0 +- h; the rollout follows the nominal trajectory and carries, at every sample j, the set

    z_j(theta) in zbar_j + sum_i dtheta_i S_i(j) + Q_j,    |dtheta_i| <= h_i,    |q|_W <= q_j for q in Q_j,

in coordinates z = x - x*(a) shifted to the backup's rest state (an equilibrium of every plant in the box). S_i are
the exact first-order sensitivities to parameter i along the nominal trajectory; q_j bounds everything else (second
order in the box, and the soft saturation's curvature) in the norm |q|_W = sqrt(q' W q).
:mod:`wrappers.robust_certificate` derives the recursion and its bounds; this file only evaluates them, in numba, on
arrays (one compiled module for every plant).
"""

import math

import numpy as np
from numba import njit

CERTIFIED, HORIZON_EXCEEDED, BREACHED = 1, 0, -1  # rollout outcomes (as wrappers.certificate_kernel's)


@njit(cache=True, nogil=True, error_model='numpy')
def soft_saturate(y, half, fraction, out, slope):
    """safe_envs.backup.soft_saturation about 0 (``out``) and its derivative (``slope``), per input."""
    for i in range(y.shape[0]):
        e = y[i]
        if not math.isfinite(half[i]):
            out[i], slope[i] = e, 1.0
            continue
        knee = fraction * half[i]
        if abs(e) <= knee:
            out[i], slope[i] = e, 1.0
        else:
            t = math.tanh((abs(e) - knee) / (half[i] - knee))
            out[i] = (knee + (half[i] - knee) * t) * (1.0 if e > 0 else -1.0)
            slope[i] = 1.0 - t * t


@njit(cache=True, nogil=True, error_model='numpy')
def w_norm(v, w_abs):
    """A bound on |t|_W over every t with |t| <= v entrywise: sqrt(v' |W| v)."""
    total = 0.0
    n = v.shape[0]
    for a in range(n):
        for b in range(n):
            total += v[a] * w_abs[a, b] * v[b]
    return math.sqrt(max(total, 0.0))


@njit(cache=True, nogil=True, error_model='numpy')
def functional_range(c, zbar, S, h, q, c_winv, qbox):
    """(centre, radius) of c' z over the set; ``qbox`` (entrywise bound of q) is used when given (len > 0)."""
    centre = 0.0
    for k in range(c.shape[0]):
        centre += c[k] * zbar[k]
    radius = 0.0
    for i in range(S.shape[0]):
        t = 0.0
        for k in range(c.shape[0]):
            t += c[k] * S[i, k]
        radius += h[i] * abs(t)
    if qbox.shape[0] > 0:
        t = 0.0
        for k in range(c.shape[0]):
            t += abs(c[k]) * qbox[k]
        radius += min(t, c_winv * q)
    else:
        radius += c_winv * q
    return centre, radius


@njit(cache=True, nogil=True, error_model='numpy')
def error_box(S, h, q, winv_diag, qbox, out):
    """Entrywise bound of |z - zbar| over the set."""
    n = out.shape[0]
    for k in range(n):
        t = 0.0
        for i in range(S.shape[0]):
            t += h[i] * abs(S[i, k])
        out[k] = t + (min(qbox[k], winv_diag[k] * q) if qbox.shape[0] > 0 else winv_diag[k] * q)


@njit(cache=True, nogil=True, error_model='numpy')
def sample_clear(zbar, start_abs, S, h, q, qbox, gb, beta, g_winv, margins, dip1, dip2, values):
    """Whether every affine barrier g' z + beta is >= its margin over the whole set at this sample, and >= 0 between
    the last sample and this one; ``values`` holds the barriers' lower bounds at the last sample, and this sample's
    on return. Between samples: a function with |B''| <= c over a period lies above its chord less c dt^2 / 8, and
    c <= dip1 . |z| + dip2 over the period with |z| <= ``start_abs`` entrywise at its start (dip1 and dip2 carry
    dt^2 / 8)."""
    for b in range(gb.shape[0]):
        centre, radius = functional_range(gb[b], zbar, S, h, q, g_winv[b], qbox)
        lower = centre + beta[b] - radius
        dip = dip2[b]
        for k in range(zbar.shape[0]):
            dip += dip1[b, k] * start_abs[k]
        if not (min(lower, values[b]) - dip >= 0.0 and lower >= margins[b]):
            return False
        values[b] = lower
    return True


@njit(cache=True, nogil=True, error_model='numpy')
def coordinate_range(a, b, zbar, S, h, q, c_winv, qbox):
    """(centre, radius) of z_a - z_b over the set (of z_a alone for b < 0); ``c_winv`` is that functional's dual
    W-norm. :func:`functional_range` for the functionals coasting needs, without their vectors."""
    centre = zbar[a] - (zbar[b] if b >= 0 else 0.0)
    radius = 0.0
    for i in range(S.shape[0]):
        radius += h[i] * abs(S[i, a] - (S[i, b] if b >= 0 else 0.0))
    if qbox.shape[0] > 0:
        radius += min(qbox[a] + (qbox[b] if b >= 0 else 0.0), c_winv * q)
    else:
        radius += c_winv * q
    return centre, radius


@njit(cache=True, nogil=True, error_model='numpy')
def coast_clear(zbar, S, h, q, qbox, winv_diag, stretch_winv, pair_winv, xstar, m_lo, m_hi, k_lo, k_hi, gamma,
                beta0, prefix, w_lo, w_hi, margins):
    """Whether coasting (u = 0 from here on) keeps every barrier >= its margin forever, for every plant of the box.

    The state's first N entries are the carts' positions, the next N their velocities. Under free motion each true
    chain keeps its momentum and its energy in its centre-of-mass frame E_def, so for a barrier
    g' x + beta0 = gamma x_cm + beta0 - sum_l H_l d_l (d_l the stretch of spring l, H_l = prefix_l - gamma w_l,
    w_l the share of the mass in carts 1..l): the centre of mass never moves toward the limit when gamma * momentum
    >= 0, and |sum H_l d_l| <= sqrt(sum H_l^2 / k_l) sqrt(2 E_def). Every term is bounded over the set and box."""
    n_carts = m_lo.shape[0]
    v_lo, v_hi = np.empty(n_carts), np.empty(n_carts)
    for i in range(n_carts):
        centre, radius = coordinate_range(n_carts + i, -1, zbar, S, h, q, winv_diag[n_carts + i], qbox)
        v_lo[i], v_hi[i] = centre - radius, centre + radius
    for b in range(gamma.shape[0]):
        g = gamma[b]
        if g != 0.0:
            # gamma * momentum >= 0 for every mass in the box and velocity in the set (checked first: it is what
            # fails while the backup still moves the chain toward the limit)
            worst = 0.0
            for i in range(n_carts):
                v = v_hi[i] if g < 0.0 else v_lo[i]
                worst += max(m_lo[i] * v, m_hi[i] * v) if g < 0.0 else min(m_lo[i] * v, m_hi[i] * v)
            if (g < 0.0 and not worst <= 0.0) or (g > 0.0 and not worst >= 0.0):
                return False
    x_lo, x_hi = np.empty(n_carts), np.empty(n_carts)
    for i in range(n_carts):
        centre, radius = coordinate_range(i, -1, zbar, S, h, q, winv_diag[i], qbox)
        x_lo[i], x_hi[i] = xstar[i] + centre - radius, xstar[i] + centre + radius
    # The kinetic part of E_def, sum_i m_i (v_i - v_cm)^2 / 2 = sum_(i<j) m_i m_j (v_i - v_j)^2 / (2 M): each
    # coefficient m_i m_j / M grows with m_i and m_j and falls with the other masses, so it is largest at their
    # corner. The whole kinetic energy bounds it too; the smaller bound is kept.
    kinetic = 0.0
    for i in range(n_carts):
        kinetic += 0.5 * m_hi[i] * max(v_lo[i] * v_lo[i], v_hi[i] * v_hi[i])
    relative = 0.0
    pair = 0
    for i in range(n_carts):
        for j in range(i + 1, n_carts):
            centre, radius = coordinate_range(n_carts + i, n_carts + j, zbar, S, h, q, pair_winv[pair], qbox)
            dv = max(abs(centre - radius), abs(centre + radius))
            total = m_hi[i] + m_hi[j]
            for other in range(n_carts):
                if other != i and other != j:
                    total += m_lo[other]
            relative += 0.5 * m_hi[i] * m_hi[j] / total * dv * dv
            pair += 1
    energy = min(kinetic, relative)
    for spring in range(n_carts - 1):
        centre, radius = coordinate_range(spring + 1, spring, zbar, S, h, q, stretch_winv[spring], qbox)
        d = max(abs(centre - radius), abs(centre + radius))
        energy += 0.5 * k_hi[spring] * d * d
    if not math.isfinite(energy):
        return False
    for b in range(gamma.shape[0]):
        g = gamma[b]
        # gamma x_cm at its worst over the masses' vertices (a weighted mean is extreme at a vertex)
        worst_cm = math.inf
        for vertex in range(1 << n_carts):
            total_m, total_mx = 0.0, 0.0
            for i in range(n_carts):
                m = m_hi[i] if (vertex >> i) & 1 else m_lo[i]
                total_m += m
                total_mx += m * (x_hi[i] if g < 0.0 else x_lo[i])
            worst_cm = min(worst_cm, g * total_mx / total_m)
        compliance = 0.0
        for spring in range(n_carts - 1):
            H = max(abs(prefix[b, spring] - g * w_lo[spring]), abs(prefix[b, spring] - g * w_hi[spring]))
            compliance += H * H / k_lo[spring]
        if not (worst_cm + beta0[b] - math.sqrt(2.0 * energy * compliance) >= margins[b]):
            return False
    return True


@njit(cache=True, nogil=True, error_model='numpy')
def first_step(z0, u0, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen, eps, zbar, S, qbox):
    """The set after one period under the known input u0 from the state read as z0, the true one within ``eps``
    of it (entrywise): zbar, S (the parameters' sensitivities, then one row per read entry ``gen`` with a non-zero
    error, its column of Ad) and the entrywise remainder bound qbox, written in place."""
    n, m, p = z0.shape[0], u0.shape[0], sens_a.shape[0]
    for k in range(n):
        t = 0.0
        r = 0.0
        for c in range(n):
            t += ad[k, c] * z0[c]
            r += rem_a[k, c] * (abs(z0[c]) + eps[c])
        for c in range(m):
            t += bd[k, c] * u0[c]
            r += rem_b[k, c] * abs(u0[c])
        for i in range(p):  # a parameter's error times the reading's: second order
            for g in range(gen.shape[0]):
                r += h[i] * eps[gen[g]] * abs(sens_a[i, k, gen[g]])
        zbar[k], qbox[k] = t, r
    for i in range(p):
        for k in range(n):
            t = 0.0
            for c in range(n):
                t += sens_a[i, k, c] * z0[c]
            for c in range(m):
                t += sens_b[i, k, c] * u0[c]
            S[i, k] = t
    for g in range(gen.shape[0]):
        for k in range(n):
            S[p + g, k] = ad[k, gen[g]]


@njit(cache=True, nogil=True, error_model='numpy')
def one_step_box(z0, u0, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen, eps, winv_diag):
    """(centre, radius): the entrywise box of every next state of the box's plants from every state within ``eps``
    of z0, under u0 (the mismatch monitor's set, before the next reading's own error)."""
    n = z0.shape[0]
    zbar, S, qbox = np.empty(n), np.empty((h.shape[0], n)), np.empty(n)
    first_step(z0, u0, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen, eps, zbar, S, qbox)
    radius = np.empty(n)
    error_box(S, h, 0.0, winv_diag, np.empty(0), radius)  # the first-order part; the remainder is qbox itself
    for k in range(n):
        radius[k] += qbox[k]
    return zbar, radius


@njit(cache=True, nogil=True, error_model='numpy')
def robust_rollout(z0, u0, xstar, beta, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen, eps, gain, half, fraction,
                   curvature, w_abs, winv_diag, stretch_winv, pair_winv, slope_grid, slope_norms, coupling, gb, g_winv,
                   margins, dip1, dip2, m_lo, m_hi, k_lo, k_hi, gamma, beta0, prefix, w_lo, w_hi, max_steps):
    """(outcome, steps) of the plan that applies u0 at z0 for one period, then the backup u = sat(-K z) for
    ``steps`` periods, then coasts (u = 0): CERTIFIED once the coast is clear at a sample with every barrier >= its
    margin at every sample and >= 0 between them, for every plant of the box; BREACHED at the first sample or
    period where a bound fails (nan counts); HORIZON_EXCEEDED after ``max_steps`` backup periods.

    z0 is the state as read, less the rest state ``xstar``, and ``beta`` the barriers' offsets in those coordinates;
    the true state is within ``eps`` of the reading (entrywise), and the backup law reads every state with such an
    error too: ``h`` holds the parameters' half-widths, then the reading's at the entries ``gen``. The arguments
    from ``ad`` to ``w_hi`` are the certificate's, fixed at its construction (``RobustBackupCertificate.
    _constants``), as are :func:`robust_plan`'s."""
    n, m, p, nb = z0.shape[0], u0.shape[0], sens_a.shape[0], gb.shape[0]
    rows = h.shape[0]  # the parameters' sensitivities, then the initial reading error's
    zbar, S, qbox = np.empty(n), np.empty((rows, n)), np.empty(n)
    first_step(z0, u0, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen, eps, zbar, S, qbox)
    q = w_norm(qbox, w_abs)
    no_box = np.empty(0)
    start_values = np.empty(nb)
    for b in range(nb):
        t = beta[b]
        for k in range(n):
            t += gb[b, k] * z0[k] - abs(gb[b, k]) * eps[k]
        start_values[b] = t
    e_box, start_abs, first_box = np.zeros(n), np.empty(n), np.empty(n)
    sens_abs = np.zeros((n, n))  # sum_i h_i |N_i^x|, entrywise
    for i in range(p):
        for k in range(n):
            for c in range(n):
                sens_abs[k, c] += h[i] * abs(sens_a[i, k, c])
    for k in range(n):
        start_abs[k] = abs(z0[k]) + eps[k]
    reading = np.empty(m)  # |K| eps: how far a reading error moves the backup's input argument
    for r in range(m):
        t = 0.0
        for k in range(n):
            t += abs(gain[r, k]) * eps[k]
        reading[r] = t
    if not sample_clear(zbar, start_abs, S, h, q, qbox, gb, beta, g_winv, margins, dip1, dip2, start_values):
        return BREACHED, 0
    if coast_clear(zbar, S, h, q, qbox, winv_diag, stretch_winv, pair_winv, xstar, m_lo, m_hi, k_lo, k_hi, gamma,
                   beta0, prefix, w_lo, w_hi, margins):
        return CERTIFIED, 0
    y, u, slope = np.empty(m), np.empty(m), np.empty(m)
    dy, du, rho, source = np.empty(m), np.empty(m), np.empty(m), np.empty(n)
    new_zbar, new_S, ks = np.empty(n), np.empty((rows, n)), np.empty(m)
    box = qbox  # the entrywise bound of q is known after the first step only
    for j in range(max_steps):
        error_box(S, h, q, winv_diag, box, e_box)
        for c in range(n):
            t = 0.0
            for other in range(rows):
                t += h[other] * abs(S[other, c])
            first_box[c] = t
        for k in range(n):
            start_abs[k] = abs(zbar[k]) + e_box[k]
        # the nominal backup input and how far the true one can be from it
        for r in range(m):
            t = 0.0
            s = 0.0
            for k in range(n):
                t -= gain[r, k] * zbar[k]
                s += abs(gain[r, k]) * e_box[k]
            y[r] = t
            dy[r] = s + reading[r]
        soft_saturate(y, half, fraction, u, slope)
        for r in range(m):
            du[r] = min(dy[r], 2.0 * half[r])
            # sat is linear up to the knee: from within it, the remainder is the excess beyond the knee's
            knee = fraction * half[r]
            reach = dy[r] if abs(y[r]) > knee else max(0.0, abs(y[r]) + dy[r] - knee)
            rho[r] = min(0.5 * curvature[r] * reach * reach, du[r] + slope[r] * dy[r])
        # the second-order sources, entrywise
        for k in range(n):
            t = 0.0
            for c in range(n):
                t += rem_a[k, c] * (abs(zbar[c]) + e_box[c])
            for c in range(m):
                # the reading error's input, sat'(y) K e (first order, new at each period), and the rest
                t += abs(bd[k, c]) * (rho[c] + slope[c] * reading[c]) + rem_b[k, c] * (abs(u[c]) + du[c])
                for i in range(p):
                    t += h[i] * abs(sens_b[i, k, c]) * du[c]
            # the products dtheta_i N_i^x (sum_l dtheta_l S_l): entrywise at most (sum_i h_i |N_i^x|) times the
            # first-order part's box, sum_l h_l |S_l|. Against the pairwise sums sum_i sum_l h_i h_l |N_i S_l|
            # it costs a fifth (they took two fifths of a period) and certifies 0.3-0.5 % fewer of the rollouts
            # from the battery's states
            for c in range(n):
                t += sens_abs[k, c] * first_box[c]
            source[k] = t
        # the slope's norm bound: piecewise linear between grid points (the norm is convex in the slope)
        if slope_grid.shape[0] > 1:
            s = slope[0]
            cell = min(int(s * (slope_grid.shape[0] - 1)), slope_grid.shape[0] - 2)
            frac = (s - slope_grid[cell]) / (slope_grid[cell + 1] - slope_grid[cell])
            growth = slope_norms[cell] + frac * (slope_norms[cell + 1] - slope_norms[cell])
        else:
            growth = slope_norms[0]
        q = growth * q + coupling * q + w_norm(source, w_abs)
        # the nominal step and the sensitivities' (S' = J S + N z + M u, J = Ad - Bd diag(slope) K)
        for k in range(n):
            t = 0.0
            for c in range(n):
                t += ad[k, c] * zbar[c]
            for c in range(m):
                t += bd[k, c] * u[c]
            new_zbar[k] = t
        for i in range(rows):
            for r in range(m):
                t = 0.0
                for c in range(n):
                    t += gain[r, c] * S[i, c]
                ks[r] = slope[r] * t
            for k in range(n):
                t = 0.0
                for c in range(n):
                    t += ad[k, c] * S[i, c]
                for c in range(m):
                    t -= bd[k, c] * ks[c]
                if i < p:  # a parameter's own forcing (the initial reading error has none)
                    for c in range(n):
                        t += sens_a[i, k, c] * zbar[c]
                    for c in range(m):
                        t += sens_b[i, k, c] * u[c]
                new_S[i, k] = t
        zbar[:] = new_zbar
        S[:, :] = new_S
        box = no_box
        if not sample_clear(zbar, start_abs, S, h, q, box, gb, beta, g_winv, margins, dip1, dip2, start_values):
            return BREACHED, j + 1
        if coast_clear(zbar, S, h, q, box, winv_diag, stretch_winv, pair_winv, xstar, m_lo, m_hi, k_lo, k_hi,
                       gamma, beta0, prefix, w_lo, w_hi, margins):
            return CERTIFIED, j + 1
    return HORIZON_EXCEEDED, max_steps


@njit(cache=True, nogil=True, error_model='numpy')
def robust_plan(x, u0, held, has_held, nearest, offsets, rest, away, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen,
                eps, gain, half, fraction, curvature, w_abs, winv_diag, stretch_winv, pair_winv, slope_grid,
                slope_norms, coupling, gb, g_winv, margins, dip1, dip2, m_lo, m_hi, k_lo, k_hi, gamma, beta0, prefix,
                w_lo, w_hi, max_steps):
    """(outcome, steps, anchor) of the first certified of the plans that apply u0 at the state read as x: for the
    standing plan's anchor ``held`` (when ``has_held``), then for the rest positions ``nearest`` + ``away`` times
    each of ``offsets`` (:meth:`wrappers.robust_certificate.RobustBackupCertificate._anchor_candidates`). The first
    tried's when none is certified. One rest position: x*(a) = a ``rest``."""
    n = x.shape[0]
    xstar, z0, beta = np.empty(n), np.empty(n), np.empty(gb.shape[0])
    first_outcome, first_steps, first_anchor = 0, 0, 0.0
    tried = 0
    for c in range(-1, offsets.shape[0]):
        if c < 0:
            if not has_held:
                continue
            anchor = held
        else:
            anchor = nearest + away * offsets[c]
            if has_held and anchor == held:
                continue
        for k in range(n):
            xstar[k] = rest[k] * anchor
            z0[k] = x[k] - xstar[k]
        for b in range(gb.shape[0]):
            t = 0.0
            for k in range(n):
                t += gb[b, k] * xstar[k]
            beta[b] = beta0[b] + t
        outcome, steps = robust_rollout(z0, u0, xstar, beta, ad, bd, sens_a, sens_b, rem_a, rem_b, h, gen, eps,
                                        gain, half, fraction, curvature, w_abs, winv_diag, stretch_winv, pair_winv,
                                        slope_grid, slope_norms, coupling, gb, g_winv, margins, dip1, dip2, m_lo,
                                        m_hi, k_lo, k_hi, gamma, beta0, prefix, w_lo, w_hi, max_steps)
        if tried == 0:
            first_outcome, first_steps, first_anchor = outcome, steps, anchor
        tried += 1
        if outcome == CERTIFIED:
            return outcome, steps, anchor
    return first_outcome, first_steps, first_anchor
