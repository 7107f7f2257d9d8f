"""The robust certificate for a built backup: interval tubes through the plant's own nonlinear step, for every plant
of a declared error.

For a plant with no backup of its own, ``backup="auto"`` builds :class:`safe_envs.linearised_backup.
LinearisedBackup` (LQR at equilibria, with proven invariant sets). With a declared error (``model_error=``: the
parameters theta within theta_0 (1 +- F), ``state_error=``: every reading within e of the state) the certificate
is :class:`IntervalBackupCertificate`:

**The sets.** Each equilibrium's set S = {V <= c} is proven robustly invariant (:meth:`safe_envs.linearised_backup.
LinearisedBackup.levels` with the declared error; the argument is in that module's docstring, "Declared error"):
for every x in S, every theta in the box and every reading error, the law u = u* - K (x + eta - x*) stays unsaturated
and the next state stays in S, and S lies inside every barrier with its margin.

**The tube.** A plan applies the proposal u_p for one period, then the backup law for an anchor, until its box lies
inside the anchor's S. At every sample it carries a box X_j = c_j +- r_j that holds every state any plant of the box
can reach from any state the reading allows:

- the first box, from X_0 = [x_read - e, x_read + e] under u_p held;
- then, with the law reading each state within e: X_(j+1) = c_(j+1) +- (|M| r_j + |D_u S K| e + |D_theta| h +
  rounding), by the mean-value theorem on the segment from (c_j, 0, theta_0) to (x, eta, theta), with c_(j+1) =
  F(c_j, sat(u* - K (c_j - x*)), theta_0) the nominal step in floats and M = D_x - D_u S K. D, the period map's
  Jacobian in (x, u, theta), is enclosed over the box of states, inputs and parameters by interval arithmetic through
  the integrator's substeps (:class:`safe_envs.linearised_backup.DeclaredError`), and S = diag(sat'), the
  saturation's slope, is enclosed over the law's range of inputs. The box is intersected with the natural interval
  enclosure of the step over the same boxes.

Every box keeps every barrier >= its margin (its interval value, or its value at the centre less |grad B| r over the
box, whichever is higher), and for the continuous kinds (``"rk4"``) every period's flow enclosure keeps it >= 0.
A box is inside S when ||c - x*||_P + sqrt(r' |P| r) <= sqrt(c).

**By induction** a certified plan holds for the true plant whatever it is within the box: the stored plan continues
(the backup law at each reading), and every state it reaches lies in the boxes bounded, then in S, which the law
keeps. From a reading outside the one-step box predicted for it, widened by e (:attr:`prediction_radius`), the truth
is not in the declared error: the mismatch monitor flags it.

Assumptions: the environment steps the plant as ``sampled_model`` says, with the parameters of some plant of the box
(``plant.parametric`` at theta), up to its declared rounding (``sampled_model.tolerance``, a disturbance of every
period here); each reading is within ``state_error`` of the state; the backup's braking law is its LQR
(``braking="lqr"``). The float computations of the nominal centres are covered by a rounding allowance, the bounds
by outward rounding.
"""

from __future__ import annotations

import math

import numpy as np

from safe_envs.backup import soft_saturation
from safe_envs.linearised_backup import LinearisedBackup, NoBackupError, _down, _interval_matmul, _matrix_sqrt, _up
from wrappers.certificate import BackupCertificate
from wrappers.filter_options import declared_fractions, declared_state_error
from wrappers.robust_certificate import BoxPredictingDecisions

__all__ = ["IntervalBackupCertificate", "TUBE_HORIZON"]

#: The longest plan [s] before its box enters a set, unless ``horizon`` is given. Measured on VanDerPol-v0 under a
#: constant push for 200 steps: at 2 % the backup's share of steps was 0.71 / 0.12 / 0.085 at horizons of 1 / 3 /
#: 10 s, at 44 / 76 / 108 ms a step, the plant reaching 0.22 / 0.95 / 1.11 m (the limit is 1.5 m); at 20 % the
#: trajectory was the same at every horizon (0.78 of the steps the backup's), 17 ms a step at 0.25 s, 93 at 2 s.
TUBE_HORIZON = 3.0
#: Relative allowance per entry for the rounding of a nominal centre in floats (the bounds are outward-rounded).
ROUNDING = 1e-12


