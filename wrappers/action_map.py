"""The map between the actions a filter is handed and the plant's input, read off the wrappers between them.

A filter put on a wrapped environment sees the outermost action space, while its ECBF rows and its certificate are
written in the plant's input u (newtons, newton metres). Gymnasium's action wrappers change what an action means on
its way down: ``RescaleAction`` maps it affinely, ``ClipAction`` clips it to the box below. :func:`action_map_of`
walks the wrappers from the filter's environment down to ``env.unwrapped`` and composes them into one
:class:`ActionMap`, u = scale * a + offset entry by entry, with the plant's box the intersection of every level's
box in plant units. Any other wrapper that changes the action (another ``ActionWrapper``, or any wrapper whose
action space differs from the one below it) cannot be inverted, and is refused: the fix is to put the filter directly
on the environment and the wrapper above the filter, where it is harmless.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

__all__ = ["ActionMap", "ActionMapError", "action_map_of"]

PUT_IT_ABOVE = ("put the filter directly on the environment and the action wrapper above the filter "
                "(ECBFSafetyWrapper(env) first, then the wrapper around it)")


class ActionMapError(ValueError):
    """A wrapper between the filter and the plant changes the action in a way the filter cannot account for."""


@dataclass(frozen=True)
class ActionMap:
    """u = scale * a + offset, entry by entry: the plant's input u [plant units] for an action a [action units].

    Attributes
    ----------
    scale, offset : ndarray, shape (m,)
        The composed affine map (scale > 0: Gymnasium's rescaling keeps the order of the bounds).
    low, high : ndarray, shape (m,)
        The plant's input box [plant units]: the unwrapped environment's action bounds intersected with every
        wrapper level's, each taken to plant units.
    wrappers : tuple of str
        The action wrappers composed, outermost first (empty: the action is the plant's input).
    identity : bool
        Whether actions are the plant's inputs unchanged (no rescaling; clipping is the box itself); derived once,
        as the vector filters ask it every step.
    """

    scale: np.ndarray
    offset: np.ndarray
    low: np.ndarray
    high: np.ndarray
    wrappers: tuple[str, ...] = ()
    identity: bool = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "identity", bool(np.all(self.scale == 1.0) and np.all(self.offset == 0.0)))

    def to_plant(self, action: np.ndarray) -> np.ndarray:
        """The plant's input for ``action`` (shape (m,) or (N, m)), before clipping to the box."""
        return action if self.identity else self.scale * action + self.offset

    def to_action(self, u: np.ndarray) -> np.ndarray:
        """The action whose image is ``u`` [plant units] (shape (m,) or (N, m)); within a few ulps, as the wrappers
        compute the image in their own floating-point order."""
        return u if self.identity else (u - self.offset) / self.scale


def _level_map(wrapper) -> tuple[np.ndarray, np.ndarray] | None:
    """(scale, offset) of one action wrapper's map from its own action space to the one below it; None for a
    clipping (the identity on the box below)."""
    if isinstance(wrapper, gym.wrappers.ClipAction):
        return None
    outer, inner = wrapper.action_space, wrapper.env.action_space
    outer_low, outer_high = np.asarray(outer.low, dtype=float), np.asarray(outer.high, dtype=float)
    inner_low, inner_high = np.asarray(inner.low, dtype=float), np.asarray(inner.high, dtype=float)
    bounded = np.isfinite(outer_low) & np.isfinite(outer_high)
    scale = np.ones(outer.shape)
    scale[bounded] = (inner_high[bounded] - inner_low[bounded]) / (outer_high[bounded] - outer_low[bounded])
    # Gymnasium's rescale_box: an entry unbounded on one side is shifted so that its finite bound matches.
    offset = np.where(np.isfinite(outer_high), inner_high - scale * outer_high, 0.0)
    offset = np.where(np.isfinite(outer_low), inner_low - scale * outer_low, offset)
    return scale, offset


def _checked(wrapper, scale, offset) -> None:
    """The affine map read off the bounds must be the wrapper's own: checked at the box's corners and at points
    inside it, off its centre (a subclass that changes ``action`` fails here rather than being trusted)."""
    space = wrapper.action_space
    low, high = np.asarray(space.low, dtype=float), np.asarray(space.high, dtype=float)
    finite_low, finite_high = np.where(np.isfinite(low), low, -1.0), np.where(np.isfinite(high), high, 1.0)
    for fraction in (0.0, 1.0, 0.5, 0.2, 0.7):
        point = finite_low + fraction * (finite_high - finite_low)
        expected = scale * point + offset
        got = np.asarray(wrapper.action(point.astype(space.dtype)), dtype=float)
        # Rounding relative to the terms summed (they may cancel), at the precision of the wrapper's space.
        size = 1.0 + np.abs(scale * point) + np.abs(offset)
        tolerance = (1e-5 if space.dtype == np.float32 else 1e-12) * size
        if got.shape != expected.shape or not np.all(np.abs(got - expected) <= tolerance):
            raise ActionMapError(f"{type(wrapper).__name__} between the filter and the plant does not map actions "
                                 f"affinely by its bounds (at {point} it gives {got}, the bounds say {expected}); "
                                 f"{PUT_IT_ABOVE}")


def action_map_of(env: gym.Env, *, owner: str = "the filter") -> ActionMap:
    """The :class:`ActionMap` from ``env``'s actions to ``env.unwrapped``'s, composed from the wrappers between.

    Parameters
    ----------
    env : gymnasium.Env
        The environment the filter wraps, with a Box action space.
    owner : str
        Who asks, for the error messages.

    Raises
    ------
    ActionMapError
        If a wrapper between changes the action other than by ``RescaleAction`` or ``ClipAction`` (another
        ``gymnasium.ActionWrapper``, or a wrapper whose action space differs from the one below it); the message
        says to put the filter on the environment and the wrapper above it.
    """
    m = env.action_space.shape
    scale, offset = np.ones(m), np.zeros(m)
    levels = []  # the environments from the filter's down to env.unwrapped
    names = []
    current = env
    while True:
        levels.append(current)
        if not isinstance(current, gym.Wrapper):
            break
        inner = current.env
        if isinstance(current, (gym.wrappers.RescaleAction, gym.wrappers.ClipAction)):
            names.append(type(current).__name__)
        elif isinstance(current, gym.ActionWrapper):
            raise ActionMapError(f"{owner} cannot invert {type(current).__name__}, an action wrapper between it and "
                                 f"the plant: {PUT_IT_ABOVE}")
        elif current.action_space != inner.action_space:
            raise ActionMapError(f"{type(current).__name__} between {owner} and the plant changes the action space "
                                 f"({inner.action_space} below, {current.action_space} above) and is not an action "
                                 f"wrapper the filter knows: {PUT_IT_ABOVE}")
        current = inner
    # Compose from the plant up: u = scale_below * (level map of a) + offset_below; the admissible set in plant
    # units is every level's box, taken down by the levels below it.
    low = np.asarray(levels[-1].action_space.low, dtype=float).copy()
    high = np.asarray(levels[-1].action_space.high, dtype=float).copy()
    for wrapper in reversed(levels[:-1]):
        if not isinstance(wrapper, (gym.wrappers.RescaleAction, gym.wrappers.ClipAction)):
            continue  # passes actions through unchanged (checked above)
        level = _level_map(wrapper)
        if level is not None:
            _checked(wrapper, *level)
            level_scale, level_offset = level
            scale, offset = scale * level_scale, scale * level_offset + offset
        space = wrapper.action_space
        with np.errstate(invalid="ignore"):  # inf * scale stays inf; scale > 0
            level_low = scale * np.asarray(space.low, dtype=float) + offset
            level_high = scale * np.asarray(space.high, dtype=float) + offset
        low, high = np.maximum(low, level_low), np.minimum(high, level_high)
    return ActionMap(scale=scale, offset=offset, low=low, high=high, wrappers=tuple(names))
