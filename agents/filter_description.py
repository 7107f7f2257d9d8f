"""A filter's options as data for a report: :func:`describe_filter` (train.py's JSON report, the comparison)."""

from __future__ import annotations

import dataclasses

import numpy as np
import sympy

from wrappers.filter_options import BarrierOptions, CertificateOptions, FilterOptions
from wrappers.symbolic_barrier import SymbolicBarrier

__all__ = ["ENVIRONMENTS_OWN", "describe_filter"]

ENVIRONMENTS_OWN = "environment's own"  # describe_filter's name for a barrier of None: the plant's own


def describe_filter(options: FilterOptions, plant=None) -> dict:
    """A :class:`wrappers.FilterOptions` as JSON-able data for a report, field for field (every field, so that a
    report cannot leave out an option the filter had): each :class:`wrappers.BarrierOptions` and the
    :class:`wrappers.CertificateOptions` (None: the paper's bare ECBF) as a dict of its fields, a barrier as the
    text of its sympy expression B(x) (:data:`ENVIRONMENTS_OWN` for None), sequences as lists, numbers and strings
    as they are (``backup: "auto"`` is the environment's own) and other objects (a backup or sampled model given
    as one) by their type's name.

    Parameters
    ----------
    options : wrappers.FilterOptions
    plant : safe_envs.plant.ControlAffinePlant, optional
        The model a barrier given as a callable is a function of (its ``state_vector`` is what the filters call it
        with); not needed for the environment's own barriers or :class:`wrappers.symbolic_barrier.SymbolicBarrier`.

    Raises
    ------
    ValueError
        If a barrier is a callable other than a SymbolicBarrier and no ``plant`` is given.
    """
    if not isinstance(options, FilterOptions):
        raise TypeError(f"options must be a wrappers.FilterOptions; got {type(options).__name__}")

    def barrier_text(barrier) -> str:
        if barrier is None:
            return ENVIRONMENTS_OWN
        if isinstance(barrier, SymbolicBarrier):
            return str(barrier.expression)
        if plant is None:
            raise ValueError("a barrier given as a callable is written out as its expression in the plant's state: "
                             "describe_filter needs plant=")
        return str(sympy.sympify(barrier(plant.state_vector)))

    def data(value, name: str = ""):
        if isinstance(value, (FilterOptions, BarrierOptions, CertificateOptions)):
            return {field.name: data(getattr(value, field.name), field.name) for field in dataclasses.fields(value)}
        if name == "barrier":
            return barrier_text(value)
        if isinstance(value, np.generic):
            return value.item()
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        if isinstance(value, (list, tuple, np.ndarray)):
            return [data(entry) for entry in value]
        return type(value).__name__

    return data(options)
