"""ECBFSafetyWrapper: project any policy's action through the exponential-CBF quadratic program.

At each step the wrapper reads the environment's true state, builds one ECBF row per barrier (eq. 36-38) and
applies the input closest to the nominal one that satisfies every row and the action bounds:

    u_safe = argmin_u ||u - u_nominal||^2   s.t.   L_f^{r_b} B + L_g L_f^{r_b-1} B u >= -K_b eta_b,  u in the box.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from safe_envs.plant import ControlAffinePlant
from safe_envs.validation import validated_flag
from wrappers.action_map import action_map_of
from wrappers.filter_core import SafetyFilter
from wrappers.filter_options import FilterOptions
from wrappers.filter_parts import StateReader, filter_plant, recorded_options
from wrappers.filter_record import numeric_record
from wrappers.pole_choice import FeasibilityReport, feasibility_report
from wrappers.symbolic_barrier import recorded_barriers

__all__ = ["ECBFSafetyWrapper"]


class ECBFSafetyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action through the exponential CBF quadratic program (in closed form for one barrier in the
    input metric, with piqp otherwise; see :class:`wrappers.SafetyQP`): Gymnasium's adapter on
    :class:`wrappers.filter_core.SafetyFilter` (``self.core``).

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
    action was not finite), ``proposal_share`` (where the applied action lies from the backup action, 0, to the
    QP's answer, 1) and ``model_mismatch`` (the state was not the model's prediction from the step before: the
    backup was applied, uncertified; see :class:`wrappers.BackupCertificate`).
    ``reset`` puts a record there too (:func:`wrappers.filter_record.reset_record`: status ``"reset"``, nothing
    applied, and whether the start is certified), so vector environments' infos carry the key at every step.

    Guarantee: with a backup, if :meth:`certified` holds after ``reset``, every state at a control instant keeps
    every barrier >= ``certificate_margin``, whatever the nominal actions, on the model (``plant``) within the
    action bounds. Model error is not covered, but it is detected: a state the model did not predict is reported
    (``model_mismatch``, a :class:`wrappers.ModelMismatchWarning` once) and met with the backup.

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
        built = FilterOptions.build(options, **shorthand)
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
        # The rows, the box and the certificate are in the plant's input units; the action wrappers between this
        # filter and the plant (RescaleAction, ClipAction) map the actions it is handed there, anything else is
        # refused.
        self.core = core = SafetyFilter(self.plant, env.action_space, built, x0=reader.initial(), env=env,
                                        action_map=action_map_of(env, owner="ECBFSafetyWrapper"))
        # The core's parts, under the names users read them by: the options as built (barriers recorded as their
        # sympy expressions), the ECBFs (one per barrier), the certificate (None for the bare ECBF), the map from
        # the actions this filter is handed to the plant's inputs.
        self.options, self.certificates, self.backup_certificate = core.options, core.certificates, \
            core.backup_certificate
        self.action_map, self.metric, self.on_corollary2_failure = core.action_map, core.metric, \
            core.options.on_corollary2_failure
        # What is recorded must pickle, and lambdas do not: the barriers as their sympy expressions.
        if "barrier" in shorthand:
            self._saved_kwargs["barrier"] = recorded_barriers(shorthand["barrier"], self.certificates)
        self._saved_kwargs["options"] = recorded_options(options, self.certificates)
        self._action_dtype = env.action_space.dtype

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._put_record(info, self.core.reset(np.asarray(self._read_state(), dtype=float)))
        return obs, info

    def certified(self, state=None) -> bool:
        """Whether ``state`` (default the environment's current state) has a certified backup trajectory.

        Always False outside a barrier's safe set (or within ``certificate_margin`` of its edge); with
        ``backup=None``, whether the state is inside every barrier's safe set."""
        return self.core.certified(self._read_state() if state is None else state)

    def feasibility_report(self, lows, highs, n_samples: int = 1000, seed: int = 0) -> FeasibilityReport:
        """Before a run: over sampled states of the box [lows, highs] inside the ECBF's safe set, how often this
        filter's rows cannot be met within the action bounds (:func:`wrappers.pole_choice.feasibility_report`)."""
        return feasibility_report(self.certificates, self.core.u_min, self.core.u_max, box=(lows, highs),
                                  n_samples=n_samples, seed=seed)

    def filter(self, action) -> tuple[np.ndarray, dict]:
        """The safe action for the environment's current state [units of the action this filter is handed], and
        the diagnostics put in ``info``."""
        return self.core.filter_one(self._read_state(), action)  # the state read once: state= is called once a period

    def propose(self, action) -> tuple[np.ndarray, dict]:
        """The ECBF QP's answer for the environment's current state (the paper's filter, before the certificate)."""
        u_action, _, report = self.core.propose_one(self._read_state(), action)
        return u_action, report

    def step(self, action):
        # observed: the state is what the plant reached under this filter's last action, checked against the model
        u_safe, report = self.core.filter_one(self._read_state(), action, observed=True)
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
