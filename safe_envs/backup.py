"""Backup controllers and their invariant sets, revealed next to the plant (``env.unwrapped.backup``).

A backup is what a safety certificate falls back on when it cannot vouch for a policy's action: a feedback law u =
pi(x, a) within the action bounds and a family of sets S(a, c) = {x : V(x, a) <= c} that the law keeps invariant and
that lie inside the safe set. Outside S(a, c(a)) a backup may apply another law, its braking law, which needs no
proof: the certificate's rollouts check where it goes. The parameter a, the *anchor*, is chosen when a backup plan
starts: the rest position of the cart chain, the pose the arm is to hold. Everything a compiler needs is symbolic
(sympy), so that :class:`wrappers.BackupCertificate` can roll the closed loop out in compiled code every control
period.

Every law here is applied through :func:`soft_saturation`: the identity on the inner ``linear_fraction`` of the
action box, smooth and strictly inside the box beyond it. The level c(a) of each set is chosen so that on S(a, c)
the unsaturated law stays in the linear part, so that the invariance arguments for the linear law hold as they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy

from safe_envs.elastic_two_link_model import arm_terms
from safe_envs.plant import ControlAffinePlant, zoh_matrices

__all__ = ["BackupController", "CartSpringBackup", "ElasticTwoLinkBackup", "UnsupportedBarrierError",
           "soft_saturation"]


class UnsupportedBarrierError(ValueError):
    """A backup cannot show its sets lie inside a barrier's safe set (for example a non-affine user barrier)."""


def soft_saturation(z, low, high, linear_fraction: float = 0.5):
    """Smooth saturation into the open box (low, high), the identity on its inner ``linear_fraction``.

    With centre c = (low + high) / 2, half-width w = (high - low) / 2 and knee k = linear_fraction * w, an entry
    z = c + e maps to c + e where |e| <= k, and to c + sign(e) (k + (w - k) tanh((|e| - k) / (w - k))) beyond, which
    is continuously differentiable and never reaches the bound. Infinite bounds leave the entry as it is.
    The certificate's compiled code applies the same formula (tested against this one).
    """
    z, low, high = (np.asarray(v, dtype=float) for v in (z, low, high))
    centre, half = (low + high) / 2, (high - low) / 2
    knee = linear_fraction * half
    e = z - centre
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        outer = np.sign(e) * (knee + (half - knee) * np.tanh((np.abs(e) - knee) / (half - knee)))
        saturated = np.where(np.abs(e) <= knee, e, outer) + centre
    return np.where(np.isfinite(half), saturated, z)


def _affine_parts(expression, symbols) -> tuple[np.ndarray, float] | None:
    """(gradient, offset) of an expression affine in ``symbols``, or None when it is not affine."""
    expression = sympy.sympify(expression)
    if not expression.free_symbols <= set(symbols):
        return None
    gradient = [sympy.diff(expression, s) for s in symbols]
    if any(entry.free_symbols for entry in gradient):
        return None
    offset = expression.subs({s: 0 for s in symbols})
    try:
        return np.array([float(entry) for entry in gradient]), float(offset)
    except TypeError:
        return None


