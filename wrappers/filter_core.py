"""The safety filter's core, for N >= 1 states: the ECBF QP proposes, the certificate decides.

Every filter of the package is an adapter on one :class:`SafetyFilter`: :class:`wrappers.ECBFSafetyWrapper`
(Gymnasium's ``Wrapper``, one state), :class:`wrappers.ECBFSafetyVectorWrapper` (Gymnasium's ``VectorWrapper``),
:class:`wrappers.ECBFSafetyVecEnv` (stable-baselines3's ``VecEnvWrapper``) and :class:`agents.ECBFCLFQP` (its own
QP, this core's barriers and certificate). The core holds what they share: the model, the barriers (one ECBF per
:class:`wrappers.BarrierOptions`), the QP's metric, the action map between the actions it is handed and the plant's
inputs, the certificate with every environment's stored plan, the checks of the actions and of the starts, and the
record of each step.

At the states x_k with nominal actions u_k it solves, for each k,

    u_safe_k = argmin_u ||u - u_k||^2   s.t.   L_f^{r_b} B(x_k) + L_g L_f^{r_b-1} B(x_k) u >= -K_b eta_b(x_k),
                                              u_min <= u <= u_max,

(eqs. 36-38, in the output metric ||A(x)(u - u_k)||^2 with ``metric="output"``), then the certificate accepts each
answer or replaces it with its backup action (:class:`wrappers.BackupCertificate`). N states go through
:meth:`SafetyFilter.filter` in one call of the compiled Lie derivatives and, with one barrier in the input metric,
the exact closed form of the projection onto a halfspace and a box for the whole batch
(:func:`wrappers.qp.project_onto_halfspace_box`); one state, every control period of a single wrapper, goes
through :meth:`SafetyFilter.filter_one`, on Python floats (the same closed form for one row, to rounding).
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np

from wrappers.action_map import ActionMap
from wrappers.caller import user_stacklevel, warn_once
from wrappers.certificate import BackupDecision, BackupWarning
from wrappers.filter_options import FilterOptions
from wrappers.filter_parts import RevealedModel, barriers_of, build_certificate, output_chains, recorded_options
from wrappers.filter_record import BatchFilterReport, reset_record
from wrappers.qp import SafetyQP, project_onto_halfspace_box

__all__ = ["SafetyFilter"]


def identity_map(action_space: gym.spaces.Box) -> ActionMap:
    """The :class:`wrappers.ActionMap` of actions that are the plant's inputs, within ``action_space``'s box."""
    shape = action_space.shape
    return ActionMap(scale=np.ones(shape), offset=np.zeros(shape),
                     low=np.asarray(action_space.low, dtype=float).reshape(shape),
                     high=np.asarray(action_space.high, dtype=float).reshape(shape))


class SafetyFilter:
    """The ECBF filter and its certificate, for one state or N at once.

    Parameters
    ----------
    plant : ControlAffinePlant
        The model the ECBF rows and the certificate are built from.
    action_space : gymnasium.spaces.Box
        One environment's action space (the actions this filter is handed), one entry per plant input.
    options : wrappers.FilterOptions, optional
        The barriers, the metric, the certificate's settings (None: the paper's bare ECBF) and what to do when a
        start fails Corollary 2; with ``**shorthand``, its flat keywords (:data:`wrappers.filter_options.SHORTHAND`).
    x0 : ndarray, shape (n,), optional
        The state default poles must satisfy Corollary 2 at (when no poles are given).
    env : gymnasium.Env or wrappers.filter_parts.RevealedModel, optional
        What the environment reveals to the certificate: its backup (``backup="auto"``) and its integrator (the
        default ``sampled_model``). Without it the filter is the bare ECBF.
    action_map : wrappers.ActionMap, optional
        From the actions to the plant's inputs (``RescaleAction`` and ``ClipAction`` below the filter,
        :func:`wrappers.action_map_of`); the box it gives, in the plant's units, is the QP's. Default: the actions
        are the inputs, within ``action_space``.
    owner : str
        Who filters, for the messages (``"the filter"``, ``"the controller"``).

    Notes
    -----
    Both paths give the same answers at the same state and nominal action, with the same flags: the one-barrier,
    input-metric problem by the same closed form (to rounding), the others by the same piqp QP
    (tests/test_vector_filter.py). The certificate keeps one plan per environment (:meth:`reset` starts them).
    """

    def __init__(self, plant, action_space: gym.spaces.Box, options: FilterOptions | None = None, *,
                 x0: np.ndarray | None = None, env=None, action_map: ActionMap | None = None,
                 owner: str = "the filter", **shorthand):
        self.options = FilterOptions.build(options, **shorthand)
        if not isinstance(action_space, gym.spaces.Box):
            raise TypeError(f"action_space must be a Box; got {action_space}")
        self.plant, self.owner = plant, owner
        self.action_shape = (plant.n_inputs,)
        if action_space.shape != self.action_shape:
            raise ValueError(f"action_space must have shape {self.action_shape}, one entry per plant input; got "
                             f"{action_space.shape}")
        self.action_map = identity_map(action_space) if action_map is None else action_map
        self._plant_units = self.action_map.identity
        self.certificates = barriers_of(plant, self.options, x0=x0)
        self.options = recorded_options(self.options, self.certificates)  # what it keeps pickles: no lambdas
        self.metric = self.options.metric
        self._output_chains = output_chains(plant, self.metric)
        self.u_min = np.asarray(self.action_map.low, dtype=float).reshape(self.action_shape)
        self.u_max = np.asarray(self.action_map.high, dtype=float).reshape(self.action_shape)
        self._qp = SafetyQP(plant.n_inputs, n_hard=len(self.certificates), u_min=self.u_min, u_max=self.u_max)
        self._identity = np.eye(plant.n_inputs)
        self._one_row_in_input_metric = len(self.certificates) == 1 and self.metric == "input"
        self._warned_invalid = False
        revealed = None if env is None else env if isinstance(env, RevealedModel) else RevealedModel.of(env)
        # Without an environment there is no integrator to predict with, nor a backup: the bare ECBF.
        self.backup_certificate = None if revealed is None else build_certificate(
            revealed, plant, self.certificates, self.u_min, self.u_max, self.options.certificate)

    @property
    def closed_form(self) -> bool:
        """Whether a batch is solved exactly in closed form (one barrier, input metric) rather than by piqp."""
        return len(self.certificates) == 1 and self._output_chains is None

    # -- the starts ----------------------------------------------------------------------------------------------------

    def reset(self, states, indices=None):
        """Check Corollary 2 at each start (``options.on_corollary2_failure``) and :meth:`start` the certificate's
        plans there.

        Parameters
        ----------
        states : array_like, shape (n,) or (N, n)
            One start, or one per environment.
        indices : array_like of int, optional
            With N states: the environments they start (after their autoreset); the other plans are kept.

        Returns
        -------
        dict or BatchFilterReport
            The record at reset (:func:`wrappers.filter_record.reset_record`) for one start, or for each.
        """
        states = np.asarray(states, dtype=float)
        for x0 in states[None] if states.ndim == 1 else states:
            for certificate in self.certificates:
                certificate.check_initial_state(x0, on_failure=self.options.on_corollary2_failure)
        certified = self.start(states, indices)
        if states.ndim == 1:
            x_list = states.tolist()
            return reset_record(self.plant.n_inputs, [c.lie.values(x_list)[0] for c in self.certificates],
                                None if self.backup_certificate is None else bool(certified[0]))
        barriers = np.stack([certificate.rows(states).eta[:, 0] for certificate in self.certificates], axis=1)
        return BatchFilterReport.at_reset(self.plant.n_inputs, barriers,
                                          None if self.backup_certificate is None else certified)

    def start(self, states, indices=None) -> np.ndarray:
        """Start the certificate's plans at ``states`` (one, shape (n,), or rows of environments ``indices``,
        default all) and return which are certified (all, without a certificate); an uncertified start warns
        (:class:`wrappers.BackupWarning`)."""
        states = np.asarray(states, dtype=float)
        rows = states[None] if states.ndim == 1 else states
        if self.backup_certificate is None:
            return np.ones(len(rows), dtype=bool)
        certified = np.atleast_1d(self.backup_certificate.reset(states, indices))
        if states.ndim == 1 and not certified[0]:
            warnings.warn(f"the initial state {states} has no certified backup trajectory: {self.owner} cannot "
                          "guarantee safety from it (the backup law is applied from each measured state, and a "
                          "proposal once it is certified; info['safety_filter']['certified'] says when)",
                          BackupWarning, stacklevel=user_stacklevel())
        elif not certified.all():
            starts = np.arange(len(rows)) if indices is None else np.atleast_1d(indices)
            warnings.warn(f"the initial states of environments {starts[~certified].tolist()} have no certified backup "
                          f"trajectory: {self.owner} cannot guarantee safety from them (the backup law is applied "
                          "from each measured state, and a proposal once it is certified)", BackupWarning,
                          stacklevel=user_stacklevel())
        return certified

    def certified(self, state) -> bool:
        """Whether ``state`` has a certified backup trajectory; with no certificate, whether it is inside every
        barrier's safe set."""
        x = np.asarray(state, dtype=float)
        if self.backup_certificate is None:
            return all(float(c.lie.values(x.tolist())[0]) >= 0 for c in self.certificates)
        return self.backup_certificate.certified(x)

    # -- the actions ---------------------------------------------------------------------------------------------------

    def validated_actions(self, actions, n_states: int | None = None) -> np.ndarray:
        """``actions`` as floats of shape (m,) (``n_states`` None: one state's) or (N, m); a scalar, or (N,), is
        taken for m = 1.

        Raises
        ------
        ValueError
            If ``actions`` is not real or has another shape (the message names the shape expected).
        """
        name, expected = ("action", self.action_shape) if n_states is None else \
            ("actions", (n_states, *self.action_shape))
        try:
            u = np.asarray(actions, dtype=float)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be a real array of shape {expected}; got {actions!r}") from error
        if u.shape == expected[:-1] and self.action_shape == (1,):
            u = u.reshape(expected)
        if u.shape != expected:
            rows = "" if n_states is None else ", one row per environment"
            raise ValueError(f"{name} must have shape {expected}{rows}; got shape {u.shape}")
        return u

    def _warn_invalid_nominal(self, which: str) -> None:
        """Once per filter: a nominal action was not finite, and 0 (the plant input) was filtered in its place."""
        warn_once(self, "_warned_invalid", f"{which} not finite; the filter uses the plant input 0 as the nominal "
                  "instead (reported as info['safety_filter']['nominal_invalid']; this warning is shown once)",
                  RuntimeWarning)

    # -- one state -----------------------------------------------------------------------------------------------------

    def filter_one(self, state, action, *, observed: bool = False) -> tuple[np.ndarray, dict]:
        """The safe action at one ``state`` (shape (n,)) for the nominal ``action`` [action units], and the record
        (``info["safety_filter"]``, the fields of :class:`wrappers.ECBFSafetyWrapper`'s Notes). ``observed``: the
        state is the one the plant reached under the action this filter returned last (the adapters' steps), to be
        checked against the model's prediction (:meth:`wrappers.BackupCertificate.decide`)."""
        u_action, u_plant, report = self.propose_one(state, action)
        if self.backup_certificate is None:
            return u_action, report
        decision = self.backup_certificate.decide(state, u_plant, observed=observed)
        if decision.proposal_share < 1.0:  # the backup action, or a certified blend of it with the proposal
            u_action = decision.u if self._plant_units else self.action_map.to_action(decision.u)
            report["u_safe"] = u_action.copy()
            report["plant_input"] = decision.u.copy()
            report["intervened"] = True
        report["backup"], report["certified"] = decision.backup, decision.certified
        report["backup_invalid"] = decision.backup_invalid
        report["proposal_share"] = decision.proposal_share
        report["model_mismatch"] = decision.model_mismatch
        return u_action, report

    def decide_one(self, state, u_plant) -> BackupDecision | None:
        """The certificate's decision on the plant input ``u_plant`` at ``state`` (None without a certificate): for a
        controller whose own QP proposes (:class:`agents.ECBFCLFQP`)."""
        return None if self.backup_certificate is None else self.backup_certificate.decide(state, u_plant)

    def propose_one(self, state, action) -> tuple[np.ndarray, np.ndarray, dict]:
        """(u_safe [action units], u_safe [plant units], record): the ECBF QP's answer at one state, before the
        certificate (the paper's filter)."""
        shape = self.action_shape
        if type(action) is np.ndarray and action.dtype == np.float64 and action.shape == shape:
            u_nominal = action  # what a policy in physical units passes every step: nothing to convert or check
        else:
            u_nominal = self.validated_actions(action)
        reference_list = u_nominal.tolist()
        nominal_invalid = not all(map(math.isfinite, reference_list))
        reference = u_nominal if self._plant_units else self.action_map.to_plant(u_nominal)
        if nominal_invalid:
            self._warn_invalid_nominal(f"the nominal action {u_nominal} is")
            reference = np.zeros(shape)
            reference_list = reference.tolist()
        elif not self._plant_units:
            reference_list = reference.tolist()

        x_list = state.tolist() if isinstance(state, np.ndarray) else np.asarray(state, dtype=float).tolist()
        if self._one_row_in_input_metric and self._qp.closed_form:
            # The common case (one barrier, the input metric): straight to the QP's closed form on floats, the
            # checks solve() would make done here already or below (a non-finite row goes the general way).
            a, b, chain = row = self.certificates[0].row_values(x_list)
            if math.isfinite(b) and all(map(math.isfinite, a)):
                return self._record_one(
                    u_nominal, self._qp.project_one_row(reference_list, a, b, reference_list, reference),
                    nominal_invalid, [chain[0]], reference_list, reference)
            rows = [row]
        else:
            rows = [certificate.row_values(x_list) for certificate in self.certificates]  # (a, b, chain), floats
        barriers = [row[2][0] for row in rows]
        if self._output_chains is None:
            # The input metric (here: several barriers, or closed_form=False): most steps change nothing, and the
            # QP says so on floats.
            result = self._qp.unconstrained(reference_list, [row[0] for row in rows], [row[1] for row in rows],
                                            reference)
            if result is not None:
                return self._record_one(u_nominal, result, nominal_invalid, barriers, reference_list, reference)
            metric = self._identity
        else:
            x = np.array(x_list)
            metric = np.array([chain(x)[2] for chain in self._output_chains])  # A(x), row j: L_g L_f^{r_j-1} y_j
        if len(rows) == 1:  # the common case, without building a matrix (SafetyQP takes (m,) and a float)
            hard_a, hard_b = np.array(rows[0][0]), rows[0][1]
        else:
            hard_a, hard_b = np.array([row[0] for row in rows]), np.array([row[1] for row in rows])
        result = self._qp.solve(metric, metric @ reference, hard_a=hard_a, hard_b=hard_b, cost_minimiser=reference)
        return self._record_one(u_nominal, result, nominal_invalid, barriers, reference_list, reference)

    def _record_one(self, u_nominal, result, nominal_invalid, barriers, reference_list, reference):
        """``(u_safe [action units], u_safe [plant units], record)`` from the QP's result; ``reference`` is the QP's
        nominal [plant units] and ``reference_list`` its ``tolist()``."""
        u_plant = result.u
        # Entry by entry, as np.array_equal would (the QP's u has the action's shape), on floats: cheaper; and not at
        # all when the QP handed the nominal itself back.
        intervened = nominal_invalid or (u_plant is not reference and u_plant.tolist() != reference_list)
        if self._plant_units:
            u_action = u_plant
        else:  # the nominal itself when nothing changed: no rounding through the map and back
            u_action = self.action_map.to_action(u_plant) if intervened else u_nominal
        return u_action, u_plant, {
            "u_nominal": u_nominal.copy(),
            "u_safe": u_action.copy(),
            "plant_input": u_plant.copy(),
            "intervened": intervened,
            "feasible": result.feasible,
            "status": result.status,
            "nominal_invalid": nominal_invalid,
            "barrier_slack": result.hard_slack,
            "barriers": np.array(barriers),
        }

    # -- N states ------------------------------------------------------------------------------------------------------

    def filter(self, states, actions, *, observed: bool = False) -> tuple[np.ndarray, BatchFilterReport]:
        """The safe actions at ``states`` (shape (N, n)) for the nominal ``actions`` (shape (N, m)) [action units];
        ``observed`` as for :meth:`filter_one`.

        Returns u_safe, shape (N, m) [action units], and the record of each environment. The certificate decides
        with the environments' stored plans (started at these states, with a warning for the uncertified ones, when
        :meth:`reset` has not started N of them).

        Raises
        ------
        ValueError
            If ``states`` does not have shape (N, n) or ``actions`` shape (N, m) (a flat (N,) is accepted when
            m = 1).

        Notes
        -----
        An ECBF row that is not finite at some state is handled there as :class:`wrappers.SafetyQP` handles it
        (an infeasible row: the least-violating action, ``feasible=False``, ``status="non-finite"``), as for one
        state; the other states are filtered as usual.
        """
        states = np.asarray(states, dtype=float)
        if states.ndim != 2 or states.shape[1] != self.plant.n_states:
            raise ValueError(f"states must have shape (N, {self.plant.n_states}), one state per row; got shape "
                             f"{states.shape}")
        n_batch = states.shape[0]
        u_nominal = self.validated_actions(actions, n_batch)
        reference = u_nominal if self._plant_units else self.action_map.to_plant(u_nominal)
        nominal_invalid = ~np.isfinite(reference).all(axis=1)
        if nominal_invalid.any():
            self._warn_invalid_nominal(f"the nominal actions of environments "
                                       f"{np.flatnonzero(nominal_invalid).tolist()} are")
            reference = np.where(nominal_invalid[:, None], 0.0, reference)

        rows = [certificate.rows(states) for certificate in self.certificates]
        if self.closed_form:
            u_plant, feasible, status, slack = self._project_each(reference, rows[0])
        else:
            a = np.stack([row.a for row in rows], axis=1)  # (N, n_barriers, m)
            b = np.stack([row.b for row in rows], axis=1)  # (N, n_barriers)
            u_plant, feasible, status, slack = self._solve_each(states, reference, a, b)
        decision = None
        if self.backup_certificate is not None:
            if len(self.backup_certificate.has_plans) != n_batch:
                self.start(states)  # the first call without a reset: the plans start here
            decision = self.backup_certificate.decide(states, u_plant, observed=observed)
            u_plant = decision.u
        intervened = nominal_invalid | (u_plant != reference).any(axis=1)
        # An action the filter left alone goes down as it came, with no rounding through the map and back.
        u_safe = u_plant if self._plant_units else np.where(intervened[:, None], self.action_map.to_action(u_plant),
                                                            u_nominal)
        return u_safe, BatchFilterReport(
            u_nominal=u_nominal.copy(),
            u_safe=u_safe.copy(),
            plant_input=u_plant.copy(),
            intervened=intervened,
            feasible=np.asarray(feasible, dtype=bool),
            status=np.asarray(status, dtype=object),
            nominal_invalid=nominal_invalid,
            barrier_slack=slack,
            barriers=rows[0].eta[:, :1] if len(rows) == 1 else np.stack([row.eta[:, 0] for row in rows], axis=1),
            backup=None if decision is None else decision.backup,
            certified=None if decision is None else decision.certified,
            backup_invalid=None if decision is None else decision.backup_invalid,
            proposal_share=None if decision is None else decision.proposal_share,
            model_mismatch=None if decision is None else decision.model_mismatch,
        )

    def _project_each(self, reference, row):
        """One barrier in the input metric: its rows as they come, (N, m) and (N,), without stacking (each array
        operation costs about a microsecond at any N), projected in closed form. The closed form is for finite rows;
        a state whose row is not finite goes to SafetyQP, which takes it as an infeasible row (as for one state)."""
        a, b = row.a, row.b
        broken = ~(np.isfinite(a).all(axis=1) & np.isfinite(b))
        if broken.any():
            a, b = np.where(broken[:, None], 0.0, a), np.where(broken, -1.0, b)
        solution = project_onto_halfspace_box(reference, a, b, self.u_min, self.u_max,
                                              relaxation_penalty=self._qp.relaxation_penalty)
        u, feasible, status, slack = solution.u, solution.feasible, solution.status, solution.slack[:, None]
        for k in np.flatnonzero(broken):
            result = self._qp.solve(self._identity, reference[k], hard_a=row.a[k, None], hard_b=row.b[k, None],
                                    cost_minimiser=reference[k])
            u[k], feasible[k], status[k], slack[k] = result.u, result.feasible, result.status, result.hard_slack
        return u, feasible, status, slack

    def _solve_each(self, states, reference, a, b):
        """State by state with piqp: several barriers, or the output metric."""
        n_batch = states.shape[0]
        if self._output_chains is None:
            metrics = np.broadcast_to(self._identity, (n_batch, self.plant.n_inputs, self.plant.n_inputs))
        else:
            # A(x_k), row j: L_g L_f^{r_j-1} y_j (eq. 4), for all states in one call per output.
            metrics = np.stack([chain.evaluate_batch(states)[2] for chain in self._output_chains], axis=1)
        u_safe = np.empty_like(reference)
        feasible = np.empty(n_batch, dtype=bool)
        status = np.empty(n_batch, dtype=object)
        slack = np.empty(b.shape)
        for k in range(n_batch):
            result = self._qp.solve(metrics[k], metrics[k] @ reference[k], hard_a=a[k], hard_b=b[k],
                                    cost_minimiser=reference[k])
            u_safe[k], feasible[k], status[k], slack[k] = result.u, result.feasible, result.status, result.hard_slack
        return u_safe, feasible, status, slack
