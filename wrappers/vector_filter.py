"""The ECBF safety filter for vector environments: one call filters the actions of every sub-environment.

At N states x_k with nominal actions u_k the filter solves, for each k, the problem of
:class:`wrappers.ECBFSafetyWrapper`,

    u_safe_k = argmin_u ||u - u_k||^2   s.t.   L_f^{r_b} B(x_k) + L_g L_f^{r_b-1} B(x_k) u >= -K_b eta_b(x_k),
                                              u_min <= u <= u_max,

with the ECBF rows (eqs. 36-38) of all N states evaluated in one call of the compiled Lie derivatives. With one
barrier and the input metric the problem is the Euclidean projection onto a halfspace intersected with a box, which
has an exact solution computed for the whole batch at once (:func:`wrappers.qp.project_onto_halfspace_box`, the
closed form :class:`wrappers.SafetyQP` uses for one problem); several barriers, or the output metric, are solved
state by state with :class:`wrappers.SafetyQP` (piqp).

Two wrappers put the filter in front of a vector environment: :class:`ECBFSafetyVectorWrapper` for Gymnasium's
``SyncVectorEnv`` and ``AsyncVectorEnv`` (``gym.make_vec(..., vectorization_mode="sync" or "async")``) and
:class:`ECBFSafetyVecEnv` for a stable-baselines3 ``DummyVecEnv`` or ``SubprocVecEnv`` (stable-baselines3, the
optional ``rl`` extra, is imported on its first use). With worker processes the filter still runs here, on the
states the workers send back (:mod:`wrappers.sub_envs`).
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.plant import ControlAffinePlant
from wrappers.qp import BatchProjection, SafetyQP, project_onto_halfspace_box
from wrappers.certificate import BackupWarning
from wrappers.filter_options import FilterOptions
from wrappers.filter_parts import barriers_of, build_certificate, filter_plant, output_chains, recorded_options
from wrappers.filter_record import reset_record
from wrappers.sub_envs import gymnasium_sub_envs, sb3_sub_envs
from wrappers.symbolic_barrier import recorded_barriers

__all__ = [
    "BatchFilterReport",
    "BatchProjection",
    "BatchSafetyFilter",
    "ECBFSafetyVecEnv",
    "ECBFSafetyVectorWrapper",
    "project_onto_halfspace_box",
]

@dataclass(frozen=True)
class BatchFilterReport:
    """The diagnostics of one batched filter call: per environment, what ``info["safety_filter"]`` of
    :class:`wrappers.ECBFSafetyWrapper` holds, stacked along the first axis.

    Attributes
    ----------
    u_nominal, u_safe : ndarray, shape (N, m)
        The actions asked for and applied [action units].
    plant_input : ndarray, shape (N, m)
        The applied inputs in the plant's units (``u_safe`` itself unless action wrappers between the filter and the
        plants rescale; see :mod:`wrappers.action_map`).
    intervened : ndarray of bool, shape (N,)
        The applied action differs from the nominal one.
    feasible : ndarray of bool, shape (N,)
        Every ECBF row held within the bounds.
    status : ndarray of str, shape (N,)
        The QP status (see :class:`wrappers.QPResult`).
    nominal_invalid : ndarray of bool, shape (N,)
        The nominal action was not finite and 0 was filtered in its place.
    barrier_slack : ndarray, shape (N, n_barriers)
        Violation of each ECBF row (0 when feasible), in the row's units.
    barriers : ndarray, shape (N, n_barriers)
        B_i at the states filtered.
    backup, certified, backup_invalid : ndarray of bool, shape (N,), or None
        With a certificate: the backup action replaced the QP's answer; a certified backup trajectory stands
        behind the applied action; the backup action was not finite. None without one.
    proposal_share : ndarray, shape (N,), or None
        With a certificate: where the applied action lies from the backup action (0) to the QP's answer (1).
    """

    u_nominal: np.ndarray
    u_safe: np.ndarray
    plant_input: np.ndarray
    intervened: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    nominal_invalid: np.ndarray
    barrier_slack: np.ndarray
    barriers: np.ndarray
    backup: np.ndarray | None = None
    certified: np.ndarray | None = None
    backup_invalid: np.ndarray | None = None
    proposal_share: np.ndarray | None = None

    @classmethod
    def at_reset(cls, n_inputs: int, barriers: np.ndarray, certified: np.ndarray | None) -> BatchFilterReport:
        """The record at reset: per environment :func:`wrappers.filter_record.reset_record` (nothing applied,
        status ``"reset"``), with ``barriers`` (N, n_barriers) at the starts and, with a certificate, ``certified``."""
        barriers = np.asarray(barriers, dtype=float)
        record = reset_record(n_inputs, barriers[0], None if certified is None else True)
        # The same record for every environment, as arrays over them (the status as strings, as filter() gives it).
        fields = {name: np.repeat(np.asarray(value, dtype=object if name == "status" else None)[None], len(barriers),
                                  axis=0) for name, value in record.items()}
        fields["barriers"] = barriers.copy()
        if certified is not None:
            fields["certified"] = np.asarray(certified, dtype=bool)
        return cls(**fields)

    def for_env(self, index: int) -> dict:
        """Environment ``index``'s entry, the same dict (types included) as the single wrapper's
        ``info["safety_filter"]``."""
        entry = {
            "u_nominal": self.u_nominal[index].copy(),
            "u_safe": self.u_safe[index].copy(),
            "plant_input": self.plant_input[index].copy(),
            "intervened": bool(self.intervened[index]),
            "feasible": bool(self.feasible[index]),
            "status": str(self.status[index]),
            "nominal_invalid": bool(self.nominal_invalid[index]),
            "barrier_slack": self.barrier_slack[index].copy(),
            "barriers": self.barriers[index].copy(),
        }
        if self.backup is not None:  # with a certificate, as the single wrapper reports
            entry.update(backup=bool(self.backup[index]), certified=bool(self.certified[index]),
                         backup_invalid=bool(self.backup_invalid[index]),
                         proposal_share=float(self.proposal_share[index]))
        return entry

    def vector_info(self) -> dict:
        """Gymnasium's vector form: each field an array over environments with its ``"_<field>"`` mask (all
        True: every environment is filtered at every step), as ``VectorEnv._add_info`` builds it."""
        info = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if value is None:  # no certificate: no backup fields
                continue
            info[field.name] = value.copy()
            info[f"_{field.name}"] = np.ones(len(value), dtype=bool)
        return info


class BatchSafetyFilter:
    """The ECBF filter of :class:`wrappers.ECBFSafetyWrapper` for N states at once.

    Parameters
    ----------
    plant : ControlAffinePlant
        The model the ECBF rows are built from.
    action_space : gymnasium.spaces.Box
        One environment's action space: its bounds [action units] enter the QP.
    options, **shorthand
        The filter's options (:class:`wrappers.FilterOptions`, or its flat keywords), as for
        :class:`wrappers.ECBFSafetyWrapper`; the certificate is certified in batch (one compiled call rolls out
        every environment's backup) and needs ``env``.
    x0 : ndarray, shape (n,), optional
        The state default poles must satisfy Corollary 2 at (when no poles are given).
    env : gymnasium.Env, optional
        One unwrapped environment, for its backup (``backup="auto"``) and its integrator (``sampled_model``).
        Without it the filter is the bare ECBF.

    Notes
    -----
    With one barrier and ``metric="input"`` every problem is solved by :func:`project_onto_halfspace_box`; else each
    state's QP goes to one :class:`wrappers.SafetyQP`, as in the single wrapper. Either way u_safe agrees with the
    single wrapper's at the same state and nominal action, with the same flags: the single wrapper solves the one-
    barrier, input-metric problem with the same closed form (to rounding), and the others with the same piqp QP.
    """

    def __init__(self, plant, action_space: gym.spaces.Box, options: FilterOptions | None = None, *,
                 x0: np.ndarray | None = None, env=None, **shorthand):
        self.options = FilterOptions.build(options, **shorthand)
        if not isinstance(action_space, gym.spaces.Box):
            raise TypeError(f"action_space must be a Box; got {action_space}")
        self.plant = plant
        self.action_shape = (plant.n_inputs,)
        if action_space.shape != self.action_shape:
            raise ValueError(f"action_space must have shape {self.action_shape}, one entry per plant input; got "
                             f"{action_space.shape}")
        self.certificates = barriers_of(plant, self.options, x0=x0)
        self.options = recorded_options(self.options, self.certificates)  # what it keeps pickles: no lambdas
        self.metric = self.options.metric
        self._output_chains = output_chains(plant, self.metric)
        self.u_min = np.asarray(action_space.low, dtype=float).reshape(self.action_shape)
        self.u_max = np.asarray(action_space.high, dtype=float).reshape(self.action_shape)
        self._qp = SafetyQP(plant.n_inputs, n_hard=len(self.certificates), u_min=self.u_min, u_max=self.u_max)
        self._warned_invalid = False
        # Without an environment there is no integrator to predict with, nor a backup: the bare ECBF.
        self.backup_certificate = None if env is None else build_certificate(
            env, plant, self.certificates, self.u_min, self.u_max, self.options.certificate)
        self._anchors: np.ndarray | None = None  # per environment: the anchor of the plan certified last
        self._has_plan: np.ndarray | None = None

    def start(self, states, indices=None) -> np.ndarray:
        """Start the certificate's plans at ``states`` (rows; of environments ``indices``, default all, after a
        reset) and return which are certified; an uncertified one warns (:class:`wrappers.BackupWarning`)."""
        states = np.asarray(states, dtype=float).reshape(-1, self.plant.n_states)
        if self.backup_certificate is None:
            return np.ones(len(states), dtype=bool)
        if indices is None:
            indices = np.arange(len(states))
            self._anchors = np.zeros((len(states), len(self.backup_certificate.backup.anchor_symbols)))
            self._has_plan = np.zeros(len(states), dtype=bool)
        certified = np.zeros(len(states), dtype=bool)
        for row, (index, x) in enumerate(zip(np.atleast_1d(indices), states)):
            self._has_plan[index], self._anchors[index] = self.backup_certificate.plan(x)
            certified[row] = self._has_plan[index]
        if not certified.all():
            warnings.warn(f"the initial states of environments {np.atleast_1d(indices)[~certified].tolist()} have no "
                          "certified backup trajectory: the filter cannot guarantee safety from them",
                          BackupWarning, stacklevel=3)
        return certified

    @property
    def closed_form(self) -> bool:
        """Whether the batch is solved exactly in closed form (one barrier, input metric) rather than by piqp."""
        return len(self.certificates) == 1 and self._output_chains is None

    def filter(self, states, actions) -> tuple[np.ndarray, BatchFilterReport]:
        """The safe actions at ``states`` (shape (N, n)) for the nominal ``actions`` (shape (N, m)) [action units].

        Returns u_safe, shape (N, m), and the diagnostics.

        Raises
        ------
        ValueError
            If ``states`` does not have shape (N, n) or ``actions`` shape (N, m) (a flat (N,) is accepted when
            m = 1).

        Notes
        -----
        An ECBF row that is not finite at some state is handled there as :class:`wrappers.SafetyQP` handles it
        (an infeasible row: the least-violating action, ``feasible=False``, ``status="non-finite"``), as in the
        single wrapper; the other states are filtered as usual.
        """
        states = np.asarray(states, dtype=float)
        if states.ndim != 2 or states.shape[1] != self.plant.n_states:
            raise ValueError(f"states must have shape (N, {self.plant.n_states}), one state per row; got shape "
                             f"{states.shape}")
        n_batch = states.shape[0]
        u_nominal = self._validated_actions(actions, n_batch)
        nominal_invalid = ~np.isfinite(u_nominal).all(axis=1)
        reference = u_nominal
        if nominal_invalid.any():
            if not self._warned_invalid:
                warnings.warn(
                    f"the nominal actions of environments {np.flatnonzero(nominal_invalid).tolist()} are not finite; "
                    "the filter uses 0 as their nominal instead (reported as info['safety_filter']['nominal_invalid']; "
                    "this warning is shown once)",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._warned_invalid = True
            reference = np.where(nominal_invalid[:, None], 0.0, u_nominal)

        rows = [certificate.rows(states) for certificate in self.certificates]
        if self.closed_form:
            # One barrier: its rows as they come (N, m) and (N,), without stacking (each array operation costs
            # about a microsecond at any N). The closed form is for finite rows; a state whose row is not finite
            # goes to SafetyQP, which takes it as an infeasible row (the single wrapper does the same).
            a, b = rows[0].a, rows[0].b
            broken = ~(np.isfinite(a).all(axis=1) & np.isfinite(b))
            if broken.any():
                a, b = np.where(broken[:, None], 0.0, a), np.where(broken, -1.0, b)
            solution = project_onto_halfspace_box(reference, a, b, self.u_min, self.u_max,
                                                  relaxation_penalty=self._qp.relaxation_penalty)
            u_safe, feasible, status, slack = solution.u, solution.feasible, solution.status, solution.slack[:, None]
            if broken.any():
                identity = np.eye(self.plant.n_inputs)
                for k in np.flatnonzero(broken):
                    result = self._qp.solve(identity, reference[k], hard_a=rows[0].a[k, None],
                                            hard_b=rows[0].b[k, None], cost_minimiser=reference[k])
                    u_safe[k], feasible[k], status[k], slack[k] = (result.u, result.feasible, result.status,
                                                                   result.hard_slack)
        else:
            a = np.stack([row.a for row in rows], axis=1)  # (N, n_barriers, m)
            b = np.stack([row.b for row in rows], axis=1)  # (N, n_barriers)
            u_safe, feasible, status, slack = self._solve_each(states, reference, a, b)
        backup = certified = backup_invalid = share = None
        if self.backup_certificate is not None:
            if self._has_plan is None or len(self._has_plan) != n_batch:
                self.start(states)  # first call without a reset: plans start here
            u_safe, backup, certified, backup_invalid, self._anchors, self._has_plan, share = (
                self.backup_certificate.decide_batch(states, u_safe, self._anchors, self._has_plan))
        return u_safe, BatchFilterReport(
            u_nominal=u_nominal.copy(),
            u_safe=u_safe.copy(),
            plant_input=u_safe.copy(),
            intervened=nominal_invalid | (u_safe != u_nominal).any(axis=1),
            feasible=np.asarray(feasible, dtype=bool),
            status=np.asarray(status, dtype=object),
            nominal_invalid=nominal_invalid,
            barrier_slack=slack,
            barriers=rows[0].eta[:, :1] if len(rows) == 1 else np.stack([row.eta[:, 0] for row in rows], axis=1),
            backup=backup,
            certified=certified,
            backup_invalid=backup_invalid,
            proposal_share=share,
        )

    def _solve_each(self, states, reference, a, b):
        """State by state with piqp: several barriers, or the output metric."""
        n_batch = states.shape[0]
        if self._output_chains is None:
            metrics = np.broadcast_to(np.eye(self.plant.n_inputs), (n_batch, self.plant.n_inputs, self.plant.n_inputs))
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

    def _validated_actions(self, actions, n_batch: int) -> np.ndarray:
        expected = (n_batch, *self.action_shape)
        try:
            u = np.asarray(actions, dtype=float)
        except (TypeError, ValueError) as error:
            raise ValueError(f"actions must be a real array of shape {expected}; got {actions!r}") from error
        if u.shape == (n_batch,) and self.action_shape == (1,):
            u = u.reshape(expected)
        if u.shape != expected:
            raise ValueError(f"actions must have shape {expected}, one row per environment; got shape {u.shape}")
        return u

    def check_initial_states(self, states, on_failure: str) -> None:
        """Check Corollary 2 at each state (rows of ``states``) for every barrier; see
        :meth:`wrappers.ExponentialCBF.check_initial_state`."""
        for x0 in np.asarray(states, dtype=float):
            for certificate in self.certificates:
                certificate.check_initial_state(x0, on_failure=on_failure)


def _filter_over(envs, action_space, owner: str, options: FilterOptions, plant=None, action_map=None):
    """The unwrapped sub-environments, and the batched filter built with ``options`` on ``plant`` or, by default, on
    their plant (checked to be one), with default poles chosen at the first sub-environment's state as the single
    wrapper chooses them at its own. With an ``action_map`` (:class:`wrappers.action_map.ActionMap`) the filter
    works in the plants' units, on its box."""
    bases = [env.unwrapped for env in envs]
    env_plants = [getattr(base, "plant", None) for base in bases]
    if plant is None and any(other is None for other in env_plants):
        raise TypeError(f"{owner} needs a model of the sub-environments and none was given: "
                        f"sub-environment {env_plants.index(None)} reveals no 'plant'; give the model as "
                        "plant= (a safe_envs.ControlAffinePlant; env.unwrapped.state is read as its state, see "
                        "docs/custom_plant.md), or use environments that reveal their plant (safe_envs.PlantEnv)")
    env_plant = env_plants[0]
    for index, other in enumerate(env_plants[1:], start=1):
        # A model given explicitly may stand for sub-environments that differ (randomised parameters, say).
        if plant is None and other is not env_plant and not (
            other.state_symbols == env_plant.state_symbols
            and other.drift == env_plant.drift
            and other.input_matrix == env_plant.input_matrix
            and other.barrier == env_plant.barrier
        ):
            raise ValueError(f"{owner} filters all sub-environments with one model: sub-environment {index} has a "
                             f"different plant from sub-environment 0 ({other.name!r} vs {env_plant.name!r}); "
                             "give the model to filter with as plant=")
    model = filter_plant(plant, env_plant, action_space, owner=owner)
    if action_map is not None and not (action_map.identity and np.array_equal(action_map.low, action_space.low)
                                       and np.array_equal(action_map.high, action_space.high)):
        action_space = gym.spaces.Box(action_map.low, action_map.high, dtype=np.float64)
    first_state = getattr(bases[0], "state", None)  # none before the first reset, on some environments
    batch_filter = BatchSafetyFilter(model, action_space, options,
                                     x0=None if first_state is None else np.asarray(first_state, dtype=float),
                                     env=bases[0])
    return bases, batch_filter


