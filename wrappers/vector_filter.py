"""The ECBF safety filter for vector environments: one call filters the actions of every sub-environment.

At N states x_k with nominal actions u_k the filter solves, for each k, the problem of
:class:`wrappers.ECBFSafetyWrapper` (:mod:`wrappers.filter_core`, the core every filter adapts, with the ECBF rows
of all N states evaluated in one call of the compiled Lie derivatives and, for one barrier in the input metric, the
exact closed form for the whole batch at once; the certificate rolls every environment's backup out in one compiled
call and keeps every environment's plan).

Two wrappers put the filter in front of a vector environment: :class:`ECBFSafetyVectorWrapper` for Gymnasium's
``SyncVectorEnv`` and ``AsyncVectorEnv`` (``gym.make_vec(..., vectorization_mode="sync" or "async")``) and
:class:`wrappers.ECBFSafetyVecEnv` for a stable-baselines3 ``DummyVecEnv`` or ``SubprocVecEnv``
(:mod:`wrappers.sb3_vec_env`; stable-baselines3, the optional ``rl`` extra, is imported on its first use). With
worker processes the filter still runs here, on the states the workers send back (:mod:`wrappers.sub_envs`).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safe_envs.plant import ControlAffinePlant
from wrappers.filter_core import SafetyFilter
from wrappers.filter_options import FilterOptions
from wrappers.filter_parts import recorded_options
from wrappers.filter_record import BatchFilterReport
from wrappers.qp import BatchProjection, project_onto_halfspace_box
from wrappers.sub_envs import filter_over, gymnasium_sub_envs, started_after
from wrappers.symbolic_barrier import recorded_barriers

__all__ = [
    "BatchFilterReport",
    "BatchProjection",
    "BatchSafetyFilter",
    "ECBFSafetyVecEnv",
    "ECBFSafetyVectorWrapper",
    "project_onto_halfspace_box",
]

#: The ECBF filter of :class:`wrappers.ECBFSafetyWrapper` for N states at once: the core itself,
#: :class:`wrappers.filter_core.SafetyFilter` (``BatchSafetyFilter(plant, action_space, options, x0=..., env=...)``).
BatchSafetyFilter = SafetyFilter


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
        self.batch_filter = filter_over(self._sub_envs, env.single_action_space, "ECBFSafetyVectorWrapper", built,
                                        plant)
        # The core's parts, under the names users read them by: the ECBFs (shared by all sub-environments) and the
        # map from the vector environment's actions to the plants' inputs.
        self.certificates, self.action_map = self.batch_filter.certificates, self.batch_filter.action_map
        # What is recorded must pickle, and lambdas do not: the barriers as their sympy expressions.
        if "barrier" in shorthand:
            self._saved_kwargs["barrier"] = recorded_barriers(shorthand["barrier"], self.certificates)
        self._saved_kwargs["options"] = recorded_options(options, self.certificates)
        self._reset_next_step = np.zeros(self.num_envs, dtype=bool)

    def states(self) -> np.ndarray:
        """The true states of the sub-environments, shape (num_envs, n) [state units] (from the workers, for an
        ``AsyncVectorEnv``)."""
        return self._sub_envs.states()

    def filter(self, actions) -> tuple[np.ndarray, BatchFilterReport]:
        """The safe actions for the sub-environments' current states, and the diagnostics."""
        return self.batch_filter.filter(self.states(), actions)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._reset_next_step[:] = False
        record = self.batch_filter.reset(self.states())
        info = dict(info)
        info["safety_filter"] = record.vector_info()
        info["_safety_filter"] = np.ones(self.num_envs, dtype=bool)
        return obs, info

    def step(self, actions):
        # observed: the states are what the plants reached under this filter's last actions, checked against the model
        u_safe, report = self.batch_filter.filter(self.states(), actions, observed=True)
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
            started_after(self.batch_filter, self.states(), just_reset)
        info = dict(info)
        info["safety_filter"] = report.vector_info()
        info["_safety_filter"] = np.ones(self.num_envs, dtype=bool)
        return obs, rewards, terminations, truncations, info


def __getattr__(name: str):
    # stable-baselines3, and torch behind it, take seconds to import: its wrapper is imported on first use only, so
    # that importing wrappers stays fast and does not need the optional extra.
    if name == "ECBFSafetyVecEnv":
        try:
            from wrappers.sb3_vec_env import ECBFSafetyVecEnv
        except ImportError as error:  # stable-baselines3 is the optional "rl" extra
            if "stable_baselines3" not in str(error):
                raise
            ECBFSafetyVecEnv = _missing_sb3(error)
        globals()[name] = ECBFSafetyVecEnv
        return ECBFSafetyVecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _missing_sb3(error: ImportError):
    """A stand-in for ``ECBFSafetyVecEnv`` that names the extra to install when stable-baselines3 is missing."""

    class ECBFSafetyVecEnv:
        """Placeholder: the stable-baselines3 vector wrapper needs the optional ``rl`` extra."""

        def __init__(self, *args, **kwargs):
            raise ImportError("ECBFSafetyVecEnv needs stable-baselines3: pip install 'ecbf-safe-control[rl]' "
                              "(or pip install stable-baselines3)") from error

    return ECBFSafetyVecEnv
