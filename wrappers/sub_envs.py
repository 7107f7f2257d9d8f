"""Where a vector environment's sub-environments live, and how the batched filter reads their plants and states.

The batched filter (:mod:`wrappers.vector_filter`) runs in the main process and needs, before each step, the true
state of every sub-environment, and once, their plant. In-process vector environments (Gymnasium's
``SyncVectorEnv``, stable-baselines3's ``DummyVecEnv``) hold the environments themselves; process-based ones
(``AsyncVectorEnv``, ``SubprocVecEnv``) answer ``get_attr`` through a pipe to every worker: the plant comes back
pickled (as its symbolic definition, compiled again here once, :mod:`safe_envs.compiled`), the states as arrays.
:func:`filter_over` builds the vector filters' core (:class:`wrappers.filter_core.SafetyFilter`) from what the
sub-environments reveal, for Gymnasium's and stable-baselines3's vector wrappers alike.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from wrappers.action_map import ActionMap, action_map_of
from wrappers.filter_core import SafetyFilter
from wrappers.filter_options import FilterOptions
from wrappers.filter_parts import RevealedModel, filter_plant

__all__ = ["InProcessSubEnvs", "WorkerSubEnvs", "filter_over", "gymnasium_sub_envs", "sb3_sub_envs", "started_after"]

NO_STATE_HELP = ("the vector filters read each sub-environment's env.unwrapped.state (after reset); for an "
                 "environment that keeps its state elsewhere, wrap each sub-environment in "
                 "ECBFSafetyWrapper(env, plant=..., state=...) instead")


class InProcessSubEnvs:
    """Sub-environments in this process: their plants and states are read directly.

    Parameters
    ----------
    envs : sequence of gymnasium.Env
        The sub-environments (their ``unwrapped`` has ``plant`` and ``state``).
    """

    def __init__(self, envs):
        self.envs = list(envs)
        self.bases = [env.unwrapped for env in envs]

    def action_map(self, owner: str) -> ActionMap:
        """The map from the vector environment's actions to the plants' inputs, read off each sub-environment's
        wrappers (:func:`wrappers.action_map.action_map_of`): one for all, or a ValueError."""
        maps = [action_map_of(env, owner=owner) for env in self.envs]
        for index, other in enumerate(maps[1:], start=1):
            if not all(np.array_equal(getattr(other, name), getattr(maps[0], name))
                       for name in ("scale", "offset", "low", "high")):
                raise ValueError(f"{owner} filters every sub-environment with one action map: sub-environment "
                                 f"{index}'s action wrappers map actions otherwise than sub-environment 0's")
        return maps[0]

    def plants(self) -> list:
        """Each sub-environment's plant (``env.unwrapped.plant``), None where it reveals none."""
        return [getattr(base, "plant", None) for base in self.bases]

    def first_state(self) -> np.ndarray | None:
        """The first sub-environment's state, None before it has one (some environments only after reset)."""
        state = getattr(self.bases[0], "state", None)
        return None if state is None else np.asarray(state, dtype=float)

    def revealed(self) -> RevealedModel:
        """What the first sub-environment reveals to a certificate (its backup and its integrator)."""
        return RevealedModel.of(self.envs[0])

    def states(self) -> np.ndarray:
        """The true states, shape (num_envs, n) [state units]."""
        try:
            return np.array([base.state for base in self.bases], dtype=float)
        except AttributeError as error:
            raise TypeError(f"a sub-environment has no 'state' attribute ({error}): {NO_STATE_HELP}") from error


