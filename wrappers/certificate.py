"""The backup certificate: the ECBF QP proposes, a verified backup trajectory decides (gatekeeper / model predictive
shielding: Agrawal, Chen and Panagou 2022; backup CBFs: Gurriet et al. 2018-2020, Chen et al. 2021).

At state x_k the QP's answer u_k is applied only if the trajectory that follows it is certified: the next state
x_{k+1} = Phi(x_k, u_k) by the environment's own integrator (exact zero-order hold on CartSpring-v0, its RK4 on
ElasticTwoLink-v0), then the backup law u = pi(x, a) applied every control period, for at most ``horizon``
seconds, keeps every barrier >= ``margin`` at every sample and enters the backup set S(a) = {V(x, a) <= c(a)},
which is invariant under the backup and lies inside every barrier's safe set (:mod:`safe_envs.backup`). If it is
not certified, the backup action of the plan certified at the step before, pi(x_k, a_{k-1}), is applied instead: on
the model that plan's trajectory continues from x_k, so it stays certified by induction and no new rollout is
needed. With ``blend_steps`` > 0 the certificate first searches, by bisection, the segment from that backup action
to the QP's answer for the action nearest the answer whose trajectory is certified, and applies it: where the
backup alone alternates between braking and the answer, one steady override (docs/safety.md measures it), for one
rollout per bisection step on the periods where the answer is rejected. From a certified start, whatever the
nominal actions, every sample stays in the safe set with ``margin`` to spare (on the model); ``margin`` also covers
the motion between samples (see :class:`BackupCertificate`), or ``check_between_samples`` certifies it.

The rollout is the hot path (up to horizon / dt closed-loop steps per control period), so it is compiled: the
plant's dynamics, the backup law, V, c(a), the anchor and the barriers are printed from sympy
(:mod:`wrappers.certificate_codegen`) ahead of the kernel (:mod:`wrappers.certificate_kernel`, a real Python file)
into one module of numba functions, compiled once per source (:mod:`wrappers.kernel_cache`). This module decides.
The rollout stops as soon as it enters the backup set.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy

from safe_envs.backup import BackupController
from safe_envs.base import SampledModel
from safe_envs.plant import ControlAffinePlant
from wrappers.caller import warn_once
from wrappers.certificate_codegen import certificate_source
from wrappers.certificate_kernel import BREACHED, CERTIFIED, HORIZON_EXCEEDED
from wrappers.kernel_cache import compiled_module

__all__ = ["BackupCertificate", "BackupDecision", "BackupWarning", "ModelMismatchWarning", "CERTIFIED", "BREACHED",
           "HORIZON_EXCEEDED"]


class BackupWarning(UserWarning):
    """A state has no certified backup trajectory, or the backup misbehaved: safety is no longer guaranteed."""


class ModelMismatchWarning(BackupWarning):
    """A measured state left the set the model predicted for it: the plant is not the model the certificate was
    given, and its guarantee is void until a proposal is certified again from a measured state."""


@dataclass(frozen=True)
class BackupDecision:
    """What the certificate decided at one control period, for one state or, from :meth:`BackupCertificate.decide`
    on N states, for each of them (every field an array over the states, first axis).

    Attributes
    ----------
    u : ndarray, shape (m,) or (N, m)
        The action to apply: the proposal when certified, else the backup action (always finite).
    backup : bool
        The backup action replaced the proposal.
    certified : bool
        The applied action has a certified backup trajectory behind it (False only from uncertified states).
    backup_invalid : bool
        The backup action was not finite; the proposal was applied instead.
    rollout_steps : int
        Closed-loop steps the rollout of the proposal took (0: the next state was already in the backup set).
    proposal_share : float
        Where ``u`` lies on the segment from the backup action (0) to the proposal (1): 1 when the proposal was
        applied, 0 when the backup action was, in between for a certified blend (``blend_steps`` > 0).
    model_mismatch : bool
        The state (a measurement, ``observed=True``) lay outside the set the model predicted for it at the decision
        before: the backup action was applied from it, reported uncertified.
    """

    u: np.ndarray
    backup: bool | np.ndarray
    certified: bool | np.ndarray
    backup_invalid: bool | np.ndarray
    rollout_steps: int | np.ndarray
    proposal_share: float | np.ndarray = 1.0
    model_mismatch: bool | np.ndarray = False


class BackupCertificate:
    """Decide each control period whether a proposed action may be applied: the gatekeeper of the safety filter.

    Parameters
    ----------
    plant : ControlAffinePlant
        The model the certificate predicts with (the filter's model).
    sampled_model : safe_envs.SampledModel
        How the environment steps it (``env.unwrapped.sampled_model``).
    backup : safe_envs.backup.BackupController
        The backup law and its invariant sets (``env.unwrapped.backup`` by default in the wrapper).
    barriers : sequence of sympy.Expr
        Every barrier B_i(x) the trajectory must keep >= ``margin``.
    u_min, u_max : array_like, shape (m,)
        The action bounds; the backup law is saturated into them.
    horizon : float, optional
        Longest backup rollout [s] (default ``backup.horizon``). A proposal whose rollout has not entered the backup
        set by then is not certified.
    margin : float or sequence of float
        Each barrier must be at least this at every sample of a certified trajectory [barrier units], default
        1e-4. Between samples a barrier of relative degree >= 2 dips below the chord between two samples by at
        most |B''| dt^2 / 8, so the margin covers the motion between samples when |B''| <= 8 margin / dt^2 on the
        trajectory (CartSpring-v0: |x3''| <= 32 m/s^2; ElasticTwoLink-v0: |p2y''| <= 3200 m/s^2).
    blend_steps : int, optional
        When the proposal is not certified, the bisection steps searched on the segment from the backup action u_b
        to the proposal u_p (default 0: apply u_b). Step j tries u_b + s (u_p - u_b) at the midpoint s of the
        current bracket [lo, hi], starting from [0, 1]; a certified try raises lo, a rejected one lowers hi. The
        action at the last certified s is applied, u_b when none was. Every applied action has a certified
        trajectory of its own, so the guarantee is unchanged (the box of the bounds is convex, so every blend
        is within them). Each step costs one rollout, on the periods where the proposal was rejected.
    check_between_samples : bool, optional
        Also certify every control period of the trajectory between its samples (default False): the cubic
        Hermite interpolant of each barrier through its values and its rates dB/dt = grad B (f + g u) at the
        period's two ends must stay >= 0 over the period. B differs from that interpolant by at most
        max |B''''| dt^4 / 384 over a period of dt (1.6e-16 s^4 |p2y''''| on ElasticTwoLink-v0, 1.6e-12 s^4
        |x3''''| on CartSpring-v0), which replaces the margin's assumption on |B''|. It costs two rate
        evaluations per sample.

    Notes
    -----
    Guarantee (on the model, with the bounds as given): if the state after ``reset`` is certified, every state at
    a control instant keeps every B_i >= margin, whatever the proposals. It does not cover model error (the
    environment differing from ``plant``): that needs a robust rollout (reachable tubes, or a margin grown with
    the horizon by the error's Lipschitz bound).

    What it does where the guarantee does not reach:

    - **No plan** (a start that cannot be certified, or after a mismatch), when the proposal is not certified
      either: the backup law from the state itself, for the state's own first candidate anchor (the best recovery
      known), reported ``backup=True, certified=False``, until a proposal is certified.
    - **A model mismatch** (with ``observed=True``: the states are the measurements the plant reached after the
      actions of the decision before): each is compared with the model's prediction for it, the environment's
      integrator from the state before under the action applied. A state further from it than
      :attr:`MISMATCH_TOLERANCE` (relative, in every entry; ``sampled_model.tolerance``) is not the model's: the
      stored plan is dropped, the backup action is applied from the state, the decision says
      ``model_mismatch=True, certified=False``, and a :class:`ModelMismatchWarning` is shown once. The tolerance
      is rounding's: on the exact model it never flags.
    """

    #: How far (relative to 1 + |x|, in every entry) a measured state may lie from the model's prediction before it
    #: is a mismatch: the environment's integrator and the compiled one differ only by rounding. Each certificate
    #: takes its sampled model's ``tolerance``; setting it to inf makes a certificate blind to the truth.
    MISMATCH_TOLERANCE: float

    def __init__(self, plant: ControlAffinePlant, sampled_model: SampledModel, backup: BackupController, barriers,
                 u_min, u_max, horizon: float | None = None, margin: float | Sequence[float] = 1e-4,
                 blend_steps: int = 0, check_between_samples: bool = False):
        if not isinstance(backup, BackupController):
            raise TypeError(f"backup must be a safe_envs.backup.BackupController (a law and its invariant sets) or "
                            f"None; got {type(backup).__name__}")
        self.plant, self.sampled_model, self.backup = plant, sampled_model, backup
        self.MISMATCH_TOLERANCE = float(sampled_model.tolerance)  # the environment's rounding, as it declares it
        self.barriers = [sympy.sympify(b) for b in barriers]
        margins = list(margin) if isinstance(margin, (list, tuple, np.ndarray)) else [margin] * len(self.barriers)
        if len(margins) != len(self.barriers) or not all(np.isfinite(m) and m >= 0 for m in margins):
            raise ValueError(f"margin must be one non-negative number or one per barrier ({len(self.barriers)}); "
                             f"got {margin!r}")
        self.margins = np.array(margins, dtype=float)
        horizon = backup.horizon if horizon is None else horizon
        if not (np.isfinite(horizon) and horizon > 0):
            raise ValueError(f"horizon must be a positive finite time [s]; got {horizon!r}")
        self.horizon = float(horizon)
        if isinstance(blend_steps, bool) or not isinstance(blend_steps, (int, np.integer)) or blend_steps < 0:
            raise ValueError(f"blend_steps must be a non-negative integer (bisection steps); got {blend_steps!r}")
        self.blend_steps = int(blend_steps)
        if not isinstance(check_between_samples, (bool, np.bool_)):
            raise ValueError(f"check_between_samples must be True or False; got {check_between_samples!r}")
        self.check_between_samples = bool(check_between_samples)
        self.max_steps = max(1, int(round(self.horizon / sampled_model.dt)))
        u_min, u_max = (np.asarray(v, dtype=float).reshape(plant.n_inputs) for v in (u_min, u_max))
        self._centre = np.where(np.isfinite(u_min + u_max), (u_min + u_max) / 2, 0.0)
        self._half = (u_max - u_min) / 2
        self._fraction = float(backup.linear_fraction)
        self.u_min, self.u_max = u_min, u_max
        self._kernel = compiled_module(self._source())
        self._validate_backup()
        # The stored plans, one row per environment filtered (one for a single filter, N for a batch): the anchor
        # of the plan certified last, and whether there is one (an uncertified start has none).
        self.anchors = np.zeros((0, len(backup.anchor_symbols)))
        self.has_plans = np.zeros(0, dtype=bool)
        # The model's prediction of each environment's next state under the action applied at the last observed
        # decision (NaN: none to compare with, after a reset).
        self.predictions = np.zeros((0, plant.n_states))
        self._warned_invalid = False
        self._warned_mismatch = False

    def __getstate__(self):
        # The compiled kernel is a module: pickle the definition and compile (or load numba's cache) on load.
        state = self.__dict__.copy()
        del state["_kernel"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._kernel = compiled_module(self._source())

    def _source(self) -> str:
        return certificate_source(self.plant, self.sampled_model, self.backup, self.barriers, self.margins.tolist())

    def _validate_backup(self, n_probes: int = 8) -> None:
        """A backup whose law or V is not finite, or has the wrong shape, at probe states near its rest states."""
        rng = np.random.default_rng(0)
        for _ in range(n_probes):
            x = rng.normal(scale=0.3, size=self.plant.n_states)
            a = self._kernel.anchors(x)[: len(self.backup.anchor_symbols)].copy()
            u = self._kernel.law(x, a)
            if u.shape != (self.plant.n_inputs,) or not np.isfinite(u).all():
                raise ValueError(f"backup law must give {self.plant.n_inputs} finite inputs at every state; at probe "
                                 f"state {x} it gave {u}")
            if not (np.isfinite(self._kernel.lyapunov(x, a)) and np.isfinite(self._kernel.level(a))):
                raise ValueError(f"backup's V(x, a) and level c(a) must be finite; not at probe state {x}")

    @property
    def _settings(self) -> tuple:
        """The kernel's arguments after the state (and action): margins, steps, saturation, the between check."""
        return (self.margins, self.max_steps, self._centre, self._half, self._fraction, self.check_between_samples)

    # -- the public API ---------------------------------------------------------------------------------------------

    @property
    def has_plan(self) -> bool:
        """Whether a certified plan stands behind the current state (of the first environment, the only one of a
        single filter; :attr:`has_plans` has every environment's)."""
        return bool(self.has_plans[0]) if len(self.has_plans) else False

    @property
    def anchor(self) -> np.ndarray | None:
        """The anchor a of the plan certified last (the pose its backup holds), or None without a plan (of the
        first environment; :attr:`anchors` has every environment's)."""
        return self.anchors[0].copy() if self.has_plan else None

    def plan_barriers(self, state, action, anchor=None, periods: int | None = None) -> np.ndarray:
        """Every barrier at each control instant of the plan that applies ``action`` at ``state`` for one period
        and then the backup for ``anchor`` (default: the stored plan's), for ``periods`` periods after the first
        (default: the horizon's), without stopping at the backup set. Shape (periods + 1, number of barriers); row
        0 is the state after ``action``. For plots of a plan, and for its sensitivity to the action."""
        anchor = self.anchor if anchor is None else np.asarray(anchor, dtype=float)
        if anchor is None:
            raise ValueError("anchor is needed when no plan is stored (reset at an uncertified state, or no reset)")
        periods = self.max_steps if periods is None else int(periods)
        if periods < 0:
            raise ValueError(f"periods must be a non-negative integer; got {periods}")
        out = np.empty((periods + 1, len(self.barriers)))
        self._kernel.plan_barriers(np.asarray(state, dtype=float), np.asarray(action, dtype=float), anchor,
                                   self._centre, self._half, self._fraction, out)
        return out

    def certified(self, state) -> bool:
        """Whether ``state`` has a certified backup trajectory of its own (changes nothing)."""
        outcome, _, _ = self._kernel.certify_state(np.asarray(state, dtype=float), *self._settings)
        return outcome == CERTIFIED

    def plan(self, state) -> tuple[bool, np.ndarray]:
        """(certified, anchor) of the plan that starts at ``state`` itself (changes nothing)."""
        outcome, _, anchor = self._kernel.certify_state(np.asarray(state, dtype=float), *self._settings)
        return outcome == CERTIFIED, anchor

    def reset(self, states, indices=None) -> bool | np.ndarray:
        """Start over: each state's own plan becomes its stored one when certified.

        Parameters
        ----------
        states : array_like, shape (n,) or (N, n)
            One state (a single filter: its plan is the only one stored) or one per environment.
        indices : array_like of int, optional
            With N states: the environments they belong to (after their reset), whose plans are replaced and the
            others kept. Default: the states are every environment's, and the plans start over for N.

        Returns whether each state is certified (a bool for one state, an array for N).
        """
        states = np.asarray(states, dtype=float)
        single = states.ndim == 1
        rows = states[None] if single else states
        if single or indices is None:
            self.anchors = np.zeros((len(rows), self.anchors.shape[1]))
            self.has_plans = np.zeros(len(rows), dtype=bool)
            self.predictions = np.full((len(rows), self.plant.n_states), np.nan)
            indices = np.arange(len(rows))
        certified = np.zeros(len(rows), dtype=bool)
        for row, (index, x) in enumerate(zip(np.atleast_1d(indices), rows)):
            # An uncertified plan's anchor is kept too, though no decision reads it (has_plans guards it).
            certified[row], self.anchors[index] = self.plan(x)
            self.has_plans[index] = certified[row]
            self.predictions[index] = np.nan  # a new start: nothing predicted it
        return bool(certified[0]) if single else certified

    def forget_predictions(self, indices=None) -> None:
        """Compare the next observed state of environments ``indices`` (default all) with nothing: for a state set
        by hand (a benchmark placing the plant, a test's jump) rather than reached by the plant."""
        self.predictions[slice(None) if indices is None else np.atleast_1d(indices)] = np.nan

    def decide(self, states, proposals, *, observed: bool = False) -> BackupDecision:
        """The action to apply at each state: its proposal if the trajectory after it is certified, else the backup
        action of the plan certified before (whose trajectory continues from the state, on the model). With no plan
        (an uncertified start, or after a mismatch) and a proposal that is not certified, the backup law from the
        state itself, reported uncertified. A certified action's plan becomes the stored one.

        Parameters
        ----------
        states : array_like, shape (n,) or (N, n)
            One state (the stored plan of a single filter) or one per environment of the stored plans (N of them:
            :meth:`reset` with N states first).
        proposals : array_like, shape (m,) or (N, m)
            The actions proposed [plant units].
        observed : bool
            The states are what the plants reached after the actions of the last observed decision (the filters'
            adapters, every step): each is checked against the model's prediction for it (the mismatch monitor,
            see the Notes of :class:`BackupCertificate`), and the prediction of the action applied now is stored.

        Returns
        -------
        BackupDecision
            For one state, its fields scalars; for N, arrays over the states.
        """
        states = np.asarray(states, dtype=float)
        if states.ndim == 1:
            return self._decide_one(states, proposals, observed)
        if len(states) != len(self.has_plans):
            raise ValueError(f"states must have one row per stored plan ({len(self.has_plans)}; reset() with the "
                             f"environments' states starts them); got {len(states)}")
        proposals = np.asarray(proposals, dtype=float)
        mismatch = self._mismatched(states) if observed else np.zeros(len(states), dtype=bool)
        had_plan = self.has_plans
        self.has_plans = had_plan & ~mismatch  # a plan predicted a state the plant did not reach: void
        outcomes, steps, new_anchors = self._kernel.certify_actions(states, proposals, *self._settings)
        accepted = (outcomes == CERTIFIED) & ~mismatch
        has_plan = self.has_plans
        rejected = ~accepted
        u = proposals.copy()
        backup = np.zeros(len(states), dtype=bool)
        certified = accepted | has_plan
        invalid = np.zeros(len(states), dtype=bool)
        if rejected.any():
            index = np.flatnonzero(rejected)
            fallback = self._kernel.backup_actions(states[index], self._recovery_anchors(states[index],
                                                                                         had_plan[index], index),
                                                   self._centre, self._half, self._fraction)
            finite = np.isfinite(fallback).all(axis=1)
            u[index[finite]] = fallback[finite]
            backup[index[finite]] = True
            invalid[index[~finite]] = True
            certified[index[~finite]] = False
        anchors = np.where(accepted[:, None], new_anchors, self.anchors)
        share = np.where(backup, 0.0, 1.0)
        blendable = backup & has_plan  # a blend is certified against a standing plan's backup action only
        if self.blend_steps and blendable.any():
            index = np.flatnonzero(blendable)
            share[index], u[index], anchors[index] = self._blend_batch(states[index], u[index], proposals[index],
                                                                       anchors[index])
            backup[index] = share[index] == 0.0
        self.anchors, self.has_plans = anchors, has_plan | accepted
        if observed:
            self.predictions = np.array([self._kernel.step(x, action) for x, action in zip(states, u)])
        if invalid.any():
            self._warn_invalid(states[np.flatnonzero(invalid)[0]])
        return BackupDecision(u, backup, certified, invalid, steps, share, mismatch)

    def _decide_one(self, x: np.ndarray, proposal, observed: bool) -> BackupDecision:
        """:meth:`decide` at one state, on floats where it can: the single filter's path, every control period."""
        if len(self.has_plans) != 1:  # no reset yet: one environment, without a plan
            self.anchors, self.has_plans = np.zeros((1, self.anchors.shape[1])), np.zeros(1, dtype=bool)
            self.predictions = np.full((1, self.plant.n_states), np.nan)
        if observed and self._mismatched(x[None])[0]:
            anchor = self._recovery_anchors(x[None], self.has_plans, [0])[0]
            self.has_plans[0] = False
            decision = self._recover(x, proposal, anchor, 0, mismatch=True)
        else:
            decision = self._decide_planned(x, proposal)
        if observed:
            self.predictions[0] = self._kernel.step(x, decision.u)
        return decision

    def _decide_planned(self, x: np.ndarray, proposal) -> BackupDecision:
        """The decision at one state whose measurement agrees with the model."""
        outcome, steps, anchor = self._kernel.certify_action(x, proposal, *self._settings)
        if outcome == CERTIFIED:
            self.anchors[0], self.has_plans[0] = anchor, True
            return BackupDecision(proposal, False, True, False, int(steps))
        if not self.has_plans[0]:
            # No plan stands behind this state (an uncertified start, or after a mismatch): nothing is guaranteed,
            # and the backup law from here is the best recovery known, until a proposal is certified.
            return self._recover(x, proposal, self._recovery_anchors(x[None], self.has_plans, [0])[0], int(steps))
        u = self._kernel.saturated_law(x, self.anchors[0], self._centre, self._half, self._fraction)
        if not np.isfinite(u).all():
            self._warn_invalid(x)
            return BackupDecision(proposal, False, False, True, int(steps))
        if not self.blend_steps:
            return BackupDecision(u, True, True, False, int(steps), 0.0)
        # The bisection of the batch (_blend_batch) for this one state; a certified blend's plan is stored.
        shares, actions, anchors = self._blend_batch(x[None], u[None], np.asarray(proposal, dtype=float)[None],
                                                     self.anchors[:1])
        share = float(shares[0])
        if share > 0.0:
            self.anchors[0] = anchors[0]
        return BackupDecision(actions[0], share == 0.0, True, False, int(steps), share)

    def _recover(self, x: np.ndarray, proposal, anchor: np.ndarray, steps: int, mismatch: bool = False):
        """The uncertified decision at one state without a plan: the backup action for ``anchor`` from ``x``
        (the proposal, flagged ``backup_invalid``, if that is not finite)."""
        u = self._kernel.saturated_law(x, anchor, self._centre, self._half, self._fraction)
        if not np.isfinite(u).all():
            self._warn_invalid(x)
            return BackupDecision(proposal, False, False, True, steps, 1.0, mismatch)
        return BackupDecision(u, True, False, False, steps, 0.0, mismatch)

    def _recovery_anchors(self, states: np.ndarray, had_plan, index) -> np.ndarray:
        """The anchors the backup acts for at ``states``, of environments ``index``: the stored plan's where one stood
        before this decision (``had_plan``, even if a mismatch has just voided it), else each state's own first
        candidate."""
        anchors = self.anchors[index].copy()
        k = anchors.shape[1]
        for row, (x, planned) in enumerate(zip(states, had_plan)):
            if not planned:
                anchors[row] = self._kernel.anchors(x)[:k]
        return anchors

    def _mismatched(self, states: np.ndarray) -> np.ndarray:
        """Which measured ``states`` lie outside the model's prediction for them (rows without one: False); warns
        once (:class:`ModelMismatchWarning`)."""
        predicted = self.predictions
        known = np.isfinite(predicted).all(axis=1)
        with np.errstate(invalid="ignore"):
            far = ~(np.abs(states - predicted) <= self._allowed_deviation()).all(axis=1)
        mismatch = known & far
        if mismatch.any():
            row = int(np.flatnonzero(mismatch)[0])
            warn_once(self, "_warned_mismatch", self._mismatch_message(states, row), ModelMismatchWarning)
        return mismatch

    def _allowed_deviation(self) -> np.ndarray:
        """How far each measured state may lie from its prediction, entrywise: rounding's."""
        return self.MISMATCH_TOLERANCE * (1.0 + np.abs(self.predictions))

    def _mismatch_message(self, states: np.ndarray, row: int) -> str:
        return (f"the measured state {states[row]} is not the model's prediction {self.predictions[row]} (environment "
                f"{row}): the plant is not the certificate's model, and its guarantee is void; the backup is applied "
                "from the measured state until a proposal is certified again (info['safety_filter']['model_mismatch']; "
                "shown once)")

    def _warn_invalid(self, x) -> None:
        warn_once(self, "_warned_invalid", f"the backup action at state {x} is not finite; the proposal is applied "
                  "instead (info['safety_filter']['backup_invalid']; shown once)", BackupWarning)

    def _blend_batch(self, states, backup_actions, proposals, anchors):
        """The bisection of ``blend_steps`` steps for N states at once: (shares, actions, anchors), the anchors
        updated where a blend was certified (the last certified try of each state)."""
        low, high = np.zeros(len(states)), np.ones(len(states))
        share, actions, anchors = np.zeros(len(states)), backup_actions.copy(), anchors.copy()
        for _ in range(self.blend_steps):
            middle = 0.5 * (low + high)
            trials = backup_actions + middle[:, None] * (proposals - backup_actions)
            outcomes, _, trial_anchors = self._kernel.certify_actions(states, trials, *self._settings)
            ok = outcomes == CERTIFIED
            low, high = np.where(ok, middle, low), np.where(ok, high, middle)
            share[ok], actions[ok], anchors[ok] = middle[ok], trials[ok], trial_anchors[ok]
        return share, actions, anchors
