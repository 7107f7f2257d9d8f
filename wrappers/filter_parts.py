"""The parts every safety filter is built from: the model, its ECBFs, the metric's output chains, the certificate
and the reader of the true state.

:class:`wrappers.ECBFSafetyWrapper`, the batched filters of :mod:`wrappers.vector_filter` and the controllers of
:mod:`agents.clf_qp` build their filters from these, so that one environment gets the same rows, metric and
certificate whichever of them filters it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sympy

from safe_envs.base import SampledModel
from safe_envs.plant import ControlAffinePlant
from wrappers.caller import user_stacklevel
from wrappers.certificate import BackupCertificate, BackupWarning
from wrappers.ecbf import ExponentialCBF
from wrappers.filter_options import BACKUP_CHOICES, CertificateOptions, FilterOptions
from wrappers.lie_derivatives import lie_derivatives
from wrappers.pole_choice import choose_poles, pole_shape
from wrappers.symbolic_barrier import recorded_barriers

__all__ = ["DefaultPolesWarning", "RevealedModel", "StateReader", "barriers_of", "build_barriers", "build_certificate",
           "filter_plant", "output_chains", "recorded_options"]


class DefaultPolesWarning(UserWarning):
    """No poles were given: the filter chose them (the message says which)."""


def build_barriers(plant, barrier=None, poles=None, margin=0.0, x0=None, *, initial_box=None) -> list[ExponentialCBF]:
    """ECBFs from the ``barrier`` and ``poles`` arguments of the wrapper and the controllers.

    Parameters
    ----------
    plant : ControlAffinePlant
    barrier : None, callable, or list of (callable or None)
        ``None`` is the environment's own constraint ``plant.barrier``. A callable takes the state vector (a sympy
        column of ``plant.state_symbols``, indexable as ``x[0]``) and returns B(x), written with sympy functions
        where it needs them (``sympy.sin``). A list gives several barriers, ``None`` in it standing for the
        environment's own.
    poles : sequence of float, or list of them, optional
        One list of poles per barrier (a flat list when there is one barrier); ``None`` for a barrier (or for all)
        picks the slowest poles -s [1, 1.1, ...] that satisfy Corollary 2 at ``x0`` (or over ``initial_box``),
        :func:`wrappers.pole_choice.choose_poles`, and says which in a :class:`DefaultPolesWarning`.
    margin : float or list of float
        Tightening of each barrier (see :class:`ExponentialCBF`); one value for all, or one per barrier.
    x0 : ndarray, optional
        The initial state the default poles must satisfy Corollary 2 at; with neither it nor ``initial_box``, the
        default poles are -[1, 1.1, ...].
    initial_box : (lows, highs), optional
        A box of initial states [state units] the default poles must satisfy Corollary 2 over (sampled, vertices
        included); takes the place of ``x0``.

    Raises
    ------
    wrappers.pole_choice.PoleChoiceError
        If default poles are asked for and none in the searched range satisfies Corollary 2 there.
    ValueError, TypeError
        If ``poles`` or ``margin`` has not one entry per barrier, or a barrier is neither None nor callable.
    """
    # The parallel arguments split into one BarrierOptions per barrier, as every filter's shorthand is.
    entries = FilterOptions.build(barrier=barrier, poles=poles, margin=margin).barriers
    return _ecbfs(plant, entries, x0, initial_box)


def _ecbfs(plant, entries, x0, initial_box) -> list[ExponentialCBF]:
    """One ECBF per :class:`wrappers.BarrierOptions` of ``entries`` (see :func:`build_barriers`)."""
    certificates = []
    for index, entry in enumerate(entries):
        name = "the environment's barrier" if entry.barrier is None else f"barrier {index}"
        expression = sympy.sympify(plant.barrier if entry.barrier is None else entry.barrier(plant.state_vector))
        barrier_poles = None if entry.poles is None else list(entry.poles)
        if barrier_poles is None:
            def certificate_for(candidate, expression=expression, name=name, barrier_margin=entry.margin):
                return ExponentialCBF(plant, expression, candidate, name=name, margin=barrier_margin)

            relative_degree = lie_derivatives(plant, expression, name=name).relative_degree
            if x0 is None and initial_box is None:
                barrier_poles = (-pole_shape(relative_degree)).tolist()
                chosen = f"{barrier_poles} (no initial state to check Corollary 2 at)"
            else:
                choice = choose_poles(certificate_for, relative_degree, None if initial_box is not None else x0,
                                      box=initial_box, name=name)
                barrier_poles, chosen = choice.poles.tolist(), str(choice)
            warnings.warn(f"no poles given for {name}: using {chosen}", DefaultPolesWarning,
                          stacklevel=user_stacklevel())
        certificates.append(ExponentialCBF(plant, expression, barrier_poles, name=name, margin=entry.margin))
    return certificates


def barriers_of(plant, options: FilterOptions, x0=None) -> list[ExponentialCBF]:
    """The ECBFs of ``options.barriers`` (as :func:`build_barriers` builds them), default poles chosen at ``x0`` or
    over ``options.initial_box``."""
    return _ecbfs(plant, options.barriers, x0, options.initial_box)


def recorded_options(options: FilterOptions | None, certificates) -> FilterOptions | None:
    """``options`` with each barrier callable replaced by its :class:`wrappers.symbolic_barrier.SymbolicBarrier`
    (``certificates[i]`` built from barrier ``i``), so that what a wrapper records pickles (lambdas do not)."""
    if options is None:
        return None
    barriers = tuple(dataclasses.replace(entry, barrier=recorded_barriers(entry.barrier, [certificate]))
                     for entry, certificate in zip(options.barriers, certificates))
    return dataclasses.replace(options, barriers=barriers)


NO_PLANT_HELP = ("give the filter your model as plant= (a safe_envs.ControlAffinePlant, with state= when "
                 "env.unwrapped has no 'state'; see docs/custom_plant.md), or use an environment that reveals its "
                 "plant as env.unwrapped.plant (a safe_envs.PlantEnv)")


def filter_plant(plant, env_plant, action_space=None, owner: str = "the filter") -> ControlAffinePlant:
    """The model the ECBF rows are built from.

    Parameters
    ----------
    plant : ControlAffinePlant or None
        The model given to the filter (``plant=``); None: the environment's own.
    env_plant : ControlAffinePlant or None
        The environment's own model (``env.unwrapped.plant``), None when it reveals none.
    action_space : gymnasium.spaces.Box, optional
        The environment's action space: a model given for an environment without a plant must have one input per
        entry of it.
    owner : str
        Who asks, for the error messages.

    Raises
    ------
    TypeError
        If there is neither a model nor an environment's plant (the message names both ways out).
    ValueError
        If ``plant`` is not a ControlAffinePlant, or its dimensions differ from the environment's plant or action.
    """
    if plant is None:
        if env_plant is None:
            raise TypeError(f"{owner} needs a model of the environment and none was given: {NO_PLANT_HELP}")
        return env_plant
    if not isinstance(plant, ControlAffinePlant):
        raise ValueError(f"plant must be a ControlAffinePlant; got {type(plant).__name__}")
    if env_plant is not None and (plant.n_states, plant.n_inputs) != (env_plant.n_states, env_plant.n_inputs):
        raise ValueError(
            f"plant must have the environment's {env_plant.n_states} states and {env_plant.n_inputs} inputs; "
            f"{plant.name!r} has {plant.n_states} states and {plant.n_inputs} inputs"
        )
    if action_space is not None and tuple(action_space.shape) != (plant.n_inputs,):
        raise ValueError(f"plant must have one input per action entry: the action space has shape "
                         f"{action_space.shape}, {plant.name!r} has {plant.n_inputs} inputs")
    return plant


def output_chains(plant, metric: str):
    """The Lie-derivative chains of the tracking outputs for ``metric="output"`` (their L_g L_f^{r-1} rows make the
    decoupling matrix A(x), eq. 4); None for ``"input"``."""
    if metric not in ("input", "output"):
        raise ValueError(f"metric must be 'input' or 'output'; got {metric!r}")
    if metric == "input":
        return None
    if plant.output is None or len(plant.output) != plant.n_inputs:
        raise ValueError(
            "metric='output' needs a tracking output with one entry per input (a square decoupling matrix); "
            f"plant {plant.name!r} has {0 if plant.output is None else len(plant.output)}"
        )
    return [lie_derivatives(plant, y, name=f"output {j}") for j, y in enumerate(plant.output)]


@dataclass(frozen=True)
class RevealedModel:
    """What an environment reveals to a certificate beyond its plant: its backup controller, how it steps the
    plant over one control period and that period ``dt`` [s] (None where it reveals none; :class:`safe_envs.PlantEnv`
    declares all three), and its name, for the messages. A worker process's environment is read into one through
    ``get_attr``."""

    name: str
    backup: object = None
    sampled_model: object = None
    dt: float | None = None

    @classmethod
    def of(cls, env) -> RevealedModel:
        """What ``env.unwrapped`` reveals."""
        base = env.unwrapped
        return cls(type(base).__name__, getattr(base, "backup", None), getattr(base, "sampled_model", None),
                   getattr(base, "dt", None))


def _check_period(sampled_model: SampledModel, revealed: RevealedModel) -> None:
    """A certificate that predicts over another period than the environment's control period certifies nothing:
    refuse it where the environment says its period, warn where it does not."""
    period = revealed.dt
    if period is None:
        warnings.warn(f"{revealed.name} does not say its control period (no 'dt'): the certificate predicts over "
                      f"sampled_model.dt = {sampled_model.dt} s, and certifies nothing if the environment steps by "
                      "another period", BackupWarning, stacklevel=user_stacklevel())
    elif not (isinstance(period, (int, float, np.floating, np.integer)) and math.isclose(
            sampled_model.dt, float(period), rel_tol=1e-9)):
        raise ValueError(f"sampled_model.dt must be {revealed.name}'s control period dt = {period} s (the "
                         f"certificate predicts one control period ahead); got {sampled_model.dt} s")


def _built_backup(plant, sampled_model: SampledModel, u_min, u_max):
    """A :class:`safe_envs.linearised_backup.LinearisedBackup` for the plant (the sampled model and the box checked
    by :func:`build_certificate`), built once per process for a plant, integrator and box: a vector of filtered
    environments shares it (the build takes seconds; the backup's own caches are deterministic, so sharing changes
    nothing)."""
    from safe_envs.linearised_backup import LinearisedBackup  # python-control and scipy: heavy imports

    key = (sympy.srepr(plant.drift), sympy.srepr(plant.input_matrix), tuple(plant.state_symbols), sampled_model,
           tuple(map(float, u_min)), tuple(map(float, u_max)))
    if key not in _BUILT_BACKUPS:
        _BUILT_BACKUPS[key] = LinearisedBackup(plant, sampled_model, u_min, u_max)
    return _BUILT_BACKUPS[key]


#: The backups :func:`_built_backup` has built in this process.
_BUILT_BACKUPS: dict = {}


def build_certificate(revealed: RevealedModel, plant, certificates, u_min, u_max,
                      settings: CertificateOptions | None = CertificateOptions()) -> BackupCertificate | None:
    """The backup certificate behind the ECBF QP (:class:`wrappers.BackupCertificate`), or None for the bare ECBF.

    ``settings`` (:class:`wrappers.CertificateOptions`; None: the paper's bare ECBF): ``backup="auto"`` takes the
    environment's own (``revealed.backup``); for an environment without one, a backup is built for the plant
    (:class:`safe_envs.linearised_backup.LinearisedBackup`) if the sampled model is known, else the filter is the
    bare ECBF with a :class:`wrappers.BackupWarning` saying so. ``backup="linearised"`` builds one in any case.
    Every barrier of ``certificates`` is checked along the backup trajectories, predicted with
    ``settings.sampled_model`` (default the environment's own, ``revealed.sampled_model``: how it steps its plant
    over one control period).

    Raises
    ------
    TypeError
        If a backup is to be used and there is no sampled model to predict with (the message names the ways out).
    safe_envs.linearised_backup.NoBackupError
        If a backup is to be built and no equilibrium of the plant has a proven safe set (names ``backup=`` and
        ``backup=None``).
    ValueError
        If a backup is to be used and the input box ``[u_min, u_max]`` is not finite.
    """
    if settings is None:
        return None
    if not isinstance(settings, CertificateOptions):
        raise TypeError(f"the certificate's settings must be a wrappers.CertificateOptions or None; got "
                        f"{type(settings).__name__}")
    backup, sampled_model, build = settings.backup, settings.sampled_model, False
    if sampled_model is None:
        sampled_model = revealed.sampled_model
    if isinstance(backup, str):
        if backup not in BACKUP_CHOICES:
            raise ValueError(f"backup must be one of {BACKUP_CHOICES}, None or a BackupController; got {backup!r}")
        if backup == "auto" and revealed.backup is not None:
            backup = revealed.backup
        elif sampled_model is None and backup == "auto":
            warnings.warn(f"{revealed.name} reveals no backup controller and no sampled model: the filter is the "
                          "bare ECBF, with no guarantee under bounded inputs (give sampled_model= a "
                          "safe_envs.SampledModel saying how the environment steps, and a backup is built for the "
                          "plant; or backup= one of your own, or backup=None to say the bare ECBF is meant)",
                          BackupWarning, stacklevel=user_stacklevel())
            return None
        else:
            build = True  # below, once the sampled model and the box are checked
    if sampled_model is None:
        raise TypeError(f"a backup certificate predicts with the environment's integrator: {revealed.name} "
                        "has no 'sampled_model'; give sampled_model= a safe_envs.SampledModel (for example "
                        "SampledModel('rk4', dt=0.05) for a control period of 0.05 s), or backup=None for the "
                        "bare ECBF")
    if not isinstance(sampled_model, SampledModel):
        raise TypeError(f"sampled_model must be a safe_envs.SampledModel; got {type(sampled_model).__name__}")
    _check_period(sampled_model, revealed)
    if not (np.isfinite(u_min).all() and np.isfinite(u_max).all()):
        # The backup laws saturate into the box, and the certificate's promise is "whatever the policy does within
        # the bounds": neither means anything without them.
        raise ValueError(f"a backup certificate needs finite action bounds; the plant's input box is [{u_min}, "
                         f"{u_max}] (with ClipAction under the filter, put the filter directly on the environment "
                         "and ClipAction above it; or give backup=None for the bare ECBF)")
    if build:
        backup = _built_backup(plant, sampled_model, u_min, u_max)
    barriers = [c.barrier for c in certificates]
    if settings.model_error is not None or settings.state_error is not None:
        from wrappers.robust_certificate import RobustBackupCertificate  # scipy's and the robust kernel's imports

        declared = "model_error" if settings.model_error is not None else "state_error"
        if settings.blend_steps:
            raise ValueError(f"blend_steps must be 0 with {declared} (the robust certificate applies the backup "
                             f"action itself); got {settings.blend_steps}")
        from safe_envs.linearised_backup import LinearisedBackup

        if isinstance(backup, LinearisedBackup):  # a built backup: interval tubes through the nonlinear step
            from wrappers.interval_certificate import IntervalBackupCertificate

            return IntervalBackupCertificate(plant, sampled_model, backup, barriers, u_min, u_max,
                                             horizon=settings.horizon, margin=settings.margin,
                                             model_error=settings.model_error or 0.0, state_error=settings.state_error)
        return RobustBackupCertificate(plant, sampled_model, backup, barriers, u_min, u_max, horizon=settings.horizon,
                                       margin=settings.margin, model_error=settings.model_error or 0.0,
                                       state_error=settings.state_error)
    return BackupCertificate(plant, sampled_model, backup, barriers, u_min, u_max, horizon=settings.horizon,
                             margin=settings.margin, blend_steps=settings.blend_steps,
                             check_between_samples=settings.between_samples)


class StateReader:
    """The true state x [state units] a filter works from, read from an environment each control period.

    Parameters
    ----------
    base : gymnasium.Env
        The unwrapped environment.
    n_states : int
        The model's state dimension n.
    state : callable, optional
        ``state(base)`` -> the state, shape (n,). Default: ``base.state``.
    checked : bool
        Check every state read (a real, finite array of shape (n,)). Without it the default reading trusts the
        environment (those of :mod:`safe_envs` keep their state a finite (n,) array); a ``state`` function is
        always checked.

    Raises
    ------
    TypeError
        If ``state`` is neither None nor callable.
    """

    def __init__(self, base, n_states: int, state: Callable | None = None, checked: bool = True):
        if state is not None and not callable(state):
            raise TypeError(f"state must be a function of env.unwrapped returning its state; got "
                            f"{type(state).__name__}")
        self.base, self.n_states, self.function = base, int(n_states), state
        self.checked = checked or state is not None
        self._source = "env.unwrapped.state" if state is None else "state(env.unwrapped)"

    def __call__(self) -> np.ndarray:
        """The current state.

        Raises
        ------
        TypeError
            With the default reading, if the environment has no ``state`` attribute (the message says to give
            ``state=``).
        ValueError
            If a checked state is not a real, finite array of shape (n,).
        """
        if self.function is None:
            try:
                state = self.base.state
            except AttributeError as error:
                raise TypeError(f"{type(self.base).__name__} has no 'state' attribute (it may appear only after "
                                "reset): give the filter state=, a function of env.unwrapped returning the "
                                f"({self.n_states},) state") from error
            if not self.checked:
                return state
        else:
            state = self.function(self.base)
        return self.validated(state)

    def reader(self) -> Callable[[], np.ndarray]:
        """The cheapest callable that reads the state as this reader does: an unchecked default reading is the
        attribute itself (a PlantEnv always has its state), without the Python call of :meth:`__call__`."""
        if self.function is None and not self.checked:
            return functools.partial(getattr, self.base, "state")
        return self

    def validated(self, state) -> np.ndarray:
        """``state`` as a float array, or a ValueError naming where it came from and what was expected."""
        try:
            array = np.asarray(state, dtype=float)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{self._source} must give a real array of shape ({self.n_states},); got "
                             f"{state!r}") from error
        if array.shape != (self.n_states,):
            raise ValueError(f"{self._source} must give shape ({self.n_states},), one entry per state of the "
                             f"model; got shape {array.shape}")
        if not all(map(math.isfinite, array.tolist())):
            raise ValueError(f"{self._source} must give a finite state; got {array} (the filter passes no NaN on)")
        return array

    def initial(self) -> np.ndarray | None:
        """The state now, or None when the environment has none yet (before its first reset, the default reading
        or the ``state`` function raising AttributeError)."""
        if self.function is None and not hasattr(self.base, "state"):
            return None
        try:
            return np.asarray(self(), dtype=float)
        except AttributeError:
            return None