class WorkerSubEnvs:
    """Sub-environments in worker processes, read through the vector environment's ``get_attr``.

    Parameters
    ----------
    get_attr : callable
        ``get_attr(name)`` -> one value per sub-environment, in order (``AsyncVectorEnv.get_attr``,
        ``SubprocVecEnv.get_attr``): each call is one round trip through every worker's pipe.
    owner : str
        The wrapper's name, for error messages.
    num_envs : int
        How many sub-environments there are.
    has_attr : callable
        ``has_attr(name)`` -> whether the workers' environments have ``name`` (a bool, or one per sub-environment):
        asking ``get_attr`` for a missing attribute closes Gymnasium's ``AsyncVectorEnv`` and ends a
        stable-baselines3 worker.
    """

    def action_map(self, owner: str) -> None:
        """None: the workers' wrappers cannot be seen from here, and the actions are taken as the plants' inputs
        (an action wrapper belongs above the vector filter, see ``docs/frameworks.md``)."""
        return None

    def __init__(self, get_attr: Callable, owner: str, num_envs: int, has_attr: Callable):
        self._get_attr, self._has_attr = get_attr, has_attr
        self._owner = owner
        self.num_envs = int(num_envs)
        self._has_state = False

    def _all_or_none(self, name: str) -> list | None:
        """Every worker's ``name``, or None when a worker's environment has no such attribute."""
        return self._get_attr(name) if bool(np.all(self._has_attr(name))) else None

    def plants(self) -> list:
        """Each worker's plant (pickled back), None for all when a worker's environment reveals none."""
        plants = self._all_or_none("plant")
        return [None] * self.num_envs if plants is None else plants

    def first_state(self) -> np.ndarray | None:
        """The first worker's state, None before the workers have one."""
        states = self._all_or_none("state")
        return None if states is None else np.asarray(states[0], dtype=float)

    def revealed(self) -> RevealedModel:
        """What the workers' environments reveal to a certificate (the first worker's stands for all)."""
        backup, sampled_model, dt = (None if values is None else values[0] for values in (
            self._all_or_none("backup"), self._all_or_none("sampled_model"), self._all_or_none("dt")))
        return RevealedModel("the workers' environment", backup, sampled_model, dt)

    def states(self) -> np.ndarray:
        """The true states, shape (num_envs, n) [state units], fetched from the workers."""
        if not self._has_state:  # asked until the workers have one (some environments only after reset)
            if self._all_or_none("state") is None:
                raise TypeError(f"{self._owner}: a worker's environment has no 'state' attribute: {NO_STATE_HELP}")
            self._has_state = True
        return np.array(self._get_attr("state"), dtype=float)  # one round trip per step


def gymnasium_sub_envs(vector_env: gym.vector.VectorEnv, owner: str):
    """The sub-environments of a Gymnasium ``SyncVectorEnv`` or ``AsyncVectorEnv`` (unwrapped)."""
    if isinstance(vector_env, gym.vector.SyncVectorEnv):
        return InProcessSubEnvs(vector_env.envs)
    if isinstance(vector_env, gym.vector.AsyncVectorEnv):
        return WorkerSubEnvs(vector_env.get_attr, owner, vector_env.num_envs,
                             lambda name: vector_env.call("has_wrapper_attr", name))
    raise TypeError(f"{owner} supports gymnasium.vector.SyncVectorEnv and AsyncVectorEnv (gym.make_vec(..., "
                    f"vectorization_mode='sync' or 'async')); got {type(vector_env).__name__}")


def sb3_sub_envs(venv, owner: str):
    """The environments of a stable-baselines3 ``DummyVecEnv`` or ``SubprocVecEnv`` (unwrapped)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv  # the optional "rl" extra

    if isinstance(venv, DummyVecEnv):
        return InProcessSubEnvs(venv.envs)
    if isinstance(venv, SubprocVecEnv):
        return WorkerSubEnvs(venv.get_attr, owner, venv.num_envs, venv.has_attr)
    raise TypeError(f"{owner} supports stable_baselines3 DummyVecEnv and SubprocVecEnv; got {type(venv).__name__}")


def filter_over(sub_envs, action_space, owner: str, options: FilterOptions, plant=None) -> SafetyFilter:
    """The filter of a vector environment's sub-environments (:mod:`wrappers.sub_envs`), built with ``options``
    on ``plant`` or, by default, on their plant (checked to be one), with default poles chosen at the first
    sub-environment's state as the single wrapper chooses them at its own, in the units of the actions the vector
    environment is handed (:meth:`wrappers.sub_envs.InProcessSubEnvs.action_map`)."""
    env_plants = sub_envs.plants()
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
    return SafetyFilter(model, action_space, options, x0=sub_envs.first_state(), env=sub_envs.revealed(),
                        action_map=sub_envs.action_map(owner))


def started_after(batch_filter: SafetyFilter, states: np.ndarray, done) -> None:
    """Check and start the environments ``done`` marks, at their ``states`` after the vector environment's
    autoreset."""
    done = np.asarray(done, dtype=bool)
    batch_filter.reset(states[done], np.flatnonzero(done))