class IntervalBackupCertificate(BoxPredictingDecisions, BackupCertificate):
    """The gatekeeper of :class:`wrappers.certificate.BackupCertificate` for a :class:`LinearisedBackup`, robust to
    a declared parameter box and reading error (see the module's docstring).

    Parameters
    ----------
    plant, sampled_model, backup, barriers, u_min, u_max, margin
        As for :class:`wrappers.certificate.BackupCertificate`; ``backup`` a :class:`LinearisedBackup` with
        ``braking="lqr"``.
    horizon : float, optional
        Longest plan [s] before it enters a set (default :data:`TUBE_HORIZON`).
    model_error : float or mapping
        The parameters' relative half-widths (``plant.parameters``; :func:`wrappers.filter_options.
        declared_fractions`).
    state_error : float or array_like, optional
        The reading's bound per state entry [state units].

    Raises
    ------
    ValueError
        For a backup that is not a LinearisedBackup with the LQR as its braking law, or bad declared errors (named).
    safe_envs.linearised_backup.NoBackupError
        If no equilibrium has a set proven robustly invariant for the declared error (the message names it).
    """

    def __init__(self, plant, sampled_model, backup, barriers, u_min, u_max, horizon=None, margin=1e-4,
                 model_error=0.0, state_error=None):
        what = "state_error" if state_error is not None and not model_error else "model_error"  # for messages
        if not isinstance(backup, LinearisedBackup) or backup.braking != "lqr":
            raise ValueError(f"{what} with this backup needs a LinearisedBackup braking by its LQR (backup='auto' or "
                             f"'linearised' builds one); got {type(backup).__name__}"
                             + (f" with braking={backup.braking!r}" if isinstance(backup, LinearisedBackup) else ""))
        super().__init__(plant, sampled_model, backup, barriers, u_min, u_max,
                         horizon=TUBE_HORIZON if horizon is None else horizon, margin=margin)
        fractions = declared_fractions(plant.parameters, model_error) if _declares(model_error) else {}
        self.fractions = fractions
        self.state_error = declared_state_error(state_error, plant.n_states)
        self._eps = np.zeros(plant.n_states) if self.state_error is None else self.state_error
        self.error = backup.declared_error(fractions, self._eps)
        levels = backup.levels(self.barriers, self.margins.tolist(), self.error)
        ranges = backup.ranges(self.barriers, self.margins.tolist(), self.error)
        if not any(c > 0 for c in levels):
            raise NoBackupError(
                f"no equilibrium of plant {plant.name!r} has a set proven invariant for every plant and reading of "
                f"the declared error (model_error={model_error!r}, state_error={state_error!r}; levels {levels}): "
                "declare a smaller error, give backup= a BackupController of your own, or backup=None for the bare "
                "ECBF")
        self._designs = [(point, gain, riccati, c, direction, shifts) for (point, gain, riccati), direction, c, shifts
                         in zip(backup.designs, backup.directions, levels, ranges) if c > 0]
        self._checks = [backup._barrier_bounds(b) for b in self.barriers]
        self._between = sampled_model.kind in ("rk4", "zoh-linear")
        self._model = backup._map  # the nominal step, in floats, for the tubes' centres
        self._metrics: dict = {}  # by P's bytes: see _metric
        self._start(0)

    # -- boxes ---------------------------------------------------------------------------------------------------

    def _saturate(self, y):
        return soft_saturation(y, self.u_min, self.u_max, self._fraction)

    def _slopes(self, y_lo, y_hi):
        """Bounds (lo, hi) of the saturation's slope over the inputs [y_lo, y_hi] (1 on its linear part, then
        1 - tanh^2, falling with the distance from the centre)."""
        knee = self._fraction * self._half
        outer = self._half - knee
        near = np.where((y_lo <= self._centre) & (y_hi >= self._centre), 0.0,
                        np.minimum(np.abs(y_lo - self._centre), np.abs(y_hi - self._centre)))
        far = np.maximum(np.abs(y_lo - self._centre), np.abs(y_hi - self._centre))

        def slope(e):
            return np.where(e <= knee, 1.0, 1.0 - np.tanh((e - knee) / outer) ** 2)

        return _down(slope(far)), np.minimum(1.0, _up(slope(near)))

    def _step_box(self, centre, radius, design=None, proposal=None, parts: bool = False):
        """The box of states one period after every state of centre +- radius, every plant and reading: under
        ``proposal`` held, or the backup law of ``design`` = (x*, u*, K, ...) reading each state within e. With
        ``parts``, also the mean-value form's pieces: (next centre, M's enclosure (lo, hi), the disturbance's
        entrywise bound w), x+ - c+ = M (x - c) + w."""
        n, m = self.plant.n_states, self.plant.n_inputs
        x_lo, x_hi = _down(centre - radius), _up(centre + radius)
        if proposal is not None:
            u_lo = u_hi = np.asarray(proposal, dtype=float)
            u_mid = u_lo
        else:
            x_star, u_star, gain = design[0], design[1], design[2]
            y_mid = u_star - gain @ (centre - x_star)
            y_rad = _up(np.abs(gain) @ (radius + self._eps))
            y_lo, y_hi = _down(y_mid - y_rad), _up(y_mid + y_rad)
            u_lo, u_hi = _down(self._saturate(y_lo)), _up(self._saturate(y_hi))
            u_mid = self._saturate(y_mid)
        natural_lo, natural_hi, d_lo, d_hi = self.error.enclosure(x_lo, x_hi, u_lo, u_hi)
        dx_lo, dx_hi, du_lo, du_hi = d_lo[:, :n], d_hi[:, :n], d_lo[:, n:n + m], d_hi[:, n:n + m]
        d_theta = np.maximum(np.abs(d_lo[:, n + m:]), np.abs(d_hi[:, n + m:]))
        spread = d_theta @ self.error.half_widths
        m_lo, m_hi = dx_lo, dx_hi
        if proposal is None:
            s_lo, s_hi = self._slopes(y_lo, y_hi)
            # D_u S, column by column an interval times an interval, then times -K (exact numbers).
            products = np.stack([du_lo * s_lo, du_lo * s_hi, du_hi * s_lo, du_hi * s_hi])
            us_lo, us_hi = _down(products.min(axis=0)), _up(products.max(axis=0))
            gain = design[2]
            k_lo, k_hi = _interval_matmul(us_lo, us_hi, -gain, -gain)
            m_lo, m_hi = _down(dx_lo + k_lo), _up(dx_hi + k_hi)
            m_abs = np.maximum(np.abs(m_lo), np.abs(m_hi))
            reading = np.maximum(np.abs(k_lo), np.abs(k_hi)) @ self._eps
            disturbance = spread + reading
            spread = spread + m_abs @ radius + reading
        else:
            disturbance = spread
            spread = spread + np.maximum(np.abs(dx_lo), np.abs(dx_hi)) @ radius
        next_centre = self._model.step(centre, u_mid)
        allowance = (ROUNDING + self.MISMATCH_TOLERANCE) * (1.0 + np.abs(next_centre))
        spread = _up(spread + allowance)
        lo = np.maximum(_down(next_centre - spread), natural_lo)
        hi = np.minimum(_up(next_centre + spread), natural_hi)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            return None
        flow = None
        if self._between:
            flow = self.error.flow(x_lo, x_hi, u_lo, u_hi)
            if flow is None or not self._clear(*flow, 0.0):
                return None
        if parts:
            return (lo + hi) / 2, _up((hi - lo) / 2), next_centre, (m_lo, m_hi), _up(disturbance + allowance)
        return (lo + hi) / 2, _up((hi - lo) / 2)

    def _clear(self, lo, hi, margins) -> bool:
        """Whether every barrier is >= its margin over the box [lo, hi]."""
        margins = np.broadcast_to(margins, (len(self._checks),))
        centre, radius = (lo + hi) / 2, (hi - lo) / 2
        for (value, gradient, _), margin in zip(self._checks, margins):
            natural = value(lo, hi)[0][0]
            g_lo, g_hi = gradient(lo, hi)
            mean_value = value(centre, centre)[0][0] - float(np.maximum(np.abs(g_lo), np.abs(g_hi)) @ radius)
            if not max(natural, mean_value) >= margin:
                return False
        return True

    def _inside(self, design, centre, radius) -> bool:
        x_star, riccati, c = design[0], design[3], design[4]
        offset = centre - x_star
        size = math.sqrt(max(float(offset @ riccati @ offset), 0.0)) + math.sqrt(float(radius @ np.abs(riccati)
                                                                                      @ radius))
        return size * (1 + 1e-9) <= math.sqrt(c)

    # -- anchors -------------------------------------------------------------------------------------------------

    def _candidates(self, x) -> list:
        """The designs' anchors for a plan from x, each (x*, u*, K, P, c): a family's member nearest x in its metric
        and clipped to the shifts that keep the barriers; the nearest in V / c first."""
        out = []
        for point, gain, riccati, c, direction, shifts in self._designs:
            x_star = point.state
            if shifts is not None:
                s = float(direction @ riccati @ (x - x_star)) / float(direction @ riccati @ direction)
                s = min(max(s, shifts[0]), shifts[1])
                x_star = x_star + s * direction
            out.append((x_star, point.input, gain, riccati, c))
        return sorted(out, key=lambda d: float((x - d[0]) @ d[3] @ (x - d[0])) / d[4])

    @staticmethod
    def _anchor_vector(design) -> np.ndarray:
        x_star, u_star, gain, riccati, c = design
        return np.concatenate([x_star, u_star, gain.ravel(), riccati.ravel(), [c]])

    @staticmethod
    def _design_of(anchor: np.ndarray, n: int, m: int):
        x_star, u_star = anchor[:n], anchor[n:n + m]
        gain = anchor[n + m:n + m + m * n].reshape(m, n)
        riccati = anchor[n + m + m * n:-1].reshape(n, n)
        return x_star, u_star, gain, riccati, float(anchor[-1])

    # -- plans ---------------------------------------------------------------------------------------------------

    def _metric(self, riccati: np.ndarray) -> tuple:
        """(P^(1/2), P^(-1/2), the box holding the unit ball of P) of a design's metric: computed once per design
        (a family's members share theirs), not at every tube."""
        key = riccati.tobytes()
        if key not in self._metrics:
            root = _matrix_sqrt(riccati)
            self._metrics[key] = (root, np.linalg.inv(root), np.sqrt(np.diag(np.linalg.inv(riccati))))
        return self._metrics[key]

    def _tube(self, design, centre, radius, record: list | None = None) -> int | None:
        """Periods of the backup law until the set of states is inside ``design``'s set S, every sample on the way
        clearing the barriers; None if not within the horizon.

        The set is carried in two forms, each step keeping both: a box c +- r, and a ball in the design's metric,
        ||x - c||_P <= rho (rho_(j+1) = ||P^(1/2) M_mid P^(-1/2)|| rho_j + || |P^(1/2)| M_rad |P^(-1/2)| ||
        rho_j + sqrt(w' |P| w), from x+ - c+ = M (x - c) + w): the ball does not wrap as a box does where the
        law turns the state, and the box keeps what the ball's shape does not. ``record``, a list: each sample's
        (centre, box radius, ball radius) is appended to it (the tests check true trajectories against them)."""
        x_star, riccati, c = design[0], design[3], design[4]
        root, inverse_root, ball_box = self._metric(riccati)
        rho = math.sqrt(float(radius @ np.abs(riccati) @ radius))
        for j in range(self.max_steps + 1):
            if record is not None:  # (centre, box radius, ball radius) of every sample, for the tests
                record.append((centre.copy(), radius.copy(), rho))
            offset = centre - x_star
            size = math.sqrt(max(float(offset @ riccati @ offset), 0.0))
            if (size + rho) * (1 + 1e-9) <= math.sqrt(c) or self._inside(design, centre, radius):
                return j
            step = self._step_box(centre, np.minimum(radius, _up(rho * ball_box)), design=design, parts=True)
            if step is None:
                return None
            box_centre, box_radius, next_centre, (m_lo, m_hi), w = step
            m_mid, m_rad = (m_lo + m_hi) / 2, (m_hi - m_lo) / 2
            rho = _up((np.linalg.norm(root @ m_mid @ inverse_root, 2)
                       + np.linalg.norm(np.abs(root) @ m_rad @ np.abs(inverse_root), 2)) * rho * (1 + 1e-9)
                      + math.sqrt(float(w @ np.abs(riccati) @ w)) + ROUNDING)
            # Both forms about the nominal centre: the box's own, re-centred, still holds every state.
            centre = next_centre
            radius = np.minimum(_up(np.abs(box_centre - centre) + box_radius), _up(rho * ball_box))
            if not self._clear(_down(centre - radius), _up(centre + radius), self.margins):
                return None
        return None

    def robust_plan(self, state, action, held=None) -> tuple[bool, int, np.ndarray | None]:
        """(certified, backup periods before the set, anchor) of the plan that applies ``action`` at the reading
        ``state`` for one period, then the backup law: for ``held`` (the standing plan's anchor) first, then the
        candidates of the first box's centre."""
        x = np.asarray(state, dtype=float)
        box = self._step_box(x, self._eps, proposal=action)
        if box is None or not self._clear(box[0] - box[1], box[0] + box[1], self.margins):
            return False, 0, None
        n, m = self.plant.n_states, self.plant.n_inputs
        designs = [] if held is None else [self._design_of(held, n, m)]
        for design in designs + self._candidates(box[0]):
            steps = self._tube(design, *box)
            if steps is not None:
                return True, steps, self._anchor_vector(design)
        return False, 0, None

    def _state_plan(self, x):
        """(certified, periods, anchor) of the backup law from the reading x itself."""
        first = None
        for design in self._candidates(x):
            if first is None:
                first = (False, 0, self._anchor_vector(design))
            if self._inside(design, x, self._eps):
                return True, 0, self._anchor_vector(design)
            box = self._step_box(x, self._eps, design=design)
            if box is None or not self._clear(box[0] - box[1], box[0] + box[1], self.margins):
                continue
            steps = self._tube(design, *box)
            if steps is not None:
                return True, steps + 1, self._anchor_vector(design)
        return first

    def certified(self, state) -> bool:
        return self._state_plan(np.asarray(state, dtype=float))[0]

    def plan(self, state) -> tuple[bool, np.ndarray]:
        ok, _, anchor = self._state_plan(np.asarray(state, dtype=float))
        return ok, anchor

    def _decide_row(self, i, x, proposal, mismatch, observed):
        had_plan = bool(self.has_plans[i])
        if mismatch:
            self.has_plans[i] = False  # the plan's boxes held no plant that reached this reading: void
        ok, steps, anchor = (False, 0, None) if mismatch else self.robust_plan(
            x, proposal, self.anchors[i] if had_plan else None)
        if ok:
            self.anchors[i], self.has_plans[i], self.plan_periods[i] = anchor, True, steps
            u, result = proposal, (proposal, False, True, False, steps, 1.0)
        else:
            if not self.has_plans[i] and not had_plan:
                # No plan: the backup law from the reading (uncertified), for its own nearest anchor.
                self.anchors[i] = self._anchor_vector(self._candidates(x)[0])
            u = self._kernel.saturated_law(x, self.anchors[i], self._centre, self._half, self._fraction)
            if not np.isfinite(u).all():
                self._warn_invalid(x)
                u, result = proposal, (proposal, False, False, True, steps, 1.0)
            else:
                self.plan_periods[i] = max(self.plan_periods[i] - 1, 0)
                result = (u, True, bool(self.has_plans[i]), False, steps, 0.0)
        if observed:
            box = self._step_box(x, self._eps, proposal=u)
            if box is None:
                self.predictions[i], self.prediction_radius[i] = np.nan, 0.0
            else:
                self.predictions[i], self.prediction_radius[i] = box
        return result


def _declares(model_error) -> bool:
    """Whether ``model_error`` declares any parameter error (0, None and an empty mapping do not)."""
    if model_error is None:
        return False
    if isinstance(model_error, (int, float, np.integer, np.floating)) and not isinstance(model_error, bool):
        return model_error != 0
    return True