def _filter_in_action_units(batch_filter: BatchSafetyFilter, action_map, states, actions):
    """``batch_filter.filter`` for actions in the units of the vector environment's actions, mapped to the plants'
    inputs and back by ``action_map`` (None or the identity: the actions are the inputs)."""
    if action_map is None or action_map.identity:
        return batch_filter.filter(states, actions)
    u_nominal = batch_filter._validated_actions(actions, len(states))
    u_plant, report = batch_filter.filter(states, action_map.to_plant(u_nominal))
    # An action the filter left alone goes down as it came, with no rounding through the map and back.
    u_safe = np.where(report.intervened[:, None], action_map.to_action(u_plant), u_nominal)
    return u_safe, dataclasses.replace(report, u_nominal=u_nominal.copy(), u_safe=u_safe.copy())


class ECBFSafetyVectorWrapper(gym.vector.VectorWrapper, gym.utils.RecordConstructorArgs):
    """Filter the actions of every sub-environment of a Gymnasium ``SyncVectorEnv`` or ``AsyncVectorEnv`` through the
    ECBF QP.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        From ``gym.make_vec(id, num_envs, vectorization_mode="sync")`` or ``"async"`` (possibly wrapped), over
        environments whose ``unwrapped`` has ``state`` and, unless ``plant`` is given, ``plant`` (those of
        :mod:`safe_envs`), all with the same plant.
    options, **shorthand
        The filter's options (:class:`wrappers.FilterOptions`, or its flat keywords), as for
        :class:`wrappers.ECBFSafetyWrapper`, certified in batch.
    plant : ControlAffinePlant, optional
        The model every sub-environment is filtered with (default: the sub-environments' own, which must then be
        one). The state is always ``env.unwrapped.state`` (no
        ``state=`` reader: with worker processes it would have to run in the workers); an environment that keeps it
        elsewhere takes one :class:`wrappers.ECBFSafetyWrapper` per sub-environment.

    Notes
    -----
    ``info["safety_filter"]`` holds the single wrapper's fields (``u_nominal``, ``u_safe``, ``intervened``,
    ``feasible``, ``status``, ``nominal_invalid``, ``barrier_slack``, ``barriers``) as arrays over the sub-
    environments, each with its ``"_<field>"`` mask, and ``info["_safety_filter"]`` marks every environment: the
    layout Gymnasium gives dict-valued infos. Corollary 2 is checked after ``reset`` and after each autoreset.
    With the default autoreset mode (next step) the step that resets a sub-environment ignores its action; the
    filter still reports on it, at the state before the reset.

    On an ``AsyncVectorEnv`` the states come from the worker processes before each step (``get_attr("state")``,
    one round trip) and the filter runs here, in one batch; see ``docs/portability.md`` for when that beats
    filtering inside each worker.

    Examples
    --------
    >>> envs = gym.make_vec("CartSpring-v0", num_envs=8, vectorization_mode="sync")
    >>> safe = ECBFSafetyVectorWrapper(envs, poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
    >>> obs, info = safe.reset(seed=0)
    >>> obs, rewards, terminations, truncations, info = safe.step(safe.action_space.sample())
    """

    def __init__(self, env: gym.vector.VectorEnv, options: FilterOptions | None = None, *,
                 plant: ControlAffinePlant | None = None, **shorthand):
        gym.utils.RecordConstructorArgs.__init__(self, options=options, plant=plant, **shorthand)
        built = FilterOptions.build(options, **shorthand)
        gym.vector.VectorWrapper.__init__(self, env)
        self._sub_envs = gymnasium_sub_envs(env.unwrapped, "ECBFSafetyVectorWrapper")
        self.on_corollary2_failure = built.on_corollary2_failure
        self.action_map = self._sub_envs.action_map("ECBFSafetyVectorWrapper")
        self._bases, self.batch_filter = _filter_over(self._sub_envs.snapshots(), env.single_action_space,
                                                      "ECBFSafetyVectorWrapper", built, plant, self.action_map)
        # What is recorded must pickle, and lambdas do not: the barriers as their sympy expressions.
        if "barrier" in shorthand:
            self._saved_kwargs["barrier"] = recorded_barriers(shorthand["barrier"], self.certificates)
        self._saved_kwargs["options"] = recorded_options(options, self.certificates)
        self._reset_next_step = np.zeros(self.num_envs, dtype=bool)

    @property
    def certificates(self) -> list:
        """The ECBFs, one per barrier (shared by all sub-environments)."""
        return self.batch_filter.certificates

    def states(self) -> np.ndarray:
        """The true states of the sub-environments, shape (num_envs, n) [state units] (from the workers, for an
        ``AsyncVectorEnv``)."""
        return self._sub_envs.states()

    def filter(self, actions) -> tuple[np.ndarray, BatchFilterReport]:
        """The safe actions for the sub-environments' current states, and the diagnostics."""
        return _filter_in_action_units(self.batch_filter, self.action_map, self.states(), actions)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._reset_next_step[:] = False
        states = self.states()
        self.batch_filter.check_initial_states(states, self.on_corollary2_failure)
        certified = self.batch_filter.start(states)
        barriers = np.stack([certificate.rows(states).eta[:, 0] for certificate in self.certificates], axis=1)
        record = BatchFilterReport.at_reset(self.batch_filter.plant.n_inputs, barriers,
                                            None if self.batch_filter.backup_certificate is None else certified)
        info = dict(info)
        info["safety_filter"] = record.vector_info()
        info["_safety_filter"] = np.ones(self.num_envs, dtype=bool)
        return obs, info

    def step(self, actions):
        u_safe, report = self.filter(actions)
        obs, rewards, terminations, truncations, info = self.env.step(
            u_safe.astype(self.single_action_space.dtype)
        )
        mode = self.env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        just_reset = np.zeros(self.num_envs, dtype=bool)
        if mode == gym.vector.AutoresetMode.NEXT_STEP:
            just_reset, self._reset_next_step = self._reset_next_step, np.logical_or(terminations, truncations)
        elif mode == gym.vector.AutoresetMode.SAME_STEP:
            just_reset = np.logical_or(terminations, truncations)
        if np.any(just_reset):
            states = self.states()[just_reset]
            self.batch_filter.check_initial_states(states, self.on_corollary2_failure)
            self.batch_filter.start(states, np.flatnonzero(just_reset))
        info = dict(info)
        info["safety_filter"] = report.vector_info()
        info["_safety_filter"] = np.ones(self.num_envs, dtype=bool)
        return obs, rewards, terminations, truncations, info


