"""The safety filter's record, ``info["safety_filter"]``: its fields, the record at reset, and a flat numeric view.

Every step of :class:`wrappers.ECBFSafetyWrapper` puts one record in ``info["safety_filter"]``, a dict of Python
scalars and numpy arrays (the fields are listed in the wrapper's Notes). ``reset`` puts one there too, for the start:
nothing is applied (the action fields are NaN), ``status`` is ``"reset"`` and, with a certificate, ``certified``
says whether the start has a certified backup trajectory. So every info a vector environment merges carries the
key, autoresets included.

Tensor clients (torchrl's ``GymWrapper``, say) read top-level numpy values with a dtype, not a nested dict of
strings and Python scalars: :func:`numeric_record` gives the same record flat, every value a numpy bool, float64 or
array, and the status as an integer code of :data:`STATUS_CODES`. ``ECBFSafetyWrapper(..., flat_info=True)`` puts
that view in ``info`` in place of the nested record.
"""

from __future__ import annotations

import numpy as np

__all__ = ["STATUS_CODES", "STATUS_NAMES", "numeric_record", "reset_record", "status_code"]

#: The QP statuses (:class:`wrappers.QPResult`) and the record at reset, as integer codes. Any ``"fallback: <piqp
#: status>"`` (piqp itself failed; the least-violating bound vertex was applied) is ``"fallback"``.
STATUS_CODES = {"unconstrained": 0, "solved": 1, "relaxed": 2, "non-finite": 3, "fallback": 4, "reset": 5}
#: The names of :data:`STATUS_CODES`, by code.
STATUS_NAMES = tuple(sorted(STATUS_CODES, key=STATUS_CODES.get))

_BOOLEAN_FIELDS = ("intervened", "feasible", "nominal_invalid", "backup", "certified", "backup_invalid")


def status_code(status: str) -> int:
    """The integer code of a QP status (:data:`STATUS_CODES`).

    Raises
    ------
    ValueError
        If ``status`` is none of the filter's statuses.
    """
    name = "fallback" if status.startswith("fallback") else status
    try:
        return STATUS_CODES[name]
    except KeyError:
        raise ValueError(f"status must be one of {sorted(STATUS_CODES)} (or 'fallback: ...'); got {status!r}") \
            from None


def reset_record(n_inputs: int, barriers, certified: bool | None) -> dict:
    """The record at reset: nothing applied (``u_nominal``, ``u_safe``, ``plant_input`` and ``proposal_share`` NaN),
    ``status="reset"``, ``barriers`` B_i at the start and, with a certificate (``certified`` not None), whether the
    start has a certified backup trajectory. Its fields, shapes and types are those of a step's record."""
    barriers = np.array(barriers, dtype=float)
    record = {
        "u_nominal": np.full(n_inputs, np.nan),
        "u_safe": np.full(n_inputs, np.nan),
        "plant_input": np.full(n_inputs, np.nan),
        "intervened": False,
        "feasible": True,
        "status": "reset",
        "nominal_invalid": False,
        "barrier_slack": np.zeros(len(barriers)),
        "barriers": barriers,
    }
    if certified is not None:
        record.update(backup=False, certified=bool(certified), backup_invalid=False, proposal_share=float("nan"))
    return record


def numeric_record(record: dict, prefix: str = "safety_filter_") -> dict:
    """``record`` flat, for tensor clients: ``prefix + field`` -> a numpy value with a dtype.

    Flags become ``numpy.bool_``, ``proposal_share`` a ``numpy.float64``, arrays float64 arrays, and ``status``
    its integer code (:func:`status_code`, a ``numpy.int64``).
    """
    flat = {}
    for field, value in record.items():
        if field == "status":
            flat[prefix + field] = np.int64(status_code(value))
        elif field in _BOOLEAN_FIELDS:
            flat[prefix + field] = np.bool_(value)
        elif np.ndim(value) == 0:
            flat[prefix + field] = np.float64(value)
        else:
            flat[prefix + field] = np.asarray(value, dtype=float)
    return flat
