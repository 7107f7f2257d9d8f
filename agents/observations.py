"""What a learning agent observes: angles as their sine and cosine, and the tracking output.

A policy network fed a raw angle sees theta and theta + 2 pi as different states, and an angle that is not wrapped
(ElasticTwoLink-v0's theta grows with every turn of the links) leaves the range the network was trained on. The
pair (sin theta, cos theta) is continuous, bounded and the same for every turn (as Gymnasium's Acrobot and
Pendulum observe their angles). Only the agent's observation changes: the ECBF filter reads the true state from
``env.unwrapped.state``.

The sine and cosine forget the turn an angle is on. Where the task depends on it (ElasticTwoLink-v0 starts at
theta1 = -pi and must reach pi, the same point of the circle one turn on, and its reward penalises the unwrapped
error), :class:`OutputFeatures` appends the plant's tracking output y = h(x) (paper eq. 2, here theta - theta_d),
so that the observation still tells the start from the goal.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["AngleFeatures", "OutputFeatures", "angle_features"]


def angle_features(obs, angle_indices) -> np.ndarray:
    """``obs`` with each entry in ``angle_indices`` replaced by its sine and cosine.

    Parameters
    ----------
    obs : array_like, shape (n,)
        A state; the entries at ``angle_indices`` in radians.
    angle_indices : sequence of int
        Distinct indices into ``obs``.

    Returns
    -------
    numpy.ndarray, shape (n + len(angle_indices),)
        ``[sin(obs[i]) for i in angle_indices, cos(obs[i]) for i in angle_indices, the other entries in order]``.

    Examples
    --------
    >>> angle_features([np.pi / 2, 0.0, 3.0], [0, 1])
    array([1., 0., 0., 1., 3.])
    """
    obs = np.asarray(obs, dtype=float)
    angles = list(angle_indices)
    others = np.delete(obs, angles)
    return np.concatenate([np.sin(obs[angles]), np.cos(obs[angles]), others])


class AngleFeatures(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Observe the angles at ``angle_indices`` as sine and cosine (:func:`angle_features`).

    Parameters
    ----------
    env : gymnasium.Env
        An environment with a one-dimensional ``Box`` observation.
    angle_indices : sequence of int
        The observation's angle entries [rad]; on ElasticTwoLink-v0 ``(0, 1, 2, 3)``, theta1, theta2, theta_m1 and
        theta_m2, of the state [theta1, theta2, theta_m1, theta_m2, dtheta1, dtheta2, dtheta_m1, dtheta_m2].

    The observation space is ``[-1, 1]`` for the sines and cosines and the original bounds for the other entries.
    """

    def __init__(self, env: gym.Env, angle_indices):
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"AngleFeatures needs a one-dimensional Box observation space; got {space!r}")
        angles = [int(i) for i in angle_indices]
        n = space.shape[0]
        if not angles or len(set(angles)) != len(angles) or not all(0 <= i < n for i in angles):
            raise ValueError(f"angle_indices must be distinct indices in [0, {n}); got {list(angle_indices)!r}")
        gym.utils.RecordConstructorArgs.__init__(self, angle_indices=angles)
        gym.ObservationWrapper.__init__(self, env)
        self.angle_indices = angles
        bound = np.ones(2 * len(angles))
        self.observation_space = gym.spaces.Box(
            np.concatenate([-bound, np.delete(space.low, angles)]).astype(space.dtype),
            np.concatenate([bound, np.delete(space.high, angles)]).astype(space.dtype),
            dtype=space.dtype,
        )

    def observation(self, observation):
        return angle_features(observation, self.angle_indices).astype(self.observation_space.dtype)


class OutputFeatures(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Append the plant's tracking output y = h(x) (paper eq. 2) to the observation.

    Parameters
    ----------
    env : gymnasium.Env
        An environment with a one-dimensional ``Box`` observation whose unwrapped environment reveals its plant
        (``env.unwrapped.plant``, a :class:`safe_envs.plant.ControlAffinePlant` with an ``output``) and whose
        observation is the plant's state.

    The output is computed from the observation (so it is the same in training, under any wrapper, and in an
    evaluation that feeds the state); its entries are unbounded in the observation space. Wrap it inside
    :class:`AngleFeatures`, whose indices then still refer to the state.
    """

    def __init__(self, env: gym.Env):
        space = env.observation_space
        plant = getattr(env.unwrapped, "plant", None)
        if plant is None or plant.output is None:
            raise ValueError("OutputFeatures needs env.unwrapped.plant with a tracking output; "
                             f"{env.unwrapped!r} has none")
        if not isinstance(space, gym.spaces.Box) or space.shape != (plant.n_states,):
            raise ValueError(f"OutputFeatures needs the plant's state as observation, a Box of shape "
                             f"({plant.n_states},); got {space!r}")
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.plant = plant
        p = plant.output.shape[0]
        self.observation_space = gym.spaces.Box(
            np.concatenate([space.low, np.full(p, -np.inf)]).astype(space.dtype),
            np.concatenate([space.high, np.full(p, np.inf)]).astype(space.dtype),
            dtype=space.dtype,
        )

    def observation(self, observation):
        return np.concatenate([observation, self.plant.evaluate_output(observation)]).astype(
            self.observation_space.dtype)
