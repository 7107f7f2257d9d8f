"""Input checks shared by the environments and the wrappers: clear errors that name the argument."""

import numpy as np

__all__ = ["clipped_symmetric", "validated_vector"]


def validated_vector(value, size: int, name: str, allow_scalar: bool = False) -> np.ndarray:
    """A finite float vector of the given size, or a ValueError naming ``name`` and the expected shape."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a real array of shape ({size},); got {value!r}") from error
    if allow_scalar and array.shape == () and size == 1:
        array = array.reshape(1)
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},); got shape {array.shape}")
    # The method, not np.all(): np.all's Python-level wrapper costs about 2 us, a fifth of a CartSpring step.
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite; got {array}")
    return array


def clipped_symmetric(array: np.ndarray, bound: float) -> np.ndarray:
    """``array`` clipped to [-bound, bound] (a new array); the same values as ``np.clip`` for finite input.

    Two ufuncs instead of ``np.clip``, whose Python-level dispatch makes it twice as slow on the small arrays of a
    step (about 2.6 us against 1.3 us).
    """
    return np.minimum(np.maximum(array, -bound), bound)
