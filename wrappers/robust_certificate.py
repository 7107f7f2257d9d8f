"""The robust certificate: a proposal is accepted only if the backup keeps every plant of a declared parameter box
safe, at and between samples, forever.

The user declares ``model_error``: the true physical parameters theta lie in the box theta_0 (1 +- F) about the
nominal ones (``plant.parameters``; a fraction F for every parameter, or one per name). For a linear plant stepped
exactly by zero-order hold, every true plant is

    x+ = Ad(theta) x + Bd(theta) u,    Ad(theta) = [e^(A~(theta) dt)]_x,   A~ = [[A, B], [0, 0]].

**The bound.** A~ is exactly linear in the monomials phi_l of the parameters that its entries are sums of
(k_i / m_j and 1 / m_1 on the chain): A~(phi) = A~_0 + sum_l dphi_l A~_l, each dphi_l within h_l over the box (a
monomial of positive parameters is extreme at a corner). Then

    e^(A~ dt) - e^(A~_0 dt) = sum_l dphi_l N_l + R(phi),    N_l = int_0^dt e^(A~_0 (dt-s)) A~_l e^(A~_0 s) ds

(the N_l from one matrix exponential each, Van Loan's block form), and entrywise, for every plant of the box,

    |R(phi)| <= dt (e^((|A~_0| + D) dt) - E) D E,    E = e^(|A~_0| dt),    D = sum_l h_l |A~_l|

(from e^(X dt) - e^(Y dt) = int e^(X (dt-s)) (X - Y) e^(Y s) ds, and |e^((Y+Z)t) - e^(Y t)| <= e^((|Y|+|Z|)t)
- e^(|Y| t) entrywise).

**The rollout** (:func:`wrappers.robust_kernel.robust_rollout`) follows the nominal plan: the proposal for one
period, then the backup u = sat(-K (x - x*(a))), then, once it is safe to, coasting (u = 0). At every sample it
carries the set of states of every plant of the box, shifted to the backup's rest state x*(a) (an equilibrium of
every plant, checked): z_j(theta) = zbar_j + sum_i dtheta_i S_i(j) + q_j. The S_i are the exact sensitivities,
S_i(j+1) = J_j S_i(j) + N_i^x zbar_j + N_i^u ubar_j with J_j = Ad_0 - Bd_0 diag(sat'(-K zbar_j)) K, and q, everything
of second order, is bounded in an energy norm |q|_W:

    |q_(j+1)|_W <= (||J_j||_W + sum_i h_i ||N_i^x||_W) |q_j|_W + |T_j|_W,

T_j collecting R's terms, the products dtheta_i dtheta_l N_i S_l (entrywise within (sum_i h_i |N_i|) (sum_l h_l
|S_l|)), the saturation's curvature (|sat''| <= c:
|sat(y + d) - sat(y) - sat'(y) d| <= c d^2 / 2) and the sensitivity of B times the input's spread. Every barrier
(affine) is bounded below over the set at each sample, and between samples by its chord less max|B''| dt^2 / 8.

**The end of a plan** is where coasting is safe forever, for every plant (:meth:`safe_envs.backup.CartSpringBackup.
free_motion_terminal`): a free chain keeps its momentum and its energy in its centre-of-mass frame, so its centre of
mass never moves toward the limit once its momentum does not point there, and the carts' spread about it is bounded
by that energy through the springs' compliance. The set is invariant for every plant, on and between samples (free
motion is exact), so no tube has to last forever.

**A reading error** (``state_error``: the state read is within e of the true one, entrywise) starts the set from
every state within e of the reading: one more exact first-order direction per read entry (column k of Ad after the
first period, then carried by J_j like the S_i), its products with the parameters' errors bounded in q. The backup
law reads every later state with a new error, which moves its input by at most sat'(y) |K| e: a term of T_j. The
monitor's set is the one-step set from every state within e of the last reading, widened by e for the new one.

**By induction** a plan certified at step k is safe for the true plant whatever it is within the box: the stored
plan continues (the backup law at the measured state, then coasting), which is one of the trajectories bounded. A
measured state outside the one-step set predicted for it (:func:`wrappers.robust_kernel.one_step_box`) is not any
plant of the box: the mismatch monitor flags it.

Assumptions: the plant is linear in its state, with its parameters entering A and B smoothly; the environment steps
it by exact zero-order hold; each reading is within ``state_error`` of the state (0: exact); the backup is the
chain's LQR (:class:`safe_envs.backup.CartSpringBackup`), whose rest states are equilibria of every plant; every
barrier is affine in the carts' positions. Floating-point rounding is covered by an allowance (1e-13 per entry and
step), not by outward rounding.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import sympy

import wrappers.robust_kernel
from wrappers.certificate import BackupCertificate, BackupDecision
from wrappers.filter_options import declared_fractions, declared_state_error
from wrappers.kernel_cache import compiled_module
from wrappers.robust_kernel import CERTIFIED

__all__ = ["BoxPredictingDecisions", "RobustBackupCertificate", "LinearErrorBounds"]

#: Entrywise allowance per step for floating-point rounding in the nominal prediction (the bounds are exact maths).
ROUNDING = 1e-13
#: Anchors tried for a plan, as offsets [m] of the rest position away from the limit: the first certified is kept.
ANCHOR_OFFSETS = (0.0, 1.0, 6.0, 20.0)
#: The longest plan [s] before its coast, unless ``horizon`` is given. The tube of a plan grows with its length, so a
#: long plan is rarely certified; the longest certified in 2000-step runs of the battery's push, square wave and
#: CLF-QP (worst truth, F = 0.05 and 0.2) took 2.9 s, and a rollout that has not reached a safe coast by then goes
#: on for up to the backup's 12 s to fail (its cost; docs/safety.md).
ROBUST_HORIZON = 3.0


@functools.lru_cache(maxsize=None)
def _robust_kernel():
    """:mod:`wrappers.robust_kernel`, compiled from a copy in the kernels' cache directory (``ECBF_CACHE_DIR``), so
    that numba's cache of it outlives a checkout, as the generated kernels' does."""
    with open(wrappers.robust_kernel.__file__) as handle:
        return compiled_module(handle.read())


@dataclass(frozen=True)
class LinearErrorBounds:
    """How a linear plant's exact zero-order-hold step moves over a parameter box (see the module's docstring).

    Attributes
    ----------
    names : tuple of str
        The parameters with a non-zero half-width, in the order of the other arrays' first axis.
    half_widths : ndarray, shape (p,)
        h_i = F_i |theta_0,i| [parameter units].
    ad, bd : ndarray
        The nominal step's matrices Ad_0 (n, n) and Bd_0 (n, m).
    sens_a, sens_b : ndarray, shapes (p, n, n) and (p, n, m)
        N_i split into the state's and the input's columns.
    rem_a, rem_b : ndarray, shapes (n, n) and (n, m)
        The entrywise bound of R over the box (with the rounding allowance).
    a_bound, b_bound : ndarray
        Entrywise bounds of |A(theta)| and |B(theta)| over the box (continuous time), for the motion between samples.
    """

    names: tuple
    half_widths: np.ndarray
    ad: np.ndarray
    bd: np.ndarray
    sens_a: np.ndarray
    sens_b: np.ndarray
    rem_a: np.ndarray
    rem_b: np.ndarray
    a_bound: np.ndarray
    b_bound: np.ndarray

    @classmethod
    def of(cls, plant, fractions: Mapping[str, float], dt: float) -> LinearErrorBounds:
        parametric = plant.parametric
        if parametric is None:
            raise ValueError(f"model_error needs the plant's parametric form (plant.parametric): plant {plant.name!r} "
                             "has none")
        x = plant.state_symbols
        a_sym = parametric.drift.jacobian(x)
        b_sym = parametric.input_matrix
        if not ((parametric.drift - a_sym * sympy.Matrix(x)).applyfunc(sympy.expand).is_zero_matrix and all(
                a_sym.diff(s).is_zero_matrix and b_sym.diff(s).is_zero_matrix for s in x)):
            raise ValueError(f"model_error is certified for linear plants (x' = A(theta) x + B(theta) u); plant "
                             f"{plant.name!r} is not linear")
        n, m = b_sym.shape
        full = sympy.zeros(n + m, n + m)
        full[:n, :n], full[:n, n:] = a_sym, b_sym
        monomials, coefficients = _monomial_form(full, parametric.symbols, fractions)
        nominal = {parametric.symbols[name]: plant.parameters[name] for name in parametric.symbols}
        box = {parametric.symbols[name]: (plant.parameters[name] * (1 - f), plant.parameters[name] * (1 + f))
               for name, f in fractions.items()}
        a0 = np.array(full.subs(nominal).evalf(), dtype=float)
        derivatives = [coefficients[monomial] for monomial in monomials]
        half = np.array([_monomial_half_width(monomial, nominal, box) for monomial in monomials])
        names = tuple(str(monomial) for monomial in monomials)
        # A~ is linear in the monomials, so its spread over the box is D = sum h_l |A~_l| exactly.
        spread = sum((h * np.abs(d) for h, d in zip(half, derivatives)), np.zeros_like(a0))
        exp0 = scipy.linalg.expm(np.abs(a0) * dt)
        remainder = dt * (scipy.linalg.expm((np.abs(a0) + spread) * dt) - exp0) @ spread @ exp0
        remainder = remainder * (1 + 1e-9) + ROUNDING
        step0 = scipy.linalg.expm(a0 * dt)
        sens = []
        for d in derivatives:
            block = np.zeros((2 * (n + m), 2 * (n + m)))
            block[:n + m, :n + m], block[:n + m, n + m:], block[n + m:, n + m:] = a0, d, a0
            sens.append(scipy.linalg.expm(block * dt)[:n + m, n + m:])
        sens = np.array(sens).reshape(len(names), n + m, n + m)
        return cls(names, half, step0[:n, :n], step0[:n, n:], sens[:, :n, :n].copy(), sens[:, :n, n:].copy(),
                   remainder[:n, :n].copy(), remainder[:n, n:].copy(), (np.abs(a0) + spread)[:n, :n].copy(),
                   (np.abs(a0) + spread)[:n, n:].copy())


def _monomial_form(matrix, symbols: Mapping, fractions: Mapping) -> tuple[list, dict]:
    """Write every entry of ``matrix`` as a constant plus sum_l c_l phi_l, phi_l the distinct monomials of the
    uncertain parameters (those with a non-zero fraction): (the monomials, monomial -> its coefficient matrix). The
    matrix is then exactly linear in the phi_l, whose box is exact per monomial (:func:`_monomial_half_width`)."""
    uncertain = {symbols[name] for name, f in fractions.items() if f > 0}
    coefficients: dict = {}
    for (r, c), entry in np.ndenumerate(np.array(matrix, dtype=object)):
        for term in sympy.Add.make_args(sympy.expand(sympy.sympify(entry))):
            coefficient, monomial = term.as_coeff_Mul()
            if not monomial.free_symbols & uncertain:
                continue
            if not all(isinstance(base, sympy.Symbol) and exponent.is_integer for base, exponent in
                       (factor.as_base_exp() for factor in sympy.Mul.make_args(monomial))):
                raise ValueError(f"model_error needs A and B whose entries are sums of monomials in the parameters "
                                 f"(integer powers); entry {entry} is not")
            coefficients.setdefault(monomial, np.zeros(matrix.shape))[r, c] += float(coefficient)
    monomials = sorted(coefficients, key=str)
    return monomials, coefficients


def _monomial_half_width(monomial, nominal: Mapping, box: Mapping) -> float:
    """max |phi - phi_0| over the box for a monomial phi of positive parameters: each factor theta^e is monotone, so
    phi is extreme at the corner that takes each factor at its own extreme."""
    low, high = 1.0, 1.0
    for factor in sympy.Mul.make_args(monomial):
        base, exponent = factor.as_base_exp()
        lo, hi = box.get(base, (nominal[base], nominal[base]))
        if lo <= 0:
            raise ValueError(f"model_error needs positive parameters; {base} may reach {lo}")
        ends = sorted((float(lo) ** int(exponent), float(hi) ** int(exponent)))
        low, high = low * ends[0], high * ends[1]
    value = float(monomial.subs(nominal))
    return max(value - low, high - value) * (1 + 1e-12)


class BoxPredictingDecisions:
    """The decisions of a robust certificate, row by row, and its mismatch monitor on boxes: shared by
    :class:`RobustBackupCertificate` and :class:`wrappers.interval_certificate.IntervalBackupCertificate`, which
    define ``_decide_row``, and keep each prediction as a box, ``predictions`` +- ``prediction_radius``, and each
    stored plan's backup periods left in ``plan_periods`` (before its coast, or before its set)."""

    def _start(self, count: int) -> None:
        """No plans, predictions or periods for ``count`` environments."""
        n = self.plant.n_states
        self.anchors, self.has_plans = np.zeros((count, self.anchors.shape[1])), np.zeros(count, dtype=bool)
        self.predictions, self.prediction_radius = np.full((count, n), np.nan), np.zeros((count, n))
        self.plan_periods = np.zeros(count, dtype=np.int64)

    def reset(self, states, indices=None):
        """Start over: each state's own plan (``_state_plan``) becomes its stored one when certified."""
        states = np.asarray(states, dtype=float)
        single = states.ndim == 1
        rows = states[None] if single else states
        if single or indices is None:
            self._start(len(rows))
            indices = np.arange(len(rows))
        certified = np.zeros(len(rows), dtype=bool)
        for row, (index, x) in enumerate(zip(np.atleast_1d(indices), rows)):
            ok, remaining, anchor = self._state_plan(x)
            certified[row], self.anchors[index], self.has_plans[index] = ok, anchor, ok
            self.plan_periods[index] = remaining
            self.predictions[index] = np.nan
        return bool(certified[0]) if single else certified

    def decide(self, states, proposals, *, observed: bool = False) -> BackupDecision:
        states = np.asarray(states, dtype=float)
        single = states.ndim == 1
        rows = states[None] if single else states
        proposals = np.asarray(proposals, dtype=float).reshape(len(rows), self.plant.n_inputs)
        if len(self.has_plans) != len(rows):
            if not single:
                raise ValueError(f"states must have one row per stored plan ({len(self.has_plans)}; reset() with "
                                 f"the environments' states starts them); got {len(rows)}")
            self._start(1)
        mismatch = self._mismatched(rows) if observed else np.zeros(len(rows), dtype=bool)
        fields = [self._decide_row(i, x, p, bool(mismatch[i]), observed) for i, (x, p) in
                  enumerate(zip(rows, proposals))]
        u, backup, certified, invalid, steps, share = (np.array(column) for column in zip(*fields))
        if single:
            return BackupDecision(u[0], bool(backup[0]), bool(certified[0]), bool(invalid[0]), int(steps[0]),
                                  float(share[0]), bool(mismatch[0]))
        return BackupDecision(u, backup, certified, invalid, steps, share, mismatch)

    def _allowed_deviation(self) -> np.ndarray:
        """The box of next states of every plant of the declared box from every state the reading allows, the next
        reading's error, and rounding."""
        return self.prediction_radius + self._eps + self.MISMATCH_TOLERANCE * (1.0 + np.abs(self.predictions))

    def _mismatch_message(self, states: np.ndarray, row: int) -> str:
        return (f"the measured state {states[row]} is outside the set {self.predictions[row]} +- "
                f"{self.prediction_radius[row]} that every plant of the declared model_error predicts (environment "
                f"{row}): the plant is not in the box, and the guarantee is void; the backup is applied from the "
                "measured state until a proposal is certified again (info['safety_filter']['model_mismatch']; shown "
                "once)")


