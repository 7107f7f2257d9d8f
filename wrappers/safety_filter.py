"""ECBFSafetyWrapper: project any policy's action through the exponential-CBF quadratic program.

At each step the wrapper reads the environment's true state, builds one ECBF row per barrier (eq. 36-38) and
applies the input closest to the nominal one that satisfies every row and the action bounds:

    u_safe = argmin_u ||u - u_nominal||^2   s.t.   L_f^{r_b} B + L_g L_f^{r_b-1} B u >= -K_b eta_b,  u in the box.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from safe_envs.plant import ControlAffinePlant
from safe_envs.validation import validated_flag
from wrappers.action_map import action_map_of
from wrappers.certificate import BackupWarning
from wrappers.filter_options import FilterOptions
from wrappers.filter_parts import (
    StateReader,
    barriers_of,
    build_certificate,
    filter_plant,
    output_chains,
    recorded_options,
)
from wrappers.filter_record import numeric_record, reset_record
from wrappers.pole_choice import FeasibilityReport, feasibility_report
from wrappers.qp import SafetyQP
from wrappers.symbolic_barrier import recorded_barriers

__all__ = ["ECBFSafetyWrapper"]


class ECBFSafetyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action through the exponential CBF quadratic program (in closed form for one barrier in the
    input metric, with piqp otherwise; see :class:`wrappers.SafetyQP`).

    Parameters
    ----------
    env : gymnasium.Env
        Any environment with a Box action space (the bounds enter the QP). One of :mod:`safe_envs` (a
        :class:`safe_envs.PlantEnv`) reveals its model as ``env.unwrapped.plant``; for any other, give the model as
        ``plant=`` and, when ``env.unwrapped`` keeps no ``state`` attribute, a reader of the state as ``state=``
        (``docs/custom_plant.md``). Action wrappers between the filter and ``env.unwrapped`` are read off when the
        filter is built (:func:`wrappers.action_map.action_map_of`): ``RescaleAction`` is composed into the
        filter's bounds and units, ``ClipAction`` is the box below it, and any other wrapper that changes actions
        raises :class:`wrappers.ActionMapError` (put it above the filter; ``docs/frameworks.md``).
    options : wrappers.FilterOptions, optional
        The barriers (each with its poles and margin), the QP's metric, the certificate behind the QP and what to
        do when a start fails Corollary 2 (:class:`wrappers.FilterOptions`). Default: the environment's barrier with
        poles chosen at the start, the input metric, the environment's own backup.
    **shorthand
        The flat keywords for the same options (:data:`wrappers.filter_options.SHORTHAND`), applied over
        ``options``: ``poles``, ``barrier``, ``margin`` (of the barriers), ``metric``, ``on_corollary2_failure``,
        ``initial_box``, ``backup`` (None: the paper's bare ECBF), ``backup_horizon``, ``certificate_margin``,
        ``backup_blend_steps``, ``certificate_between_samples`` and ``sampled_model`` (of the certificate).
    plant : ControlAffinePlant, optional
        The model the ECBF rows are built from; default ``env.unwrapped.plant``, the environment's own. Give a
        model with other parameters to study model error: the environment still evolves with its true parameters.
        It must have the environment's state and input dimensions (one input per action entry). For an
        environment that reveals no plant (Gymnasium's ``Pendulum-v1``, say) it is required.
    state : callable, optional
        ``state(env.unwrapped)`` -> the true state the model's symbols stand for, shape (n,) [state units],
        read every control period. Default ``env.unwrapped.state``. A wrong shape or a non-finite entry raises a
        ValueError; so does a non-finite ``env.unwrapped.state`` of an environment that reveals no plant.
    flat_info : bool, keyword-only
        Put the record in ``info`` flat, as numpy values with a dtype (``safety_filter_<field>``, the status as an
        integer code: :func:`wrappers.numeric_record`), in place of the nested ``info["safety_filter"]``; for tensor
        clients such as torchrl. Default False.

    Notes
    -----
    The filter works in the plant's input units. ``info["safety_filter"]`` holds ``u_nominal``, ``u_safe`` (the
    action applied; both in the units of the actions this filter is handed), ``plant_input`` (``u_safe`` as the
    plant receives it, through the action wrappers below the filter), ``intervened`` (the applied action differs
    from the nominal), ``feasible`` (every ECBF row held), ``status``, ``nominal_invalid`` (the nominal action was
    not finite and was replaced by zero before filtering), ``barrier_slack`` (violation of each row, 0 when
    feasible), ``barriers`` (B_i at the state filtered), ``backup`` (the backup action replaced the QP's answer),
    ``certified`` (a certified backup trajectory stands behind the applied action), ``backup_invalid`` (the backup
    action was not finite) and ``proposal_share`` (where the applied action lies from the backup action, 0, to the
    QP's answer, 1).
    ``reset`` puts a record there too (:func:`wrappers.filter_record.reset_record`: status ``"reset"``, nothing
    applied, and whether the start is certified), so vector environments' infos carry the key at every step.

    Guarantee: with a backup, if :meth:`certified` holds after ``reset``, every state at a control instant keeps
    every barrier >= ``certificate_margin``, whatever the nominal actions, on the model (``plant``) within the
    action bounds. Model error is not covered.

    Examples
    --------
    >>> env = gym.make("CartSpring-v0")
    >>> safe = ECBFSafetyWrapper(env, poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
    >>> obs, info = safe.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = safe.step(np.array([5.0]))

    Before a run: how often the rows cannot be met within the 5 N bound over a box of states (21 % here), and a
    filter built from a wrong model (carts 20 % lighter) while the environment keeps its own:

    >>> print(safe.feasibility_report([-0.5] * 3 + [-0.3] * 3, [2.5, 2.8, 3.0] + [0.3] * 3))
    >>> from safe_envs import CartSpringParams, cart_spring_plant
    >>> model = cart_spring_plant(CartSpringParams(masses=(0.8, 0.8, 0.8)))
    >>> robust = ECBFSafetyWrapper(env, poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8], plant=model, margin=0.15)

    On an environment that reveals no plant, with the model given (examples/pendulum_angle_limit.py builds it):

    >>> safe = ECBFSafetyWrapper(gym.make("Pendulum-v1"), plant=pendulum_plant(), poles=[-4.0, -4.4], backup=None)
    """

    def __init__(
        self,
        env: gym.Env,
        options: FilterOptions | None = None,
        *,
        plant: ControlAffinePlant | None = None,
        state: Callable | None = None,
        flat_info: bool = False,
        **shorthand,
    ):
        gym.utils.RecordConstructorArgs.__init__(self, options=options, plant=plant, state=state, flat_info=flat_info,
                                                 **shorthand)
        self.options = FilterOptions.build(options, **shorthand)
        self.flat_info = validated_flag(flat_info, "flat_info")
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError(f"env.action_space must be a Box; got {env.action_space}")
        env_plant = getattr(base, "plant", None)
        self.plant = filter_plant(plant, env_plant, env.action_space, owner="ECBFSafetyWrapper")
        # An environment revealing its plant keeps a finite state of the plant's shape: read as it is, on the hot
        # path; anything else is checked at every read.
        reader = StateReader(base, self.plant.n_states, state, checked=env_plant is None)
        self._read_state = reader.reader()
        self.certificates = barriers_of(self.plant, self.options, x0=reader.initial())
        # What is recorded must pickle, and lambdas do not: the barriers as their sympy expressions.
        if "barrier" in shorthand:
            self._saved_kwargs["barrier"] = recorded_barriers(shorthand["barrier"], self.certificates)
        self._saved_kwargs["options"] = recorded_options(options, self.certificates)
        self.options = recorded_options(self.options, self.certificates)
        self.on_corollary2_failure = self.options.on_corollary2_failure
        self.metric = self.options.metric
        self._output_chains = output_chains(self.plant, self.metric)
        # The rows, the box and the certificate are in the plant's input units; the action wrappers between this
        # filter and the plant (RescaleAction, ClipAction) map the actions it is handed there, anything else is
        # refused.
        self.action_map = action_map_of(env, owner="ECBFSafetyWrapper")
        self._plant_units = self.action_map.identity
        low, high = self.action_map.low, self.action_map.high
        self._qp = SafetyQP(self.plant.n_inputs, n_hard=len(self.certificates), u_min=low, u_max=high)
        self._identity = np.eye(self.plant.n_inputs)
        self._action_shape, self._action_dtype = env.action_space.shape, env.action_space.dtype
        self._one_row_in_input_metric = len(self.certificates) == 1 and self.metric == "input"
        self._warned_invalid = False
        self.backup_certificate = build_certificate(base, self.plant, self.certificates, low, high,
                                                    self.options.certificate)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        x0 = np.asarray(self._read_state(), dtype=float)
        for certificate in self.certificates:
            certificate.check_initial_state(x0, on_failure=self.on_corollary2_failure)
        certified = None if self.backup_certificate is None else self.backup_certificate.reset(x0)
        if certified is False:
            warnings.warn(f"the initial state {x0} has no certified backup trajectory: the filter cannot guarantee "
                          "safety from it (the backup brakes, and the proposal is applied once it is certified)",
                          BackupWarning, stacklevel=2)
        x_list = x0.tolist()
        record = reset_record(self.plant.n_inputs, [c.lie.values(x_list)[0] for c in self.certificates], certified)
        self._put_record(info, record)
        return obs, info

    def certified(self, state=None) -> bool:
        """Whether ``state`` (default the environment's current state) has a certified backup trajectory.

        Always False outside a barrier's safe set (or within ``certificate_margin`` of its edge); with
        ``backup=None``, whether the state is inside every barrier's safe set."""
        x = np.asarray(self._read_state() if state is None else state, dtype=float)
        if self.backup_certificate is None:
            return all(float(c.lie.values(x.tolist())[0]) >= 0 for c in self.certificates)
        return self.backup_certificate.certified(x)

    def feasibility_report(self, lows, highs, n_samples: int = 1000, seed: int = 0) -> FeasibilityReport:
        """Before a run: over sampled states of the box [lows, highs] inside the ECBF's safe set, how often this
        filter's rows cannot be met within the action bounds (:func:`wrappers.pole_choice.feasibility_report`)."""
        return feasibility_report(self.certificates, self._qp.u_min, self._qp.u_max, box=(lows, highs),
                                  n_samples=n_samples, seed=seed)

    def filter(self, action) -> tuple[np.ndarray, dict]:
        """The safe action for the environment's current state [units of the action this filter is handed], and
        the diagnostics put in ``info``."""
        state = self._read_state()  # once: a state= function is called once per control period
        u_action, u_plant, report = self._propose(action, state)
        if self.backup_certificate is None:
            return u_action, report
        decision = self.backup_certificate.decide(state, u_plant)
        if decision.proposal_share < 1.0:  # the backup action, or a certified blend of it with the proposal
            u_action = decision.u if self._plant_units else self.action_map.to_action(decision.u)
            report["u_safe"] = u_action.copy()
            report["plant_input"] = decision.u.copy()
            report["intervened"] = True
        report["backup"], report["certified"] = decision.backup, decision.certified
        report["backup_invalid"] = decision.backup_invalid
        report["proposal_share"] = decision.proposal_share
        return u_action, report

    def propose(self, action) -> tuple[np.ndarray, dict]:
        """The ECBF QP's answer for the environment's current state (the paper's filter, before the certificate)."""
        u_action, _, report = self._propose(action, self._read_state())
        return u_action, report

    def _propose(self, action, state) -> tuple[np.ndarray, np.ndarray, dict]:
        """(u_safe [action units], u_safe [plant units], report): the QP's answer, before the certificate."""
        shape = self._action_shape
        if type(action) is np.ndarray and action.dtype == np.float64 and action.shape == shape:
            u_nominal = action  # what a policy in physical units passes every step: nothing to convert or check
        else:
            try:
                u_nominal = np.asarray(action, dtype=float)
            except (TypeError, ValueError) as error:
                raise ValueError(f"action must be a real array of shape {shape}; got {action!r}") from error
            if u_nominal.shape == () and shape == (1,):
                u_nominal = u_nominal.reshape(1)
            if u_nominal.shape != shape:
                raise ValueError(f"action must have shape {shape}; got shape {u_nominal.shape}")
        reference_list = u_nominal.tolist()
        nominal_invalid = not all(map(math.isfinite, reference_list))
        reference = u_nominal if self._plant_units else self.action_map.to_plant(u_nominal)
        if nominal_invalid:
            if not self._warned_invalid:
                warnings.warn(
                    f"the nominal action {u_nominal} is not finite; the filter uses the plant input 0 as the nominal "
                    "instead (reported as info['safety_filter']['nominal_invalid']; this warning is shown once)",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._warned_invalid = True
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
                return self._report(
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
                return self._report(u_nominal, result, nominal_invalid, barriers, reference_list, reference)
        if self._output_chains is None:
            metric = self._identity
        else:
            x = np.array(x_list)
            metric = np.array([chain(x)[2] for chain in self._output_chains])  # A(x), row j: L_g L_f^{r_j-1} y_j
        if len(rows) == 1:  # the common case, without building a matrix (SafetyQP takes (m,) and a float)
            hard_a, hard_b = np.array(rows[0][0]), rows[0][1]
        else:
            hard_a, hard_b = np.array([row[0] for row in rows]), np.array([row[1] for row in rows])
        result = self._qp.solve(metric, metric @ reference, hard_a=hard_a, hard_b=hard_b, cost_minimiser=reference)
        return self._report(u_nominal, result, nominal_invalid, barriers, reference_list, reference)

    def _report(self, u_nominal, result, nominal_invalid, barriers, reference_list, reference):
        """``(u_safe [action units], u_safe [plant units], info["safety_filter"])`` from the QP's result;
        ``reference`` is the QP's nominal [plant units] and ``reference_list`` its ``tolist()``."""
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

    def step(self, action):
        u_safe, report = self.filter(action)
        # The report holds its own copy of u_safe: the plant may take this one as it is.
        obs, reward, terminated, truncated, info = self.env.step(
            u_safe if u_safe.dtype == self._action_dtype else u_safe.astype(self._action_dtype))
        self._put_record(info, report)
        return obs, reward, terminated, truncated, info

    def _put_record(self, info: dict, record: dict) -> None:
        # In place, as Gymnasium's own wrappers add theirs.
        if self.flat_info:
            info.update(numeric_record(record))
        else:
            info["safety_filter"] = record
