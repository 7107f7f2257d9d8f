"""Your own plant and environment: a double integrator on a rail with a wall, on :class:`safe_envs.PlantEnv`.

The state is x = (p, v) [m, m/s], the input an acceleration u in [-1, 1] m/s^2, and the model p'' = u, stepped
exactly (zero-order hold). The environment's safety constraint is the wall, B(x) = 1 - p >= 0. It reveals its
plant, how it steps it (``sampled_model``) and a backup controller, so ``ECBFSafetyWrapper(env)`` certifies by
default: the discrete LQR to rest of :class:`safe_envs.backup.CartSpringBackup` fits any linear plant whose rest
states have every position equal and every speed zero (A r = 0 for r = (1, 0) here).

``python examples/double_integrator.py`` runs a policy that pushes at the wall with full acceleration: unfiltered,
behind the bare ECBF and behind the certified filter, with a user barrier 0.2 m short of the wall and poles
-3 [1, 1.1], too fast for the bare ECBF to brake within the bound.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import sympy
from gymnasium import spaces

from safe_envs import ControlAffinePlant, PlantEnv, SampledModel
from safe_envs.backup import CartSpringBackup
from safe_envs.plant import zoh_matrices
from safe_envs.validation import clipped_symmetric, validated_vector
from wrappers import ECBFSafetyWrapper

ENV_ID = "DoubleIntegrator-v0"


def double_integrator_plant(wall: float = 1.0) -> ControlAffinePlant:
    """p'' = u with the wall p <= ``wall`` [m] as the safety constraint and p = 0 as the tracking goal."""
    p, v = sympy.symbols("p v", real=True)
    return ControlAffinePlant("DoubleIntegrator", (p, v), sympy.Matrix([v, 0]), sympy.Matrix([0, 1]), wall - p,
                              sympy.Matrix([p]), state_units=("m", "m/s"), input_units=("m/s^2",))


class DoubleIntegratorEnv(PlantEnv):
    """A point mass on a rail, accelerated by the action [m/s^2]; the reward is -dt (p^2 + 0.01 u^2)."""

    metadata = {"render_modes": []}

    def __init__(self, wall: float = 1.0, max_accel: float = 1.0, dt: float = 0.05, horizon: float = 10.0,
                 render_mode=None):
        self.plant, self.dt, self.horizon, self.max_accel = double_integrator_plant(wall), dt, horizon, max_accel
        self._validated_timing(dt, horizon)
        self.terminate_on_violation, self.render_mode, self._render_every = False, render_mode, 1
        self.action_space = spaces.Box(-max_accel, max_accel, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self._a_discrete, self._b_discrete = zoh_matrices(*self.plant.linear_matrices(), dt)
        self.sampled_model = SampledModel("zoh-linear", dt)  # how _advance_from steps: exactly
        self.backup = CartSpringBackup(self.plant, dt, max_accel)  # discrete LQR to rest, within the bounds
        self.state, self.time = np.zeros(2), 0.0

    def _default_state(self) -> np.ndarray:
        return np.array([-1.0, 0.0])

    def _validated_action(self, action) -> np.ndarray:
        return clipped_symmetric(validated_vector(action, 1, "action", allow_scalar=True), self.max_accel)

    def _reward(self, u: np.ndarray) -> float:
        return -self.dt * (self.state[0] ** 2 + 0.01 * float(u @ u))

    def _advance_from(self, state: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._a_discrete @ state + self._b_discrete @ u


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=DoubleIntegratorEnv)


def push_at_the_wall(env, steps: int = 200) -> float:
    """The largest position [m] an episode of full acceleration towards the wall reaches."""
    env.reset(seed=0)
    highest = -np.inf
    for _ in range(steps):
        env.step(np.array([env.unwrapped.max_accel]))
        highest = max(highest, float(env.unwrapped.state[0]))
    return highest


def safe_double_integrator(clearance: float = 0.2, poles=(-3.0, -3.3), **kwargs) -> ECBFSafetyWrapper:
    """The environment behind the filter with a user barrier ``clearance`` [m] short of the wall; certified by the
    environment's backup (``backup="auto"``) unless ``backup=None`` is passed on."""
    limit = 1.0 - clearance
    return ECBFSafetyWrapper(gym.make(ENV_ID), barrier=lambda x: limit - x[0], poles=list(poles), **kwargs)


if __name__ == "__main__":
    print(f"unfiltered:          p reaches {push_at_the_wall(gym.make(ENV_ID)):.4f} m (the wall is at 1 m)")
    print(f"bare ECBF:           p reaches {push_at_the_wall(safe_double_integrator(backup=None)):.4f} m "
          "(the user barrier is at 0.8 m)")
    print(f"certified (default): p reaches {push_at_the_wall(safe_double_integrator()):.4f} m")
