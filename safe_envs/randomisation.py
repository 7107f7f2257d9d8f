"""Domain randomisation: each episode's true physical parameters drawn within a box about the nominal ones."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

__all__ = ["RandomParameters"]


class RandomParameters(gym.Wrapper):
    """At each reset, draw the true parameters uniformly within ``nominal * (1 +- spread)``, every parameter of
    ``env.unwrapped.plant.parameters`` independently, and give them to the environment (``reset(options={"parameters":
    ...})``, :class:`safe_envs.PlantEnv`). A reset whose options name parameters keeps them.

    Parameters
    ----------
    env : gymnasium.Env
        A :class:`safe_envs.PlantEnv` (or a wrapper of one) whose plant declares its parameters.
    spread : float
        The relative half-width of the box, in [0, 1).
    seed : int, optional
        Seeds the draws (default 0); ``reset(seed=s)`` seeds them again with s.

    Attributes
    ----------
    nominal : dict
        The parameters the box is centred on (the environment's when wrapped).
    parameters : dict or None
        The current episode's true parameters (None before the first reset).
    """

    def __init__(self, env: gym.Env, spread: float, seed: int | None = 0):
        super().__init__(env)
        if isinstance(spread, bool) or not isinstance(spread, (int, float, np.integer, np.floating)) or not (
                math.isfinite(spread) and 0 <= spread < 1):
            raise ValueError(f"spread must be a fraction in [0, 1) (0.2 for +-20 %); got {spread!r}")
        plant = getattr(env.unwrapped, "plant", None)
        if plant is None or not plant.parameters:
            raise ValueError(f"RandomParameters needs an environment whose plant declares its physical parameters; "
                             f"{type(env.unwrapped).__name__} has none")
        self.nominal = dict(plant.parameters)
        self.spread = float(spread)
        self._rng = np.random.default_rng(seed)
        self.parameters = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        if "parameters" not in options:
            factors = 1 + self.spread * self._rng.uniform(-1, 1, len(self.nominal))
            options["parameters"] = {name: value * f for (name, value), f in zip(self.nominal.items(), factors)}
        self.parameters = dict(options["parameters"])
        return self.env.reset(seed=seed, options=options)
