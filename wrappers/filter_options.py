"""The safety filter's options, defined once.

Every filter (:class:`wrappers.ECBFSafetyWrapper`, the vector filters of :mod:`wrappers.vector_filter`, the
ECBF-CLF-QP of :mod:`agents.clf_qp`) takes one :class:`FilterOptions`: the barriers, each with its own poles and
margin (:class:`BarrierOptions`), the QP's metric, the certificate behind it (:class:`CertificateOptions`; None is
the paper's bare ECBF) and what to do when a start fails Corollary 2. The flat keywords users type most are
shorthand for the same objects (:data:`SHORTHAND` lists them and what each sets), built by :meth:`FilterOptions.build`
in one place rather than spelled again in each filter's signature.

>>> options = FilterOptions.build(poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8], backup_blend_steps=4)
>>> options == FilterOptions(barriers=(BarrierOptions(poles=(-1.2, -1.32, -1.44, -1.56, -1.68, -1.8)),),
...                          certificate=CertificateOptions(blend_steps=4))
True
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from safe_envs.base import SampledModel

__all__ = ["BarrierOptions", "CertificateOptions", "FilterOptions", "SHORTHAND"]


@dataclass(frozen=True)
class BarrierOptions:
    """One barrier of the filter.

    Attributes
    ----------
    barrier : callable or None
        B as a function of the state vector (a sympy column of the plant's state symbols, ``x[0]`` its first
        entry), written with sympy functions where it needs them; None: the environment's own ``plant.barrier``.
    poles : tuple of float, or None
        The ECBF's poles, one per derivative of B up to its relative degree; None: chosen (the slowest
        -s [1, 1.1, ...] satisfying Corollary 2 at the start or over ``FilterOptions.initial_box``, with a
        :class:`wrappers.DefaultPolesWarning`).
    margin : float
        Tighten the barrier to B - margin [barrier units] (default 0, the paper's condition).
    """

    barrier: Callable | None = None
    poles: tuple[float, ...] | None = None
    margin: float = 0.0

    def __post_init__(self):
        if self.barrier is not None and not callable(self.barrier):
            raise TypeError(f"barrier must be a callable of the state vector or None; got "
                            f"{type(self.barrier).__name__}")
        if self.poles is not None:
            # As given (the ECBF checks them: real and strictly negative), only frozen into a tuple.
            object.__setattr__(self, "poles", tuple(np.atleast_1d(np.asarray(self.poles)).tolist()))


def declared_fractions(parameters: Mapping[str, float], model_error, argument: str = "model_error") -> dict:
    """The relative half-width F of the box for each parameter (0 for the others): ``model_error`` is one fraction
    for all of ``parameters`` or a mapping from their names to fractions. Each fraction is finite, >= 0 and < 1.

    Raises
    ------
    ValueError
        Naming ``argument``: an unknown parameter name, a fraction out of [0, 1), or a plant without parameters.
    """
    if not parameters:
        raise ValueError(f"{argument} needs a plant that declares its physical parameters (plant.parameters); this "
                         "one declares none")

    def checked(name, value):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not (
                math.isfinite(value) and 0 <= value < 1):
            raise ValueError(f"{argument}{'' if name is None else f'[{name!r}]'} must be a fraction in [0, 1) "
                             f"(0.05 for 5 %); got {value!r}")
        return float(value)

    if isinstance(model_error, Mapping) or (isinstance(model_error, tuple) and all(
            isinstance(item, tuple) and len(item) == 2 for item in model_error)):
        items = dict(model_error)
        unknown = sorted(set(items) - set(parameters))
        if unknown:
            raise ValueError(f"{argument} names unknown parameters {unknown}; the plant's are {sorted(parameters)}")
        return {name: checked(name, items.get(name, 0.0)) for name in parameters}
    value = checked(None, model_error)
    return {name: value for name in parameters}


def declared_state_error(state_error, n_states: int | None, argument: str = "state_error") -> np.ndarray | None:
    """The bound of the reading error on each state entry [state units]: ``state_error`` is one bound for every
    entry or one per entry (``n_states`` of them; None: the count is not known yet, any length is kept), each
    finite and >= 0. None stays None (the state is read exactly).

    Raises
    ------
    ValueError
        Naming ``argument``: a bound that is negative, not finite or not a number, or a sequence of the wrong length.
    """
    if state_error is None:
        return None
    values = np.asarray(state_error, dtype=object)
    flat = np.atleast_1d(values).ravel()
    if values.ndim > 1 or not all(not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating))
                                  and math.isfinite(v) and v >= 0 for v in flat):
        raise ValueError(f"{argument} must be a bound >= 0 on the reading error of every state entry, or a "
                         f"sequence of one per entry [state units]; got {state_error!r}")
    bounds = flat.astype(float)
    if values.ndim == 0:
        return bounds if n_states is None else np.full(n_states, bounds[0])
    if n_states is not None and len(bounds) != n_states:
        raise ValueError(f"{argument} must have one bound per state entry ({n_states}); got {len(bounds)}")
    return bounds


#: The backups a filter can be told by name (see :class:`CertificateOptions`).
BACKUP_CHOICES = ("auto", "linearised")


@dataclass(frozen=True)
class CertificateOptions:
    """The certificate behind the ECBF QP (:class:`wrappers.BackupCertificate`).

    Attributes
    ----------
    backup : "auto", "linearised" or safe_envs.backup.BackupController
        The backup law and its invariant sets. ``"auto"``: the environment's own (``env.unwrapped.backup``); for an
        environment without one and a known ``sampled_model``, one built for the plant
        (:class:`safe_envs.linearised_backup.LinearisedBackup`: LQR at its equilibria with proven sets); without a
        sampled model, the bare ECBF and a :class:`wrappers.BackupWarning`. ``"linearised"``: the built one even
        where the environment has its own (to compare them).
    horizon : float or None
        Longest backup rollout [s]; None: the backup's own.
    margin : float or tuple of float
        What every barrier must keep at each sample of a certified trajectory [barrier units].
    blend_steps : int
        Bisection steps toward a rejected proposal (0: the backup action itself).
    between_samples : bool
        Also certify each period between its samples (Hermite interpolants of the barriers).
    sampled_model : safe_envs.SampledModel or None
        How the environment steps the model over one control period; None: ``env.unwrapped.sampled_model``.
    model_error : float, mapping of str to float, or None
        The declared model error: the true physical parameters lie within ``plant.parameters[name] * (1 +- F)``
        (one fraction F for all, or one per name; fractions in [0, 1)). None: the nominal certificate, exact on the
        model only. Given, the certificate is :class:`wrappers.RobustBackupCertificate`.
    state_error : float, sequence of float, or None
        The declared reading error: the state the filter reads is within this of the true one, entrywise [state
        units] (one bound for all entries, or one per entry). None: the state is read exactly. Given, the
        certificate is :class:`wrappers.RobustBackupCertificate` (with ``model_error`` 0 if that is None).
    """

    backup: object = "auto"
    horizon: float | None = None
    margin: float | tuple[float, ...] = 1e-4
    blend_steps: int = 0
    between_samples: bool = False
    sampled_model: SampledModel | None = None
    model_error: float | tuple | None = None
    state_error: float | tuple | None = None

    def __post_init__(self):
        if self.state_error is not None:  # checked, and kept as a float or a tuple: hashable and comparable
            bounds = declared_state_error(self.state_error, None)
            object.__setattr__(self, "state_error", float(bounds[0]) if np.ndim(self.state_error) == 0 else
                               tuple(bounds.tolist()))
        if isinstance(self.model_error, Mapping):  # kept as sorted pairs: the options stay hashable and comparable
            object.__setattr__(self, "model_error", tuple(sorted(self.model_error.items())))
        if self.model_error is not None:
            names = [name for name, _ in self.model_error] if isinstance(self.model_error, tuple) else []
            declared_fractions({name: 1.0 for name in names} or {"any": 1.0}, self.model_error)  # values checked
        if isinstance(self.backup, str) and self.backup not in BACKUP_CHOICES:
            raise ValueError(f"backup must be one of {BACKUP_CHOICES}, None or a BackupController; got "
                             f"{self.backup!r}")
        if isinstance(self.margin, (list, np.ndarray)):
            object.__setattr__(self, "margin", tuple(float(m) for m in self.margin))


@dataclass(frozen=True)
class FilterOptions:
    """Everything a safety filter is built with, beyond the environment and its model.

    Attributes
    ----------
    barriers : tuple of BarrierOptions
        One entry per barrier (default: the environment's own, with poles chosen).
    metric : {"input", "output"}
        What "closest to the nominal action" means (:class:`wrappers.ECBFSafetyWrapper`).
    certificate : CertificateOptions or None
        The certificate behind the QP; None: the paper's bare ECBF.
    on_corollary2_failure : {"warn", "raise", "ignore"}
        What to do when a start fails Corollary 2 for the poles.
    initial_box : (lows, highs) or None
        With poles to choose: the box of initial states [state units] they must satisfy Corollary 2 over.
    """

    barriers: tuple[BarrierOptions, ...] = (BarrierOptions(),)
    metric: str = "input"
    certificate: CertificateOptions | None = field(default_factory=CertificateOptions)
    on_corollary2_failure: str = "warn"
    initial_box: tuple | None = None

    def __post_init__(self):
        barriers = tuple(self.barriers)
        if not barriers or not all(isinstance(b, BarrierOptions) for b in barriers):
            raise TypeError(f"barriers must be a non-empty sequence of BarrierOptions; got {self.barriers!r}")
        object.__setattr__(self, "barriers", barriers)
        if self.metric not in ("input", "output"):
            raise ValueError(f"metric must be 'input' or 'output'; got {self.metric!r}")
        if self.certificate is not None and not isinstance(self.certificate, CertificateOptions):
            raise TypeError(f"certificate must be a CertificateOptions or None; got "
                            f"{type(self.certificate).__name__}")
        if self.on_corollary2_failure not in ("warn", "raise", "ignore"):
            raise ValueError(f"on_corollary2_failure must be 'warn', 'raise' or 'ignore'; got "
                             f"{self.on_corollary2_failure!r}")

    @classmethod
    def build(cls, options: FilterOptions | None = None, **shorthand) -> FilterOptions:
        """``options`` (default ``FilterOptions()``) with the flat keywords of :data:`SHORTHAND` applied.

        Raises
        ------
        TypeError
            If a keyword is not one of :data:`SHORTHAND` (the message lists them), or ``options`` is not a
            FilterOptions.
        ValueError
            If ``poles`` or ``margin`` has not one entry per barrier.
        """
        if options is None:
            options = cls()
        elif not isinstance(options, FilterOptions):
            raise TypeError(f"options must be a wrappers.FilterOptions; got {type(options).__name__}")
        unknown = sorted(set(shorthand) - set(SHORTHAND))
        if unknown:
            raise TypeError(f"unexpected keyword arguments {unknown}: a filter takes options= (a FilterOptions) "
                            f"and the keywords {sorted(SHORTHAND)}")
        if not shorthand:
            return options
        barriers = list(options.barriers)
        if "barrier" in shorthand:
            entries = shorthand["barrier"]
            entries = list(entries) if isinstance(entries, (list, tuple)) else [entries]
            barriers = [BarrierOptions(barrier=entry) for entry in entries]
        if shorthand.get("poles") is not None:
            poles = list(shorthand["poles"])
            one_list = len(barriers) == 1 and (len(poles) == 0 or (poles[0] is not None and np.ndim(poles[0]) == 0))
            poles = [poles] if one_list else poles
            if len(poles) != len(barriers):
                raise ValueError(f"poles must have one list per barrier: {len(barriers)} barriers, {len(poles)} "
                                 "lists")
            barriers = [dataclasses.replace(b, poles=None if p is None else tuple(p)) for b, p in zip(barriers, poles)]
        if "margin" in shorthand:
            margin = shorthand["margin"]
            margins = list(margin) if isinstance(margin, (list, tuple)) else [margin] * len(barriers)
            if len(margins) != len(barriers):
                raise ValueError(f"margin must be one number or one per barrier: {len(barriers)} barriers, "
                                 f"{len(margins)} margins")
            barriers = [dataclasses.replace(b, margin=m) for b, m in zip(barriers, margins)]
        changes = {"barriers": tuple(barriers)}
        for name in ("metric", "on_corollary2_failure", "initial_box"):
            if name in shorthand:
                changes[name] = shorthand[name]
        certificate = options.certificate
        if "backup" in shorthand:
            backup = shorthand["backup"]
            certificate = None if backup is None else dataclasses.replace(certificate or CertificateOptions(),
                                                                          backup=backup)
        settings = {SHORTHAND[name][1]: shorthand[name] for name in shorthand if SHORTHAND[name][0] == "certificate"
                    and name != "backup"}
        if settings and certificate is not None:  # with backup=None they certify nothing
            certificate = dataclasses.replace(certificate, **settings)
        changes["certificate"] = certificate
        return dataclasses.replace(options, **changes)


#: The flat keywords, and what each sets: (where, field).
SHORTHAND: dict[str, tuple[str, str]] = {
    "poles": ("barriers", "poles"),
    "barrier": ("barriers", "barrier"),
    "margin": ("barriers", "margin"),
    "metric": ("filter", "metric"),
    "on_corollary2_failure": ("filter", "on_corollary2_failure"),
    "initial_box": ("filter", "initial_box"),
    "backup": ("certificate", "backup"),
    "backup_horizon": ("certificate", "horizon"),
    "certificate_margin": ("certificate", "margin"),
    "backup_blend_steps": ("certificate", "blend_steps"),
    "certificate_between_samples": ("certificate", "between_samples"),
    "sampled_model": ("certificate", "sampled_model"),
    "model_error": ("certificate", "model_error"),
    "state_error": ("certificate", "state_error"),
}