class RobustBackupCertificate(BoxPredictingDecisions, BackupCertificate):
    """A :class:`BackupCertificate` whose plans are certified for every plant of a declared parameter box.

    Parameters are those of :class:`BackupCertificate`, and:

    model_error : float or mapping of str to float
        The box: the true parameters are within ``plant.parameters[name] * (1 +- F)``, F one fraction for all or
        one per name (the others exact). See :func:`declared_fractions`.
    state_error : float, sequence of float, or None
        The reading error's bound [state units]: each state the certificate is given is within this of the true
        one, entrywise (one bound for all entries or one per entry; None: exact). See :func:`declared_state_error`.

    What differs from the nominal certificate (see the module's docstring for the argument):

    - a plan is the proposal for one period, the backup's law (LQR to the rest state of its anchor, saturated) for a
      certified number of periods, then coasting (zero force); its anchor is the first certified of the standing
      plan's anchor, then the nominal anchor moved away from the limit by :data:`ANCHOR_OFFSETS`;
    - a plan reaches its coast within ``horizon`` (default :data:`ROBUST_HORIZON`, 3 s, not the backup's horizon);
    - every period between samples is checked (``check_between_samples`` is implied), and ``blend_steps`` is 0;
    - the mismatch monitor's set is the box of every next state of the box's plants from every state the last
      reading allows, widened by the next reading's error; not the model's prediction alone: a reading inside it is
      never flagged.
    """

    def __init__(self, plant, sampled_model, backup, barriers, u_min, u_max, horizon=None, margin=1e-4,
                 model_error=0.0, state_error=None):
        what = "state_error" if state_error is not None and not model_error else "model_error"  # for messages
        if getattr(sampled_model, "kind", None) != "zoh-linear":
            raise ValueError(f"{what} is certified for environments that step a linear plant exactly "
                             "(SampledModel('zoh-linear', dt)); this one steps by "
                             f"{getattr(sampled_model, 'kind', sampled_model)!r}")
        terminal = getattr(backup, "free_motion_terminal", None)
        if terminal is None:
            raise ValueError(f"{what} needs a backup that knows where coasting is safe for every plant of the "
                             f"box (free_motion_terminal, as CartSpringBackup has); {type(backup).__name__} does not "
                             f"(give {what}=None for the nominal certificate)")
        horizon = ROBUST_HORIZON if horizon is None else horizon
        super().__init__(plant, sampled_model, backup, barriers, u_min, u_max, horizon=horizon, margin=margin)
        if np.any(self._centre != 0):
            raise ValueError(f"{what} needs action bounds symmetric about 0 (the coasting end applies zero "
                             f"force); got [{u_min}, {u_max}]")
        self._rest = np.asarray(backup.rest_direction, dtype=float)
        self._anchor_weights = self._rest @ np.asarray(backup.riccati, dtype=float)  # the metric P's projection
        rest = sympy.Matrix(self._rest.tolist())
        if plant.parametric is not None and not (plant.parametric.drift.jacobian(plant.state_symbols) * rest).applyfunc(
                sympy.expand).is_zero_matrix:
            raise ValueError(f"{what} needs the backup's rest states to be equilibria of every plant of the box "
                             "(A(theta) r = 0 for the rest direction r); they are not for this plant")
        self.fractions = declared_fractions(plant.parameters, model_error)
        self.state_error = declared_state_error(state_error, plant.n_states)
        self._eps = np.zeros(plant.n_states) if self.state_error is None else self.state_error
        self._gen = np.flatnonzero(self._eps > 0).astype(np.int64)
        dt = sampled_model.dt
        self.bounds = LinearErrorBounds.of(plant, self.fractions, dt)
        self._terminal = terminal(self.barriers, self._parameter_box())
        self._setup_kernel_arrays(dt)
        self._h = np.concatenate([self.bounds.half_widths, self._eps[self._gen]])
        self._offsets = np.array(ANCHOR_OFFSETS, dtype=float)
        b, t = self.bounds, self._terminal
        # The kernel's arguments that are fixed from here on, in its order (wrappers.robust_kernel.robust_rollout)
        self._constants = (
            b.ad, b.bd, b.sens_a, b.sens_b, b.rem_a, b.rem_b, self._h, self._gen, self._eps, self._gain, self._half,
            self._fraction, self._curvature, self._w_abs, self._winv_diag, self._stretch_winv, self._pair_winv,
            self._slope_grid, self._slope_norms, self._coupling, self._gb, self._g_winv, self.margins, self._dip1,
            self._dip2, t.m_lo, t.m_hi, t.k_lo, t.k_hi, t.gamma, self._beta0, t.prefix, t.w_lo, t.w_hi)
        self._start(0)

    def _parameter_box(self) -> dict:
        return {name: (value * (1 - self.fractions[name]), value * (1 + self.fractions[name]))
                for name, value in self.plant.parameters.items()}

    def _setup_kernel_arrays(self, dt: float) -> None:
        b, n, m = self.bounds, self.plant.n_states, self.plant.n_inputs
        t = self._terminal
        w = t.metric
        self._w_abs = np.abs(w)
        w_inverse = np.linalg.inv(w)
        self._winv_diag = np.sqrt(np.diag(w_inverse))
        root = scipy.linalg.sqrtm(w).real
        root_inverse = np.linalg.inv(root)

        def w_norm(matrix):
            return float(np.linalg.norm(root @ matrix @ root_inverse, 2)) * (1 + 1e-9)

        gain = np.asarray(self.backup.gain, dtype=float).reshape(m, n)
        self._gain = gain
        if m == 1:
            self._slope_grid = np.linspace(0.0, 1.0, 65)
            self._slope_norms = np.array([w_norm(b.ad - s * b.bd @ gain) for s in self._slope_grid])
        else:  # convex in the slopes: the largest over the box's vertices bounds every slope
            corners = np.array(np.meshgrid(*[[0.0, 1.0]] * m)).reshape(m, -1).T
            self._slope_grid = np.zeros(1)
            self._slope_norms = np.array([max(w_norm(b.ad - b.bd @ np.diag(c) @ gain) for c in corners)])
        self._coupling = float(sum(h * w_norm(s) for h, s in zip(b.half_widths, b.sens_a)))
        knee = self._fraction * self._half
        # sat'' = tanh''(t) / (half - knee) beyond the knee, 0 within it; max |tanh''| = 4 / (3 sqrt 3)
        self._curvature = 4 / (3 * math.sqrt(3)) * (1 + 1e-9) / (self._half - knee)
        gradients, offsets = t.gradients, t.offsets
        self._gb, self._beta0 = gradients, offsets
        self._g_winv = np.sqrt(np.einsum("bi,ij,bj->b", gradients, w_inverse, gradients))
        n_carts = t.n_carts
        stretches = np.zeros((n_carts - 1, n))
        for spring in range(n_carts - 1):
            stretches[spring, spring + 1], stretches[spring, spring] = 1.0, -1.0
        self._stretch_winv = np.sqrt(np.einsum("bi,ij,bj->b", stretches, w_inverse, stretches))
        pairs = []
        for i in range(n_carts):
            for j in range(i + 1, n_carts):
                pairs.append(np.zeros(n))
                pairs[-1][n_carts + i], pairs[-1][n_carts + j] = 1.0, -1.0
        pairs = np.array(pairs).reshape(-1, n)
        self._pair_winv = np.sqrt(np.einsum("bi,ij,bj->b", pairs, w_inverse, pairs))
        # Between samples: |g' z''| <= |g|' Abar (Abar |z(t)| + Bbar |u|), |z(t)| <= E1 |z_j| + E2 |u|max over a period
        a_bar, b_bar = b.a_bound, b.b_bound
        e1 = scipy.linalg.expm(a_bar * dt)
        aug = np.zeros((n + m, n + m))
        aug[:n, :n], aug[:n, n:] = a_bar, b_bar
        e2 = scipy.linalg.expm(aug * dt)[:n, n:]
        u_abs = np.maximum(np.abs(self.u_min), np.abs(self.u_max))
        scale = dt * dt / 8 * (1 + 1e-9)
        row = np.abs(gradients) @ a_bar
        self._dip1 = scale * (row @ a_bar @ e1)
        self._dip2 = scale * (row @ (a_bar @ e2 + b_bar) @ u_abs)

    # -- plans --------------------------------------------------------------------------------------------------

    def _nearest_anchor(self, x_next: np.ndarray) -> float:
        """The rest position nearest to ``x_next`` in the backup's metric, kept where its rest state clears every
        barrier's margin."""
        p = float(self._anchor_weights @ x_next / (self._anchor_weights @ self._rest))
        for gamma, beta, margin in zip(self._terminal.gamma, self._beta0, self.margins):
            if gamma < 0:
                p = min(p, (beta - margin) / -gamma)
            elif gamma > 0:
                p = max(p, (margin - beta) / gamma)
        return p

    def _anchor_candidates(self, x_next: np.ndarray) -> list[np.ndarray]:
        """The rest positions a plan may hold: :meth:`_nearest_anchor`, then moved away from the limit by
        :data:`ANCHOR_OFFSETS`. Near the state, so that the robust bounds, which grow with the distance to the rest
        state, stay tight."""
        p = self._nearest_anchor(x_next)
        return [np.array([p + self._terminal.away * offset]) for offset in ANCHOR_OFFSETS]

    def _rollout(self, z0, u0, xstar, beta):
        return _robust_kernel().robust_rollout(z0, u0, xstar, beta, *self._constants, self.max_steps)

    def _rest_state(self, anchor) -> np.ndarray:
        return self._rest * float(anchor[0])

    def robust_plan(self, state, action, held=None) -> tuple[int, int, np.ndarray]:
        """(outcome, backup periods before coasting, anchor) of the plan that applies ``action`` at ``state``, for
        the first anchor candidate certified (else the first tried's outcome). ``held``, the anchor of the plan
        standing, is tried first: the state has just been certified for it, so it is the likeliest to pass. The
        candidates are :meth:`_anchor_candidates` of the nominal next state, tried in one compiled call
        (:func:`wrappers.robust_kernel.robust_plan`)."""
        x = np.asarray(state, dtype=float)
        u = np.asarray(action, dtype=float).reshape(self.plant.n_inputs)
        nearest = self._nearest_anchor(self.bounds.ad @ x + self.bounds.bd @ u)
        outcome, steps, anchor = _robust_kernel().robust_plan(
            x, u, 0.0 if held is None else float(held[0]), held is not None, nearest, self._offsets, self._rest,
            float(self._terminal.away), *self._constants, self.max_steps)
        return int(outcome), int(steps), np.array([anchor])

    def _plan_action(self, x, anchor, remaining) -> np.ndarray:
        if remaining > 0:
            return self._kernel.saturated_law(x, anchor, self._centre, self._half, self._fraction)
        return np.zeros(self.plant.n_inputs)  # coasting

    def certified(self, state) -> bool:
        return self.plan(state)[0]

    def plan(self, state) -> tuple[bool, np.ndarray]:
        """(certified, anchor) of a plan from ``state`` itself: the backup from here (its first period included)."""
        ok, _, anchor = self._state_plan(np.asarray(state, dtype=float))
        return ok, anchor

    def _state_plan(self, x):
        first = None
        for anchor in self._anchor_candidates(x):
            u = self._kernel.saturated_law(x, anchor, self._centre, self._half, self._fraction)
            xstar = self._rest_state(anchor)
            outcome, steps = self._rollout(x - xstar, u, xstar, self._beta0 + self._gb @ xstar)
            if first is None:
                first = (False, 0, anchor)
            if outcome == CERTIFIED:
                return True, int(steps) + 1, anchor
        return first

    def _decide_row(self, i, x, proposal, mismatch, observed):
        had_plan = bool(self.has_plans[i])
        if mismatch:
            self.has_plans[i] = False  # the plan predicted a set the plant left: void
        outcome, steps, anchor = (0, 0, None) if mismatch else self.robust_plan(
            x, proposal, self.anchors[i] if had_plan else None)
        if outcome == CERTIFIED:
            self.anchors[i], self.has_plans[i], self.plan_periods[i] = anchor, True, steps
            u, result = proposal, (proposal, False, True, False, steps, 1.0)
        elif self.has_plans[i]:
            u = self._plan_action(x, self.anchors[i], self.plan_periods[i])
            self.plan_periods[i] = max(self.plan_periods[i] - 1, 0)
            result = (u, True, True, False, steps, 0.0)
        else:
            # No plan: the backup law from the state (uncertified), for the voided plan's anchor if one stood,
            # else the state's own nominal anchor.
            anchor = self.anchors[i] if had_plan else self._anchor_candidates(x)[0]
            self.anchors[i] = anchor
            u = self._kernel.saturated_law(x, anchor, self._centre, self._half, self._fraction)
            if not np.isfinite(u).all():
                self._warn_invalid(x)
                u, result = proposal, (proposal, False, False, True, steps, 1.0)
            else:
                result = (u, True, False, False, steps, 0.0)
        if observed:
            xstar = self._rest_state(self.anchors[i])
            centre, radius = _robust_kernel().one_step_box(
                x - xstar, np.asarray(u, dtype=float), self.bounds.ad, self.bounds.bd, self.bounds.sens_a,
                self.bounds.sens_b, self.bounds.rem_a, self.bounds.rem_b, self._h, self._gen, self._eps,
                self._winv_diag)
            self.predictions[i], self.prediction_radius[i] = centre + xstar, radius
        return result