def __getattr__(name: str):
    # stable-baselines3, and torch behind it, take seconds to import: its wrapper is built on first use only, so
    # that importing wrappers stays fast and does not need the optional extra.
    if name == "ECBFSafetyVecEnv":
        globals()[name] = _sb3_vec_env_class()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _sb3_vec_env_class():
    """``ECBFSafetyVecEnv``, or a placeholder that names the extra to install when stable-baselines3 is missing."""
    try:
        from stable_baselines3.common.vec_env import VecEnvWrapper
    except ImportError:  # stable-baselines3 is the optional "rl" extra

        class ECBFSafetyVecEnv:
            """Placeholder: the stable-baselines3 vector wrapper needs the optional ``rl`` extra."""

            def __init__(self, *args, **kwargs):
                raise ImportError(
                    "ECBFSafetyVecEnv needs stable-baselines3: pip install 'ecbf-safe-control[rl]' "
                    "(or pip install stable-baselines3)"
                )

        return ECBFSafetyVecEnv

    class ECBFSafetyVecEnv(VecEnvWrapper):
        """Filter the actions of every environment of a stable-baselines3 ``DummyVecEnv`` or ``SubprocVecEnv``
        through the ECBF QP.

        Parameters
        ----------
        venv : stable_baselines3.common.vec_env.VecEnv
            A ``DummyVecEnv`` or ``SubprocVecEnv`` (possibly wrapped, for example by ``VecMonitor``) over
            environments whose ``unwrapped`` has ``state`` and, unless ``plant`` is given, ``plant``, all with the
            same plant.
        options, plant, **shorthand
            As for :class:`wrappers.ECBFSafetyVectorWrapper`.

        Notes
        -----
        Each environment's info dict gets ``"safety_filter"``, the single wrapper's dict. The actions are filtered
        in ``step_async`` (the filter must see them before the environments do) and the diagnostics added in
        ``step_wait``. Corollary 2 is checked after ``reset`` and at each automatic reset. On a ``SubprocVecEnv``
        the states come from the worker processes before each step (``get_attr``) and the filter runs here.

        Examples
        --------
        >>> from stable_baselines3.common.env_util import make_vec_env
        >>> poles = [-1.2, -1.32, -1.44, -1.56, -1.68, -1.8]
        >>> venv = ECBFSafetyVecEnv(make_vec_env("CartSpring-v0", n_envs=4), poles=poles)
        """

        def __init__(self, venv, options: FilterOptions | None = None, *, plant: ControlAffinePlant | None = None,
                     **shorthand):
            built = FilterOptions.build(options, **shorthand)
            super().__init__(venv)
            self._sub_envs = sb3_sub_envs(venv.unwrapped, "ECBFSafetyVecEnv")
            self.on_corollary2_failure = built.on_corollary2_failure
            self.action_map = self._sub_envs.action_map("ECBFSafetyVecEnv")
            self._bases, self.batch_filter = _filter_over(self._sub_envs.snapshots(), venv.action_space,
                                                          "ECBFSafetyVecEnv", built, plant, self.action_map)
            self._report: BatchFilterReport | None = None

        # VecEnvWrapper keeps a dict of its class's members (mapping proxies among them), which does not pickle:
        # it is rebuilt on loading, as stable-baselines3's VecNormalize does.
        def __getstate__(self) -> dict:
            state = self.__dict__.copy()
            del state["class_attributes"]
            return state

        def __setstate__(self, state: dict) -> None:
            self.__dict__.update(state)
            self.class_attributes = dict(inspect.getmembers(self.__class__))

        def states(self) -> np.ndarray:
            """The true states of the environments, shape (num_envs, n) [state units] (from the workers, for a
            ``SubprocVecEnv``)."""
            return self._sub_envs.states()

        def reset(self):
            obs = self.venv.reset()
            states = self.states()
            self.batch_filter.check_initial_states(states, self.on_corollary2_failure)
            self.batch_filter.start(states)
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            u_safe, self._report = _filter_in_action_units(self.batch_filter, self.action_map, self.states(), actions)
            self.venv.step_async(u_safe.astype(self.action_space.dtype))

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            for index, info in enumerate(infos):
                info["safety_filter"] = self._report.for_env(index)
            if np.any(dones):  # DummyVecEnv and SubprocVecEnv have reset these already
                done = np.asarray(dones, dtype=bool)
                states = self.states()[done]
                self.batch_filter.check_initial_states(states, self.on_corollary2_failure)
                self.batch_filter.start(states, np.flatnonzero(done))
            return obs, rewards, dones, infos

    ECBFSafetyVecEnv.__qualname__ = "ECBFSafetyVecEnv"  # built in a function, named as if at module level
    return ECBFSafetyVecEnv
