"""Input checks shared by the environments and the wrappers: clear errors that name the argument."""

import numpy as np

__all__ = ["clipped_symmetric", "rk4_stable_step", "validated_flag", "validated_vector", "validated_weight"]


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


def validated_flag(value, name: str) -> bool:
    """``value`` as a bool, or a TypeError naming ``name``: a string such as ``"no"`` would read as True."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool (True or False); got {value!r}")
    return bool(value)


def validated_weight(value, name: str) -> float:
    """``value`` as a finite, non-negative float, or a ValueError naming ``name`` (a NaN weight makes NaN rewards)."""
    try:
        weight = float(value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a finite non-negative number; got {value!r}") from error
    if not (np.isfinite(weight) and weight >= 0):
        raise ValueError(f"{name} must be a finite non-negative number; got {value!r}")
    return weight


def rk4_stable_step(eigenvalues, resolution: int = 4000) -> float:
    """The longest step h [s] at which classical RK4 keeps every mode of ``eigenvalues`` (of a linearisation, in
    1/s, real parts <= 0) from growing: |R(lambda h)| <= 1 with R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24, its
    stability function. Searched on a grid of ``resolution`` steps up to 3 / max |lambda| (the region reaches
    2.83 along the imaginary axis and 2.79 along the negative real one), so the answer is within 3 / (resolution
    max |lambda|) below the true bound; inf when every eigenvalue is 0."""
    eigenvalues = np.asarray(eigenvalues, dtype=complex)
    fastest = float(np.abs(eigenvalues).max(initial=0.0))
    if fastest == 0.0:
        return float("inf")
    steps = np.linspace(0.0, 3.0 / fastest, resolution + 1)[1:]
    z = eigenvalues[None, :] * steps[:, None]
    growth = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24).max(axis=1)
    unstable = np.flatnonzero(growth > 1.0 + 1e-12)
    return float(steps[-1] if len(unstable) == 0 else (steps[unstable[0] - 1] if unstable[0] > 0 else 0.0))
