"""The safety filter's record, ``info["safety_filter"]``: its fields, the record at reset, and a flat numeric view.

Every step of :class:`wrappers.ECBFSafetyWrapper` puts one record in ``info["safety_filter"]``, a dict of Python
scalars and numpy arrays (the fields are listed in the wrapper's Notes). ``reset`` puts one there too, for the start:
nothing is applied (the action fields are NaN), ``status`` is ``"reset"`` and, with a certificate, ``certified``
says whether the start has a certified backup trajectory. So every info a vector environment merges carries the
key, autoresets included.

The filters of N environments give the same record for each as a :class:`BatchFilterReport`, its fields arrays over
the environments.

Tensor clients (torchrl's ``GymWrapper``, say) read top-level numpy values with a dtype, not a nested dict of
strings and Python scalars: :func:`numeric_record` gives the same record flat, every value a numpy bool, float64 or
array, and the status as an integer code of :data:`STATUS_CODES`. ``ECBFSafetyWrapper(..., flat_info=True)`` puts
that view in ``info`` in place of the nested record.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["STATUS_CODES", "STATUS_NAMES", "BatchFilterReport", "numeric_record", "reset_record", "status_code"]

#: The QP statuses (:class:`wrappers.QPResult`) and the record at reset, as integer codes. Any ``"fallback: <piqp
#: status>"`` (piqp itself failed; the least-violating bound vertex was applied) is ``"fallback"``.
STATUS_CODES = {"unconstrained": 0, "solved": 1, "relaxed": 2, "non-finite": 3, "fallback": 4, "reset": 5}
#: The names of :data:`STATUS_CODES`, by code.
STATUS_NAMES = tuple(sorted(STATUS_CODES, key=STATUS_CODES.get))

_BOOLEAN_FIELDS = ("intervened", "feasible", "nominal_invalid", "backup", "certified", "backup_invalid",
                   "model_mismatch")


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
        record.update(backup=False, certified=bool(certified), backup_invalid=False, proposal_share=float("nan"),
                      model_mismatch=False)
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


@dataclass(frozen=True)
class BatchFilterReport:
    """The diagnostics of one batched filter call: per environment, what ``info["safety_filter"]`` of
    :class:`wrappers.ECBFSafetyWrapper` holds, stacked along the first axis.

    Attributes
    ----------
    u_nominal, u_safe : ndarray, shape (N, m)
        The actions asked for and applied [action units].
    plant_input : ndarray, shape (N, m)
        The applied inputs in the plant's units (``u_safe`` itself unless action wrappers between the filter and the
        plants rescale; see :mod:`wrappers.action_map`).
    intervened : ndarray of bool, shape (N,)
        The applied action differs from the nominal one.
    feasible : ndarray of bool, shape (N,)
        Every ECBF row held within the bounds.
    status : ndarray of str, shape (N,)
        The QP status (see :class:`wrappers.QPResult`).
    nominal_invalid : ndarray of bool, shape (N,)
        The nominal action was not finite and 0 was filtered in its place.
    barrier_slack : ndarray, shape (N, n_barriers)
        Violation of each ECBF row (0 when feasible), in the row's units.
    barriers : ndarray, shape (N, n_barriers)
        B_i at the states filtered.
    backup, certified, backup_invalid : ndarray of bool, shape (N,), or None
        With a certificate: the backup action replaced the QP's answer; a certified backup trajectory stands
        behind the applied action; the backup action was not finite. None without one.
    proposal_share : ndarray, shape (N,), or None
        With a certificate: where the applied action lies from the backup action (0) to the QP's answer (1).
    model_mismatch : ndarray of bool, shape (N,), or None
        With a certificate: the state lay outside the model's prediction for it (the backup was applied).
    """

    u_nominal: np.ndarray
    u_safe: np.ndarray
    plant_input: np.ndarray
    intervened: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    nominal_invalid: np.ndarray
    barrier_slack: np.ndarray
    barriers: np.ndarray
    backup: np.ndarray | None = None
    certified: np.ndarray | None = None
    backup_invalid: np.ndarray | None = None
    proposal_share: np.ndarray | None = None
    model_mismatch: np.ndarray | None = None

    @classmethod
    def at_reset(cls, n_inputs: int, barriers: np.ndarray, certified: np.ndarray | None) -> BatchFilterReport:
        """The record at reset: per environment :func:`wrappers.filter_record.reset_record` (nothing applied,
        status ``"reset"``), with ``barriers`` (N, n_barriers) at the starts and, with a certificate, ``certified``."""
        barriers = np.asarray(barriers, dtype=float)
        record = reset_record(n_inputs, barriers[0], None if certified is None else True)
        # The same record for every environment, as arrays over them (the status as strings, as filter() gives it).
        fields = {name: np.repeat(np.asarray(value, dtype=object if name == "status" else None)[None], len(barriers),
                                  axis=0) for name, value in record.items()}
        fields["barriers"] = barriers.copy()
        if certified is not None:
            fields["certified"] = np.asarray(certified, dtype=bool)
        return cls(**fields)

    def for_env(self, index: int) -> dict:
        """Environment ``index``'s entry, the same dict (types included) as the single wrapper's
        ``info["safety_filter"]``."""
        entry = {
            "u_nominal": self.u_nominal[index].copy(),
            "u_safe": self.u_safe[index].copy(),
            "plant_input": self.plant_input[index].copy(),
            "intervened": bool(self.intervened[index]),
            "feasible": bool(self.feasible[index]),
            "status": str(self.status[index]),
            "nominal_invalid": bool(self.nominal_invalid[index]),
            "barrier_slack": self.barrier_slack[index].copy(),
            "barriers": self.barriers[index].copy(),
        }
        if self.backup is not None:  # with a certificate, as the single wrapper reports
            entry.update(backup=bool(self.backup[index]), certified=bool(self.certified[index]),
                         backup_invalid=bool(self.backup_invalid[index]),
                         proposal_share=float(self.proposal_share[index]),
                         model_mismatch=bool(self.model_mismatch[index]))
        return entry

    def vector_info(self) -> dict:
        """Gymnasium's vector form: each field an array over environments with its ``"_<field>"`` mask (all
        True: every environment is filtered at every step), as ``VectorEnv._add_info`` builds it."""
        info = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if value is None:  # no certificate: no backup fields
                continue
            info[field.name] = value.copy()
            info[f"_{field.name}"] = np.ones(len(value), dtype=bool)
        return info
