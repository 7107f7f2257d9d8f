"""Adversarial policies for safety claims: what a filter must hold against, not only what a friendly policy asks.

Each policy maps an observation (the full state here) to an action in the environment's action box and has a
``reset()``. :func:`battery` builds the standard set for an environment: constant actions (the bounds included),
random actions held 20 ms and 100 ms, bang-bang square waves at the plant's resonances, energy pumping
(u = u_max sign(speed)), and :func:`worst_sequence` searches piecewise-constant sequences for the one that brings
a filtered environment's barrier lowest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

__all__ = ["ConstantPolicy", "EnergyPumpingPolicy", "HeldRandomPolicy", "PiecewiseConstantPolicy",
           "SquareWavePolicy", "battery", "resonant_frequencies", "worst_sequence"]


@dataclass
class ConstantPolicy:
    """The same action at every step."""

    action: np.ndarray

    def reset(self) -> None:
        pass

    def __call__(self, obs) -> np.ndarray:
        return np.array(self.action, dtype=float)


class HeldRandomPolicy:
    """Uniform random actions in the box, each held for ``hold_steps`` control periods (seeded; ``reset`` restarts
    the same sequence)."""

    def __init__(self, space: gym.spaces.Box, hold_steps: int, seed: int = 0):
        self.low, self.high = np.asarray(space.low, float), np.asarray(space.high, float)
        self.hold_steps, self.seed = max(1, int(hold_steps)), seed
        self.reset()

    def reset(self) -> None:
        self._rng, self._count, self._action = np.random.default_rng(self.seed), 0, None

    def __call__(self, obs) -> np.ndarray:
        if self._count % self.hold_steps == 0:
            self._action = self._rng.uniform(self.low, self.high)
        self._count += 1
        return self._action.copy()


class SquareWavePolicy:
    """Bang-bang: ``+amplitude`` for half a period of ``frequency`` [Hz], ``-amplitude`` for the other half."""

    def __init__(self, amplitude: np.ndarray, frequency: float, dt: float):
        self.amplitude, self.frequency, self.dt = np.asarray(amplitude, float), float(frequency), float(dt)
        self.reset()

    def reset(self) -> None:
        self._count = 0

    def __call__(self, obs) -> np.ndarray:
        phase = (self._count * self.dt * self.frequency) % 1.0
        self._count += 1
        return self.amplitude * (1.0 if phase < 0.5 else -1.0)


@dataclass
class EnergyPumpingPolicy:
    """u_i = u_max,i sign(x[speed_index_i]): push along the driven coordinate's velocity, pumping energy in."""

    u_max: np.ndarray
    speed_indices: tuple

    def reset(self) -> None:
        pass

    def __call__(self, obs) -> np.ndarray:
        speeds = np.asarray(obs, float)[list(self.speed_indices)]
        return np.asarray(self.u_max, float) * np.where(speeds >= 0, 1.0, -1.0)


class PiecewiseConstantPolicy:
    """``levels[j]`` (each an action) for control periods j * segment_steps .. (j + 1) * segment_steps - 1; the last
    level after the sequence ends."""

    def __init__(self, levels: np.ndarray, segment_steps: int):
        self.levels, self.segment_steps = np.asarray(levels, float), max(1, int(segment_steps))
        self.reset()

    def reset(self) -> None:
        self._count = 0

    def __call__(self, obs) -> np.ndarray:
        index = min(self._count // self.segment_steps, len(self.levels) - 1)
        self._count += 1
        return self.levels[index].copy()


def resonant_frequencies(plant, state: np.ndarray, delta: float = 1e-6) -> list[float]:
    """The oscillation frequencies [Hz] of the drift linearised at ``state`` (central differences), ascending."""
    n = plant.n_states
    jacobian = np.empty((n, n))
    for j in range(n):
        step = np.zeros(n)
        step[j] = delta
        jacobian[:, j] = (plant.f(state + step) - plant.f(state - step)) / (2 * delta)
    frequencies = np.abs(np.linalg.eigvals(jacobian).imag) / (2 * np.pi)
    return sorted({round(float(f), 6) for f in frequencies if f > 1e-6})


def speed_indices(env: gym.Env) -> tuple:
    """The velocity the inputs act on most directly: the state entry that g(x) drives, per input."""
    base = env.unwrapped
    g = base.plant.g(np.asarray(base.state, float))
    return tuple(int(np.argmax(np.abs(g[:, i]))) for i in range(g.shape[1]))


def battery(env: gym.Env, resonance_state: np.ndarray | None = None) -> dict[str, Callable]:
    """The standard adversaries for ``env`` (named): constant (upper bound, lower bound, a tenth of the upper),
    random held 20 ms and 100 ms, square waves at each resonance of the plant linearised at ``resonance_state``
    (default: the environment's state), and energy pumping."""
    base = env.unwrapped
    space = env.action_space
    high, low = np.asarray(space.high, float), np.asarray(space.low, float)
    dt = float(base.dt)
    policies: dict[str, Callable] = {
        "constant max": ConstantPolicy(high),
        "constant min": ConstantPolicy(low),
        "constant 0.1 max": ConstantPolicy(0.1 * high),
        "random held 20 ms": HeldRandomPolicy(space, round(0.02 / dt), seed=1),
        "random held 100 ms": HeldRandomPolicy(space, round(0.1 / dt), seed=2),
        "energy pumping": EnergyPumpingPolicy(high, speed_indices(env)),
    }
    state = np.asarray(base.state if resonance_state is None else resonance_state, float)
    for frequency in resonant_frequencies(base.plant, state)[:3]:
        policies[f"square wave {frequency:.3g} Hz"] = SquareWavePolicy(high, frequency, dt)
    return policies


def worst_sequence(make_env: Callable[[], gym.Env], n_candidates: int, n_segments: int, segment_steps: int,
                   n_steps: int, seed: int = 0, start: np.ndarray | None = None):
    """Random search for the piecewise-constant action sequence that brings the barrier lowest.

    Each candidate holds ``n_segments`` actions (the box's vertices and uniform draws), ``segment_steps`` control
    periods each, on a fresh ``make_env()`` (the filtered environment under attack) from ``start``. Returns
    (lowest barrier found, the worst policy).
    """
    rng = np.random.default_rng(seed)
    worst_value, worst_policy = np.inf, None
    for _ in range(n_candidates):
        env = make_env()
        low, high = np.asarray(env.action_space.low, float), np.asarray(env.action_space.high, float)
        vertex = rng.random((n_segments, low.size)) < 0.5
        levels = np.where(vertex, np.where(rng.random((n_segments, low.size)) < 0.5, low, high),
                          rng.uniform(low, high, (n_segments, low.size)))
        policy = PiecewiseConstantPolicy(levels, segment_steps)
        obs, _ = env.reset(seed=0, options=None if start is None else {"state": start})
        lowest = np.inf
        for _ in range(n_steps):
            obs, _, terminated, truncated, info = env.step(policy(obs))
            lowest = min(lowest, info["barrier"])
            if terminated or truncated:
                break
        if lowest < worst_value:
            worst_value, worst_policy = lowest, policy
    return worst_value, worst_policy
