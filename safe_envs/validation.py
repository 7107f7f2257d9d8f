"""Input checks shared by the environments and the wrappers: clear errors that name the argument."""

import numpy as np

__all__ = ["validated_vector"]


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
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite; got {array}")
    return array
