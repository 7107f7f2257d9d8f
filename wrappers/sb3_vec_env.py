"""The ECBF safety filter for stable-baselines3's vector environments (``DummyVecEnv``, ``SubprocVecEnv``).

stable-baselines3 is the optional ``rl`` extra: this module imports it, and :mod:`wrappers` imports this module on
the first use of ``wrappers.ECBFSafetyVecEnv`` only. The filter is the one of :class:`wrappers.ECBFSafetyVectorWrapper`
(:func:`wrappers.vector_filter.filter_over`); this is its adapter on SB3's ``VecEnvWrapper``.
"""

from __future__ import annotations

import inspect

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from safe_envs.plant import ControlAffinePlant
from wrappers.filter_options import FilterOptions
from wrappers.filter_record import BatchFilterReport
from wrappers.sub_envs import filter_over, sb3_sub_envs, started_after

__all__ = ["ECBFSafetyVecEnv"]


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
        self.batch_filter = filter_over(self._sub_envs, venv.action_space, "ECBFSafetyVecEnv", built, plant)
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
        self.batch_filter.reset(self.states())
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        u_safe, self._report = self.batch_filter.filter(self.states(), actions, observed=True)
        self.venv.step_async(u_safe.astype(self.action_space.dtype))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for index, info in enumerate(infos):
            info["safety_filter"] = self._report.for_env(index)
        if np.any(dones):  # DummyVecEnv and SubprocVecEnv have reset these already
            started_after(self.batch_filter, self.states(), dones)
        return obs, rewards, dones, infos