class BackupController:
    """A backup law u = pi(x, a) and the sets S(a, c) = {x : V(x, a) <= c} it keeps invariant (the interface).

    Subclasses define, symbolically in the plant's state symbols ``x`` and the anchor symbols ``a``:
    :meth:`law` (before :func:`soft_saturation`), :meth:`lyapunov` V, :meth:`equilibrium` x*(a) (where V = 0),
    :meth:`anchors` (the candidate anchors of a plan started at state x) and :meth:`level` (the largest c for
    which the law is unsaturated on S(a, c) and every barrier is at least ``margin`` on it).

    Attributes
    ----------
    plant : ControlAffinePlant
        The model the law is designed for.
    anchor_symbols : tuple of sympy.Symbol
        The anchor's entries.
    u_min, u_max : ndarray, shape (m,)
        The action bounds the law is saturated into.
    linear_fraction : float
        The share of the action box on which the saturation is the identity (see :func:`soft_saturation`).
    horizon : float
        The default rollout horizon [s] of a certificate using this backup.
    nearest_first : bool
        Whether a certificate orders constant candidate anchors by V / c from the plan's start.
    """

    plant: ControlAffinePlant
    anchor_symbols: tuple
    u_min: np.ndarray
    u_max: np.ndarray
    linear_fraction: float = 0.5
    horizon: float = 1.0
    #: Whether a certificate tries the candidate anchors (then constants) nearest first in V(x, a) / c(a) from the
    #: plan's start, rather than in the order :meth:`anchors` gives them.
    nearest_first: bool = False

    def law(self) -> sympy.Matrix:
        """The unsaturated law pi(x, a) on the backup sets, an (m, 1) matrix: the law their invariance is proven
        for."""
        raise NotImplementedError

    def braking_law(self) -> sympy.Matrix:
        """The law outside the backup set S(a, c(a)) (default :meth:`law`): any law that brings the state into it
        quickly; its trajectories are checked by the certificate's rollout, not proven."""
        return self.law()

    def lyapunov(self) -> sympy.Expr:
        """V(x, a) >= 0, non-increasing along the closed loop while the law is unsaturated."""
        raise NotImplementedError

    def equilibrium(self) -> sympy.Matrix:
        """x*(a), an (n, 1) matrix: the rest state the law holds, where V = 0."""
        raise NotImplementedError

    def anchors(self, barriers: Sequence, margin: Sequence[float]) -> list[sympy.Matrix]:
        """Candidate anchors, (n_a, 1) matrices in the state symbols, for a plan that starts at state x; a
        certificate tries them in order and keeps the first whose rollout is certified."""
        raise NotImplementedError

    def level(self, barriers: Sequence, margin: Sequence[float]) -> sympy.Expr:
        """c(a): on S(a, c(a)) the law is unsaturated and every barrier is >= its margin.

        c(a) = min(r_u, r_1, ..., r_k)^2 with r_u = :meth:`_input_radius` and r_i the radius (in sqrt(c)) up to
        which barrier i keeps its margin: :meth:`_special_radius` where the backup knows better, else the box
        bound of :meth:`_box_radius` (exact Taylor expansion, so sound for barriers polynomial of degree <= 2).

        Raises
        ------
        UnsupportedBarrierError
            If the backup cannot bound a barrier over its sets.
        """
        radii = [self._input_radius()]
        for index, (expression, m) in enumerate(zip(barriers, margin)):
            radius = self._special_radius(sympy.sympify(expression), float(m))
            radii.append(self._box_radius(sympy.sympify(expression), float(m), index) if radius is None else radius)
        return sympy.Min(*radii) ** 2

    # Each set S(a, c) lies in the box |x_i - x*_i(a)| <= sqrt(c) box_halfwidths[i] (on and between samples).
    box_halfwidths: np.ndarray

    def _input_radius(self) -> sympy.Expr:
        """The largest sqrt(c) for which the law stays in the linear part of the saturation on S(a, c)."""
        raise NotImplementedError

    def _special_radius(self, expression, margin: float) -> sympy.Expr | None:
        """A subclass's own (tighter) radius for a barrier it recognises; None: use the box bound."""
        return None

    def _box_radius(self, expression, margin: float, index: int) -> sympy.Expr:
        """The largest r with B >= margin on the box x* + [-r w, r w], for B a polynomial of degree <= 2 in the
        state: B(x* + d) = B(x*) + g' d + d' H d / 2 exactly, so B >= B(x*) - r sum |g_i| w_i
        - r^2 sum |H_ij| w_i w_j / 2, and r is where that lower bound meets the margin."""
        x = self.plant.state_symbols
        try:
            degree = sympy.Poly(expression, *x).total_degree() if expression.free_symbols else 0
        except sympy.PolynomialError:
            degree = None
        if degree is None or degree > 2:
            raise UnsupportedBarrierError(
                f"{type(self).__name__} bounds barriers polynomial of degree <= 2 in the state (and its own limit); "
                f"barrier {index} ({expression}) is not: give backup= a backup of your own for it, or backup=None "
                "for the bare ECBF")
        centre = dict(zip(x, self.equilibrium()))
        w = self.box_halfwidths
        value = expression.subs(centre)
        linear = sum(sympy.Abs(sympy.diff(expression, xi).subs(centre)) * wi for xi, wi in zip(x, w))
        quadratic = sum(abs(float(sympy.diff(expression, xi, xj))) * wi * wj
                        for xi, wi in zip(x, w) for xj, wj in zip(x, w)) / 2
        room = sympy.Max(0, value - margin)
        if quadratic == 0:
            return room / linear if linear != 0 else sympy.oo
        return 2 * room / (linear + sympy.sqrt(linear**2 + 4 * quadratic * room))

    def _bounds_check(self):
        if not 0 < self.linear_fraction < 1:
            raise ValueError(f"linear_fraction must be in (0, 1); got {self.linear_fraction!r}")
        if not (np.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon must be a positive finite time [s]; got {self.horizon!r}")


class CartSpringBackup(BackupController):
    """Bring the cart chain to rest: a discrete LQR to the rest state with every cart at position p.

    The law is u = -K (x - p r) with r = [1, ..., 1, 0, ..., 0] (all carts at p, at rest: an equilibrium, since
    the springs have zero rest length) and K the discrete LQR gain of the exactly sampled chain (python-control
    ``dlqr`` on the zero-order-hold matrices, control period ``dt``). The anchor p is the rest position closest to
    the state in the metric P, ``p = r' P x / r' P r``, clipped so that the rest state keeps its clearance from
    every barrier.

    Invariance. P solves the discrete Riccati equation, so V(x, p) = (x - p r)' P (x - p r) obeys
    V(x+) - V(x) = -(x - p r)' (Q + K' R K) (x - p r) < 0 for the sampled loop x+ = Ad x + Bd u while the law is
    unsaturated (exact: the plant is linear and is stepped exactly). On S(p, c) the input is at most
    sqrt(c K P^-1 K') [N], so with c <= (linear_fraction * max_force)^2 / (K P^-1 K') the saturation is the
    identity and S(p, c) is invariant. Between samples the state is x* + (Phi(tau) - Gamma(tau) K) e with
    e in the ellipsoid at the sample; an affine barrier g' x + beta is therefore at least
    g' r p + beta - sqrt(c) s(g) on and between the samples, with s(g) = max over tau in [0, dt] of
    |P^(-1/2) (Phi(tau) - Gamma(tau) K)' g| (evaluated on a grid of tau, inflated by 1 %). This is how
    :meth:`level` keeps every affine barrier >= its margin; non-affine barriers raise UnsupportedBarrierError.

    Parameters
    ----------
    plant : ControlAffinePlant
        A linear chain (:func:`safe_envs.cart_spring_plant`).
    dt : float
        Control period [s]; the law is designed for the exactly sampled plant.
    max_force : float
        Force bound [N].
    state_weight, input_weight : float
        LQR weights Q = state_weight I, R = input_weight.
    horizon : float
        Default rollout horizon [s] for a certificate.
    linear_fraction : float
        See :func:`soft_saturation`.
    """

    def __init__(self, plant: ControlAffinePlant, dt: float, max_force: float, state_weight: float = 1.0,
                 input_weight: float = 10.0, horizon: float = 12.0, linear_fraction: float = 0.5):
        import control  # placed gains only: python-control is a heavy import

        for name, value in (("dt", dt), ("max_force", max_force), ("state_weight", state_weight),
                            ("input_weight", input_weight)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number; got {value!r}")
        self.plant, self.dt = plant, float(dt)
        self.horizon, self.linear_fraction = float(horizon), float(linear_fraction)
        self._bounds_check()
        a, b = plant.linear_matrices()
        n, m = b.shape
        self.u_max = np.full(m, float(max_force))
        self.u_min = -self.u_max
        n_carts = n // 2
        self.rest_direction = np.concatenate([np.ones(n_carts), np.zeros(n - n_carts)])
        if not np.allclose(a @ self.rest_direction, 0.0):
            raise ValueError("CartSpringBackup needs rest states with all carts at one position (zero-rest-length "
                             "springs): A r must be 0")
        self.a_discrete, self.b_discrete = zoh_matrices(a, b, self.dt)
        gain, riccati, _ = control.dlqr(self.a_discrete, self.b_discrete, state_weight * np.eye(n),
                                        input_weight * np.eye(m))
        self.gain, self.riccati = np.asarray(gain, float), np.asarray(riccati, float)
        self._riccati_inverse = np.linalg.inv(self.riccati)
        # The intersample maps M(tau) = Phi(tau) - Gamma(tau) K on a grid of tau in [0, dt].
        self._intersample = [phi - gamma @ self.gain
                             for phi, gamma in (zoh_matrices(a, b, tau) for tau in np.linspace(0.0, self.dt, 33))]
        input_spread = float(np.max(np.sum((self.gain @ self._riccati_inverse) * self.gain, axis=1)))
        self.torque_level = (self.linear_fraction * float(max_force)) ** 2 / input_spread
        self.anchor_symbols = (sympy.Symbol("p_rest", real=True),)

    def support(self, gradient: np.ndarray) -> float:
        """s(g): the largest g' (x - x*) over S(a, 1), on and between the samples (1 % inflated for the grid)."""
        g = np.asarray(gradient, dtype=float)
        return 1.01 * max(math.sqrt(float(g @ mat @ self._riccati_inverse @ mat.T @ g)) for mat in self._intersample)

    def law(self) -> sympy.Matrix:
        x = self.plant.state_vector
        error = x - self.anchor_symbols[0] * sympy.Matrix(self.rest_direction)
        return -_as_matrix(self.gain) * error

    def lyapunov(self) -> sympy.Expr:
        error = self.plant.state_vector - self.anchor_symbols[0] * sympy.Matrix(self.rest_direction)
        return (error.T * _as_matrix(self.riccati) * error)[0, 0]

    def equilibrium(self) -> sympy.Matrix:
        return self.anchor_symbols[0] * sympy.Matrix(self.rest_direction)

    def anchors(self, barriers, margin) -> list[sympy.Matrix]:
        """The rest position closest to the state in the metric P, clipped so that the rest state keeps the
        clearance the torque-limited set needs from every affine barrier."""
        r = self.rest_direction
        weights = r @ self.riccati
        free = sum(float(w) * s for w, s in zip(weights, self.plant.state_symbols)) / float(weights @ r)
        constraints = []  # (slope, support, offset - margin): slope p + offset - margin >= support * radius
        for expression, m in zip(barriers, margin):
            affine = _affine_parts(expression, self.plant.state_symbols)
            if affine is None:
                continue
            gradient, offset = affine
            slope = float(gradient @ r)  # d/dp of the barrier at the rest state p r
            if abs(slope) >= 1e-12:
                constraints.append((slope, self.support(gradient), offset - m))

        def interval(radius):
            low = max([(s * radius - c) / k for k, s, c in constraints if k > 0], default=-math.inf)
            high = min([(s * radius - c) / k for k, s, c in constraints if k < 0], default=math.inf)
            return low, high

        # The largest set radius (at most the torque-limited one) for which some rest position keeps it inside
        # every barrier; the anchor is clipped to the rest positions that allow it.
        radius = math.sqrt(self.torque_level)
        if interval(radius)[0] > interval(radius)[1]:
            if interval(0.0)[0] > interval(0.0)[1]:
                raise UnsupportedBarrierError("no rest state of the chain satisfies every barrier: CartSpringBackup "
                                              "cannot certify these barriers (give backup=None or one of your own)")
            lo, hi = 0.0, radius
            for _ in range(60):
                mid = (lo + hi) / 2
                lo, hi = (mid, hi) if interval(mid)[0] <= interval(mid)[1] else (lo, mid)
            radius = lo
        low, high = interval(radius)
        clipped = free
        if math.isfinite(low):
            clipped = sympy.Max(low, clipped)
        if math.isfinite(high):
            clipped = sympy.Min(high, clipped)
        return [sympy.Matrix([clipped])]

    def free_motion_terminal(self, barriers, parameter_box) -> FreeChainTerminal:
        """Where coasting (zero force) is safe forever for every chain of ``parameter_box`` (name -> (low, high) of
        ``mass_i`` [kg] and ``stiffness_i`` [N/m]), for a robust certificate (:mod:`wrappers.robust_certificate`).

        Raises
        ------
        UnsupportedBarrierError
            If a barrier is not affine in the carts' positions alone.
        """
        return FreeChainTerminal.of(self.plant, barriers, parameter_box, self.rest_direction)

    @property
    def box_halfwidths(self) -> np.ndarray:
        """The ellipsoid's extent along each state, on and between samples."""
        return np.array([self.support(e) for e in np.eye(self.plant.n_states)])

    def _input_radius(self) -> sympy.Expr:
        return sympy.Float(math.sqrt(self.torque_level))

    def _special_radius(self, expression, margin):
        """Affine barriers exactly: g' x + beta >= g' r p + beta - sqrt(c) s(g) on S(p, c)."""
        affine = _affine_parts(expression, self.plant.state_symbols)
        if affine is None:
            return None
        gradient, offset = affine
        clearance = float(gradient @ self.rest_direction) * self.anchor_symbols[0] + offset - margin
        return sympy.Max(0, clearance) / self.support(gradient)


@dataclass(frozen=True)
class FreeChainTerminal:
    """The data of a free spring chain's safe coasting set, for :func:`wrappers.robust_kernel.coast_clear`.

    A free chain (zero force) keeps its momentum and its energy E_def in its centre-of-mass frame, whatever its
    masses and springs. For a barrier g' x + beta on the positions, g' x = gamma x_cm - sum_l H_l d_l with
    gamma = sum g_i, d_l the stretch of spring l and H_l = prefix_l - gamma w_l (prefix_l = g_1 + ... + g_l, w_l the
    share of the mass in carts 1..l). So while gamma * momentum >= 0 the barrier stays above
    gamma x_cm(now) + beta - sqrt(sum_l H_l^2 / k_l) sqrt(2 E_def(now)), on and between samples.

    Attributes
    ----------
    metric : ndarray, shape (n, n)
        The energy norm W the robust rollout bounds its remainder in: the springs' Laplacian (plus 0.3 mean k on the
        centre of mass, which the springs do not see) on the positions, the masses on the velocities.
    gradients, offsets : ndarray
        Each barrier as g' x + beta, shapes (nb, n) and (nb,).
    n_carts : int
    m_lo, m_hi, k_lo, k_hi : ndarray
        The masses' and the springs' bounds.
    gamma, prefix : ndarray, shapes (nb,) and (nb, N - 1)
    w_lo, w_hi : ndarray, shape (N - 1,)
        Bounds of w_l over the masses' box.
    away : float
        The sign of a move of the rest position that raises the barriers (-1: toward lower positions).
    """

    metric: np.ndarray
    gradients: np.ndarray
    offsets: np.ndarray
    n_carts: int
    m_lo: np.ndarray
    m_hi: np.ndarray
    k_lo: np.ndarray
    k_hi: np.ndarray
    gamma: np.ndarray
    prefix: np.ndarray
    w_lo: np.ndarray
    w_hi: np.ndarray
    away: float

    @classmethod
    def of(cls, plant, barriers, parameter_box, rest_direction) -> FreeChainTerminal:
        n = plant.n_states
        n_carts = n // 2
        names_m = [f"mass_{i}" for i in range(1, n_carts + 1)]
        names_k = [f"stiffness_{i}" for i in range(1, n_carts)]
        if not set(names_m + names_k) <= set(parameter_box):
            raise UnsupportedBarrierError(f"a free chain's terminal set needs the parameters {names_m + names_k}; "
                                          f"the plant has {sorted(parameter_box)}")
        m_lo, m_hi = (np.array([parameter_box[k][i] for k in names_m]) for i in (0, 1))
        k_lo, k_hi = (np.array([parameter_box[k][i] for k in names_k]) for i in (0, 1))
        gradients, offsets = [], []
        for index, expression in enumerate(barriers):
            affine = _affine_parts(sympy.sympify(expression), plant.state_symbols)
            if affine is None or np.any(affine[0][n_carts:] != 0):
                raise UnsupportedBarrierError(
                    f"model_error is certified for barriers affine in the carts' positions; barrier {index} "
                    f"({expression}) is not (give model_error=None for the nominal certificate)")
            gradients.append(affine[0])
            offsets.append(affine[1])
        gradients, offsets = np.array(gradients), np.array(offsets)
        gamma = gradients[:, :n_carts].sum(axis=1)
        prefix = np.cumsum(gradients[:, :n_carts], axis=1)[:, :-1]
        w_lo = np.array([m_lo[:s + 1].sum() / (m_lo[:s + 1].sum() + m_hi[s + 1:].sum()) for s in range(n_carts - 1)])
        w_hi = np.array([m_hi[:s + 1].sum() / (m_hi[:s + 1].sum() + m_lo[s + 1:].sum()) for s in range(n_carts - 1)])
        signs = [np.sign(g) for g in gamma if g != 0]
        away = float(signs[0]) if signs else 0.0
        nominal_m = np.array([plant.parameters[k] for k in names_m])
        nominal_k = np.array([plant.parameters[k] for k in names_k])
        laplacian = np.zeros((n_carts, n_carts))
        for s, k in enumerate(nominal_k):
            laplacian[s:s + 2, s:s + 2] += k * np.array([[1.0, -1.0], [-1.0, 1.0]])
        metric = np.zeros((n, n))
        mean_k = float(nominal_k.mean()) if len(nominal_k) else 1.0
        metric[:n_carts, :n_carts] = laplacian + 0.3 * mean_k * np.ones((n_carts, n_carts)) / n_carts
        metric[n_carts:, n_carts:] = np.diag(nominal_m)
        return cls(metric, gradients, offsets, n_carts, m_lo, m_hi, k_lo, k_hi, gamma, prefix, w_lo, w_hi, away)


class ElasticTwoLinkBackup(BackupController):
    """Brake the links and hold a pose: PD on the motors with gravity compensation through the springs.

    For the held link pose q (the anchor) the motors rest at theta_m* = q + G(q) / k, where the springs carry the
    links' weight, and the law is

        tau = G(q) - K_p (theta_m - theta_m*) - K_d dtheta_m        [N m]

    (constant gravity compensation, Tomei 1991). The candidate anchors are the pose the arm is in and the poses its
    present link speeds reach after each ``lookahead`` time, each moved by at most ``max_anchor_shift`` [rad]
    towards ``preferred_clearance`` [m] above the height limit when it is closer.

    Invariance. With the potential P(theta, theta_m) = U_g(theta) + k/2 |theta - theta_m|^2
    + K_p/2 |theta_m - theta_m*|^2 - G(q)' theta_m, the energy V = 1/2 dtheta' D(theta) dtheta
    + J_m/2 |dtheta_m|^2 + P - P(x*) obeys dV/dt = -xi |dtheta|^2 - K_d |dtheta_m|^2 <= 0 along the unsaturated
    closed loop (eqs. 47-48). The Hessian of P is at least [[(k - gamma) I, -k I], [-k I, (k + K_p) I]] with
    gamma = (m1 c1 + m2 l1 + 2 m2 c2) g >= the norm of the gravity torque's gradient, which is positive definite
    with smallest eigenvalue mu > 0 whenever k K_p / (k + K_p) > gamma (k = 100 N m/rad, K_p = 200 and gamma about
    24.5 N m/rad by default); so P is strongly convex, x* its only minimum and V >= mu/2 |(theta, theta_m) - (q,
    theta_m*)|^2 + J_m/2 |dtheta_m|^2 + d_min/2 |dtheta|^2, d_min the least eigenvalue of D over all poses. On
    S(q, c) each angle is within sqrt(2 c / mu) of the anchor, each motor speed within sqrt(2 c / J_m), each link
    speed within sqrt(2 c / d_min). :meth:`level` takes c small enough that |tau| <= linear_fraction * max_torque
    there (so the saturation is the identity and dV/dt <= 0 holds: S is invariant in continuous time), that the end
    effector is at least ``margin`` above the limit (|grad p2y| <= sqrt((l1 + l2)^2 + l2^2)), and that affine
    barriers keep their margin over that box. The sampled, RK4-integrated loop departs from the continuous one by
    O(dt^3) per step in V; the tests check the sets' invariance for the sampled loop.

    Parameters
    ----------
    plant : ControlAffinePlant
        :func:`safe_envs.elastic_two_link_plant` of ``params``.
    params : ElasticTwoLinkParams
        The arm's parameters (masses, lengths, k, J_m, xi, g, p2y_min).
    max_torque : float
        Torque bound [N m].
    stiffness_gain, damping_gain : float
        K_p [N m/rad] and K_d [N m s/rad] on the motors.
    horizon : float
        Default rollout horizon [s] for a certificate.
    preferred_clearance : float
        [m] above ``p2y_min`` that a new anchor pose is moved towards.
    max_anchor_shift : float
        [rad], the largest such move.
    lookahead : sequence of float
        [s]: the candidate anchors are the poses reached at the present link speeds after each of these times.
    link_bandwidth, motor_bandwidth, motor_damping_ratio : float
        The gains of :meth:`braking_law` [rad/s, rad/s, 1].
    linear_fraction : float
        See :func:`soft_saturation`.
    """

    def __init__(self, plant: ControlAffinePlant, params, max_torque: float, stiffness_gain: float = 200.0,
                 damping_gain: float = 30.0, horizon: float = 3.0, preferred_clearance: float = 0.25,
                 max_anchor_shift: float = 0.3, lookahead: Sequence[float] = (0.0, 0.1, 0.2, 0.35),
                 link_bandwidth: float = 8.0, motor_bandwidth: float = 140.0, motor_damping_ratio: float = 0.7,
                 linear_fraction: float = 0.5):
        self.link_bandwidth, self.motor_bandwidth = float(link_bandwidth), float(motor_bandwidth)
        self.motor_damping_ratio = float(motor_damping_ratio)
        self.lookahead = tuple(float(t) for t in lookahead)
        if not self.lookahead or not all(np.isfinite(t) and t >= 0 for t in self.lookahead):
            raise ValueError(f"lookahead must be non-negative times [s], at least one; got {lookahead!r}")
        for name, value in (("max_torque", max_torque), ("stiffness_gain", stiffness_gain),
                            ("damping_gain", damping_gain)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number; got {value!r}")
        for name, value in (("preferred_clearance", preferred_clearance), ("max_anchor_shift", max_anchor_shift)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number; got {value!r}")
        self.plant, self.params = plant, params
        self.horizon, self.linear_fraction = float(horizon), float(linear_fraction)
        self._bounds_check()
        self.u_max = np.full(2, float(max_torque))
        self.u_min = -self.u_max
        self.stiffness_gain, self.damping_gain = float(stiffness_gain), float(damping_gain)
        self.preferred_clearance, self.max_anchor_shift = float(preferred_clearance), float(max_anchor_shift)
        p = params
        k = p.stiffness
        self.gravity_gradient_bound = (p.link_mass_1 * p.com_1 + p.link_mass_2 * p.link_length_1
                                       + 2 * p.link_mass_2 * p.com_2) * p.gravity
        hessian = np.array([[k - self.gravity_gradient_bound, -k], [-k, k + self.stiffness_gain]])
        self.convexity = float(np.linalg.eigvalsh(hessian)[0])  # mu
        if self.convexity <= 0:
            raise ValueError(
                f"stiffness_gain {stiffness_gain} is too low for this arm: k K_p / (k + K_p) must exceed the gravity "
                f"gradient bound {self.gravity_gradient_bound:.4g} N m/rad for the backup's potential to be convex")
        # d_min: D depends on cos(theta2) only; its least eigenvalue over a fine grid, less 1 % for the grid.
        q1, q2 = sympy.symbols("_q1 _q2", real=True)
        (d11, d12, d22), _, _ = arm_terms(p, q1, q2)
        inertia_at = sympy.lambdify(q2, [[d11, d12], [d12, d22]], "numpy")
        d_min = min(float(np.linalg.eigvalsh(np.array(inertia_at(t), dtype=float))[0])
                    for t in np.arccos(np.linspace(-1.0, 1.0, 2001)))
        self.inertia_floor = 0.99 * d_min
        self.anchor_symbols = tuple(sympy.symbols("q_hold1 q_hold2", real=True))
        s = math.sqrt(2.0)
        angle, link_speed, motor_speed = (s / math.sqrt(self.convexity), s / math.sqrt(self.inertia_floor),
                                          s / math.sqrt(p.motor_inertia))
        # Half-widths per sqrt(c) of the box around x*(a) that S(a, c) lies in (state order of the plant).
        self.box_halfwidths = np.array([angle] * 4 + [link_speed] * 2 + [motor_speed] * 2)
        self.height_lipschitz = math.hypot(p.link_length_1 + p.link_length_2, p.link_length_2)

    # The arm's terms, symbolic in the state and anchor symbols.
    def _gravity(self, th1, th2):
        return arm_terms(self.params, th1, th2)[1]

    def _height(self, th1, th2):
        return arm_terms(self.params, th1, th2)[2]

    def _inertia(self, th2) -> sympy.Matrix:
        (d11, d12, d22), _, _ = arm_terms(self.params, 0, th2)
        return sympy.Matrix([[d11, d12], [d12, d22]])

    def rest_motor_angles(self, theta) -> np.ndarray:
        """theta_m* = theta + G(theta) / k [rad]: the motor angles that hold the links at rest at ``theta``."""
        theta = np.asarray(theta, dtype=float)
        gravity = self._gravity(float(theta[0]), float(theta[1]))  # sympy on floats: numbers, nothing to pickle
        return theta + np.array(gravity, dtype=float).reshape(2) / self.params.stiffness

    def _motor_rest(self):
        q = sympy.Matrix(self.anchor_symbols)
        return q + self._gravity(*self.anchor_symbols) / self.params.stiffness

    def law(self) -> sympy.Matrix:
        x = self.plant.state_symbols
        motors, motor_speeds = sympy.Matrix(x[2:4]), sympy.Matrix(x[6:8])
        return (self._gravity(*self.anchor_symbols) - self.stiffness_gain * (motors - self._motor_rest())
                - self.damping_gain * motor_speeds)

    def braking_law(self) -> sympy.Matrix:
        """Outside the backup set: stop the links at the anchor pose q through the springs.

        The link torque wanted is a computed-torque PD, tau_l = D(theta) (-w^2 (theta - q) - 2 w dtheta) + G(theta),
        critically damped at ``link_bandwidth`` w [rad/s] (Coriolis terms left out); the springs deliver it when
        the motors sit at theta_m_ref = theta + tau_l / k, and tau = k (theta_m - theta) - K_b (theta_m -
        theta_m_ref) - D_b dtheta_m makes each motor a damped oscillator about that reference,
        J_m dtheta_m' = -K_b (theta_m - theta_m_ref) - D_b dtheta_m, with K_b = J_m (``motor_bandwidth``)^2 and
        D_b = 2 ``motor_damping_ratio`` J_m ``motor_bandwidth``. The motor loop is made much faster than the link
        loop. This stops a swinging arm far sooner than the motor PD of :meth:`law`, which holds the motors and
        lets the links swing on the springs.
        """
        x = self.plant.state_symbols
        theta, motors = sympy.Matrix(x[0:2]), sympy.Matrix(x[2:4])
        speeds, motor_speeds = sympy.Matrix(x[4:6]), sympy.Matrix(x[6:8])
        k, jm = self.params.stiffness, self.params.motor_inertia
        w, wm = self.link_bandwidth, self.motor_bandwidth
        inertia = self._inertia(x[1])
        link_torque = (inertia * (-w**2 * (theta - sympy.Matrix(self.anchor_symbols)) - 2 * w * speeds)
                       + self._gravity(x[0], x[1]))
        reference = theta + link_torque / k
        return (k * (motors - theta) - jm * wm**2 * (motors - reference)
                - 2 * self.motor_damping_ratio * jm * wm * motor_speeds)

    def _potential(self, theta, motors):
        p = self.params
        th1, th2 = theta
        gravity_potential = (-(p.link_mass_1 * p.com_1 + p.link_mass_2 * p.link_length_1) * p.gravity * sympy.cos(th1)
                             - p.link_mass_2 * p.com_2 * p.gravity * sympy.cos(th1 + th2))
        theta, motors = sympy.Matrix(theta), sympy.Matrix(motors)
        spring, hold = theta - motors, motors - self._motor_rest()
        compensation = self._gravity(*self.anchor_symbols)
        return (gravity_potential + p.stiffness / 2 * (spring.T * spring)[0, 0]
                + self.stiffness_gain / 2 * (hold.T * hold)[0, 0] - (compensation.T * motors)[0, 0])

    def lyapunov(self) -> sympy.Expr:
        x = self.plant.state_symbols
        speeds, motor_speeds = sympy.Matrix(x[4:6]), sympy.Matrix(x[6:8])
        inertia = self._inertia(x[1])
        kinetic = (speeds.T * inertia * speeds)[0, 0] / 2 + self.params.motor_inertia / 2 * (
            motor_speeds.T * motor_speeds)[0, 0]
        rest = self._potential(self.anchor_symbols, list(self._motor_rest()))
        return kinetic + self._potential(x[0:2], x[2:4]) - rest

    def equilibrium(self) -> sympy.Matrix:
        return sympy.Matrix([*self.anchor_symbols, *self._motor_rest(), 0, 0, 0, 0])

    def _input_radius(self) -> sympy.Expr:
        compensation = self._gravity(*self.anchor_symbols)
        headroom = self.linear_fraction * float(self.u_max[0]) - sympy.Max(*[sympy.Abs(t) for t in compensation])
        spread = self.stiffness_gain * self.box_halfwidths[0] + self.damping_gain * self.box_halfwidths[6]
        return sympy.Max(0, headroom) / spread

    def _special_radius(self, expression, margin):
        """The height limit (possibly moved by a constant): |grad p2y| <= sqrt((l1 + l2)^2 + l2^2) over the
        angles' box."""
        shift = sympy.simplify(expression - self.plant.barrier)
        if shift.free_symbols:
            return None
        clearance = self._height(*self.anchor_symbols) - (self.params.p2y_min - float(shift)) - margin
        return sympy.Max(0, clearance) / (self.height_lipschitz * self.box_halfwidths[0])

    def anchors(self, barriers, margin) -> list[sympy.Matrix]:
        """The pose the arm would reach in ``lookahead`` seconds at its present speed, for each lookahead (the
        present pose first), moved towards the preferred clearance: braking from a swing overshoots the present
        pose, so a pose further along is often the one the backup can reach safely."""
        x = self.plant.state_symbols
        return [self._cleared(x[0] + t * x[4], x[1] + t * x[5]) for t in self.lookahead]

    def _cleared(self, th1, th2) -> sympy.Matrix:
        """The pose (th1, th2) moved by a Newton step towards ``preferred_clearance`` above the limit when it is
        closer, by at most ``max_anchor_shift``."""
        clearance = self._height(th1, th2) - self.params.p2y_min
        q1, q2 = sympy.symbols("_q1 _q2", real=True)
        gradient = sympy.Matrix([sympy.diff(self._height(q1, q2), q) for q in (q1, q2)]).subs({q1: th1, q2: th2})
        norm_squared = (gradient.T * gradient)[0, 0] + sympy.Float(1e-9)
        length = sympy.Min(sympy.Max(0, self.preferred_clearance - clearance) / norm_squared,
                           self.max_anchor_shift / sympy.sqrt(norm_squared))
        return sympy.Matrix([th1, th2]) + length * gradient


def _as_matrix(array: np.ndarray) -> sympy.Matrix:
    return sympy.Matrix(np.atleast_2d(array).tolist())
