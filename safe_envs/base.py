"""What every environment here shares: the revealed plant, the clock, cost and truncation, and human rendering."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import sympy

from safe_envs.plant import ControlAffinePlant, zoh_matrices
from safe_envs.validation import validated_vector

__all__ = ["PlantEnv", "SAMPLED_MODEL_KINDS", "SampledModel"]

#: How an environment can step its plant, for :class:`SampledModel`.
SAMPLED_MODEL_KINDS = ("zoh-linear", "rk4", "euler", "semi-implicit-euler", "custom")


@dataclass(frozen=True)
class SampledModel:
    """How an environment steps its plant over one control period, for a certificate that must predict it.

    The input is held over the period in every kind. With h = dt / substeps and x = (q, v) split in halves
    (positions, then their rates) where a kind needs it:

    - ``"zoh-linear"``: the exact zero-order hold through the matrix exponential (linear plants only);
    - ``"rk4"``: ``substeps`` classical RK4 steps (the environments of :mod:`safe_envs`);
    - ``"euler"``: ``substeps`` explicit Euler steps, x + h (f(x) + g(x) u);
    - ``"semi-implicit-euler"``: Gymnasium's classic-control integrator (Pendulum-v1, CartPole-v1's
      ``"semi-implicit euler"``, MountainCarContinuous-v0): the rates first, v+ = v + h v'(q, v, u), then the
      positions with the new rates, q+ = q + h q'(q, v+, u); the state's dimension must be even;
    - ``"custom"``: ``step(x, u, dt)``, the user's own step over the whole period. It is called once on sympy
      symbols (sympy matrices x of shape (n, 1) and u of shape (m, 1)) and must return the n entries of the next
      state as sympy expressions (``sympy.sin``, ``sympy.Min``, ... in place of numpy's), so that the certificate
      compiles it and a backup builder can bound it: an environment's clipping of its speeds, for example.

    Attributes
    ----------
    kind : str
        One of :data:`SAMPLED_MODEL_KINDS`.
    dt : float
        Control period [s].
    substeps : int
        Integration steps per control period (1 for ``"zoh-linear"`` and ``"custom"``).
    step : callable or None
        ``step(x, u, dt)`` for ``"custom"`` (required there, refused elsewhere).
    tolerance : float
        How far, relative to 1 + |x| in every entry, the environment's own arithmetic may leave the model's in one
        period: rounding, not model error (for that, ``model_error=`` and ``state_error=``). The mismatch monitor
        flags a state further than this from its prediction; :class:`safe_envs.linearised_backup.LinearisedBackup`
        proves its sets against it. The default is float64's; Pendulum-v1 multiplies the torque in float32,
        which needs 1e-7.
    """

    kind: str
    dt: float
    substeps: int = 1
    step: Callable | None = None
    tolerance: float = 1e-9

    def __post_init__(self):
        if self.kind not in SAMPLED_MODEL_KINDS:
            raise ValueError(f"kind must be one of {SAMPLED_MODEL_KINDS}; got {self.kind!r}")
        if isinstance(self.dt, bool) or not (isinstance(self.dt, (int, float, np.floating, np.integer))
                                             and np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive finite control period [s]; got {self.dt!r}")
        if isinstance(self.substeps, bool) or int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer; got {self.substeps!r}")
        if self.kind in ("zoh-linear", "custom") and self.substeps != 1:
            raise ValueError(f"substeps must be 1 for kind {self.kind!r} (one step over the period); got "
                             f"{self.substeps!r}")
        if self.kind == "custom" and not callable(self.step):
            raise TypeError("kind 'custom' needs step=, a function step(x, u, dt) of sympy matrices returning the "
                            f"next state; got {self.step!r}")
        if isinstance(self.tolerance, bool) or not (isinstance(self.tolerance, (int, float, np.floating, np.integer))
                                                    and 0 <= self.tolerance < 1e-3):
            raise ValueError(f"tolerance must be a rounding-sized number in [0, 1e-3) (a larger error is a model "
                             f"error: declare it with model_error= or state_error=); got {self.tolerance!r}")
        if self.kind != "custom" and self.step is not None:
            raise ValueError(f"step= is for kind 'custom' only; kind {self.kind!r} steps by its own rule")

    def substep(self, plant: ControlAffinePlant) -> tuple[list[sympy.Expr], tuple[sympy.Symbol, ...], float]:
        """One integration step as sympy expressions: (the next state's n entries in ``plant.state_symbols`` and
        the returned input symbols, those input symbols, the step h [s]); the period is ``substeps`` such steps.
        The certificate's code generator writes ``"zoh-linear"`` and ``"rk4"`` out itself (as a matrix product,
        and as loops over the RK4 stages); a backup builder differentiates these formulas.

        Raises
        ------
        ValueError
            If ``"zoh-linear"`` meets a nonlinear plant, ``"semi-implicit-euler"`` an odd state dimension, or if a
            ``"custom"`` step does not return n sympy expressions of the state and the input.
        """
        inputs = sympy.symbols(f"_u0:{plant.n_inputs}", real=True)
        x, u = plant.state_vector, sympy.Matrix(inputs)
        h = float(self.dt) / int(self.substeps)
        rate = plant.drift + plant.input_matrix * u
        if self.kind == "zoh-linear":
            a, b = zoh_matrices(*plant.linear_matrices(), h)
            return list(_as_sympy(a) * x + _as_sympy(b) * u), inputs, h
        if self.kind in ("rk4", "euler", "semi-implicit-euler"):
            return self._integrated(plant.name, plant.state_symbols, rate, h), inputs, h
        if self.kind == "custom":
            return self._custom_entries(plant, inputs), inputs, h
        raise AssertionError(f"unreachable: kind {self.kind!r} was checked in __post_init__")

    def _custom_entries(self, plant: ControlAffinePlant, inputs, parameters: dict | None = None) -> list:
        """The ``"custom"`` step's next state on sympy symbols, ``step(x, u, dt)`` or, with ``parameters`` (names to
        symbols), ``step(x, u, dt, parameters)``; checked to be n expressions of the state, the input and those
        parameters only."""
        n, signature = plant.n_states, "step(x, u, dt)" if parameters is None else "step(x, u, dt, parameters)"
        arguments = (plant.state_vector, sympy.Matrix(inputs), float(self.dt)) + (() if parameters is None
                                                                                  else (parameters,))
        try:
            result = self.step(*arguments)
            entries = [sympy.sympify(e) for e in (result if not isinstance(result, sympy.MatrixBase)
                                                  else list(result))]
        except TypeError as error:
            if parameters is not None:  # most likely a step that takes no parameters
                raise ValueError(f"a model error with a 'custom' sampled model needs a step that takes the "
                                 f"parameters, {signature} with parameters a mapping from the names of "
                                 f"plant.parameters {sorted(plant.parameters)} to sympy symbols: it raised "
                                 f"TypeError: {error}") from error
            raise ValueError(f"SampledModel's {signature} must return the next state as {n} sympy expressions of x "
                             f"and u (use sympy's functions, not numpy's): it raised TypeError: {error}") from error
        except (ValueError, AttributeError, sympy.SympifyError) as error:
            raise ValueError(f"SampledModel's {signature} must return the next state as {n} sympy expressions of x "
                             f"and u (use sympy's functions, not numpy's): it raised {type(error).__name__}: "
                             f"{error}") from error
        allowed = set(plant.state_symbols) | set(inputs) | set((parameters or {}).values())
        if len(entries) != n or any(not e.free_symbols <= allowed for e in entries):
            raise ValueError(f"SampledModel's {signature} must return {n} expressions of the state, the input"
                             f"{'' if parameters is None else ' and the parameters'} only; got {entries!r}")
        return entries

    def _integrated(self, name: str, state_symbols, rate: sympy.Matrix, h: float) -> list[sympy.Expr]:
        """One step of h [s] of this kind's integrator on x' = rate(x), as the next state's entries."""
        x, n = sympy.Matrix(state_symbols), len(state_symbols)
        if self.kind == "rk4":
            def rates_at(y):
                return rate.xreplace(dict(zip(state_symbols, y)))

            k1 = rate
            k2 = rates_at(x + h / 2 * k1)
            k3 = rates_at(x + h / 2 * k2)
            k4 = rates_at(x + h * k3)
            return list(x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        if self.kind == "euler":
            return [xi + h * ri for xi, ri in zip(x, rate)]
        if n % 2:  # semi-implicit Euler
            raise ValueError(f"kind 'semi-implicit-euler' splits the state into positions and their rates, so its "
                             f"dimension must be even; plant {name!r} has {n} states")
        half = n // 2
        rates = [x[half + i] + h * rate[half + i] for i in range(half)]
        new_rates = dict(zip(state_symbols[half:], rates))
        positions = [x[i] + h * rate[i].xreplace(new_rates) for i in range(half)]
        return positions + rates

    def parametric_substep(self, plant: ControlAffinePlant) -> tuple[list[sympy.Expr], tuple[sympy.Symbol, ...],
                                                                     float, tuple[sympy.Symbol, ...]]:
        """:meth:`substep` with the plant's physical parameters symbolic (``plant.parametric``): (entries, input
        symbols, h, the parameters' symbols in the order of ``plant.parameters``), for a certificate that bounds how
        the step moves over a declared parameter box. A ``"custom"`` step takes them as ``step(x, u, dt,
        parameters)``, ``parameters`` a mapping from the names of ``plant.parameters`` to sympy symbols.

        Raises
        ------
        ValueError
            If the plant declares no parametric form, for ``"zoh-linear"`` (its matrices are numbers), or if a
            ``"custom"`` step does not take ``parameters``.
        """
        parametric = getattr(plant, "parametric", None)
        if parametric is None:
            raise ValueError(f"a model error needs the plant's parametric form (plant.parametric, its f and g in "
                             f"symbols of its parameters); plant {plant.name!r} has none")
        if self.kind == "zoh-linear":
            raise ValueError("model_error with a built backup needs a symbolic step, and kind 'zoh-linear' is a "
                             "matrix exponential: for a linear chain, backup='auto' with its CartSpringBackup gets "
                             "the robust certificate that bounds it in closed form")
        theta = tuple(parametric.symbols[name] for name in plant.parameters)
        inputs = sympy.symbols(f"_u0:{plant.n_inputs}", real=True)
        h = float(self.dt) / int(self.substeps)
        if self.kind == "custom":
            return self._custom_entries(plant, inputs, dict(zip(plant.parameters, theta))), inputs, h, theta
        rate = sympy.Matrix(parametric.drift) + sympy.Matrix(parametric.input_matrix) * sympy.Matrix(inputs)
        return self._integrated(plant.name, plant.state_symbols, rate, h), inputs, h, theta

    def stepper(self, plant: ControlAffinePlant) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """``step(x, u)``: the state one control period after x [state units] with u held, in numpy, its formula
        compiled once (an environment stepping by this kind builds it in ``__init__``). The reference the compiled
        certificate's step is tested against."""
        dt, substeps, m = float(self.dt), int(self.substeps), plant.n_inputs
        if self.kind == "zoh-linear":
            a, b = zoh_matrices(*plant.linear_matrices(), dt)
            return lambda x, u: a @ np.asarray(x, dtype=float) + b @ np.asarray(u, dtype=float).reshape(m)
        if self.kind == "rk4":
            return lambda x, u: plant.rk4_step(np.asarray(x, dtype=float), np.asarray(u, dtype=float).reshape(m),
                                               dt, substeps)
        entries, inputs, _ = self.substep(plant)
        function = sympy.lambdify((plant.state_symbols, inputs), entries, modules="math")

        def step(x, u):
            x, u = np.asarray(x, dtype=float), tuple(np.asarray(u, dtype=float).reshape(m))
            for _ in range(substeps):
                x = np.array(function(tuple(x), u), dtype=float)
            return x

        return step

    def predict(self, plant: ControlAffinePlant, x, u) -> np.ndarray:
        """One period from x under u held: ``stepper(plant)(x, u)``, its formula compiled for this call alone (use
        :meth:`stepper` to step repeatedly). Not ``__call__``: vector environments' ``get_attr`` calls what is
        callable."""
        return self.stepper(plant)(x, u)


def _as_sympy(array) -> sympy.Matrix:
    return sympy.Matrix(np.asarray(array, dtype=float).tolist())


class PlantEnv(gym.Env):
    """A Gymnasium environment stepping a :class:`safe_envs.ControlAffinePlant` with a held input.

    Subclasses set ``plant``, ``dt`` [s], ``horizon`` [s], ``terminate_on_violation``, ``render_mode`` and
    ``_render_every`` in ``__init__``, and define :meth:`_default_state`, :meth:`_validated_action` (clipped to the
    action box), :meth:`_reward`, :meth:`_advance_from` (the state one control period later) and, for the safety
    filter's certificate, ``sampled_model`` (how :meth:`_advance_from` integrates) and ``backup`` (a
    :class:`safe_envs.backup.BackupController`); without a backup the filter is the bare ECBF. A worked example of
    about 40 lines: ``examples/double_integrator.py`` (``docs/custom_plant.md``).

    ``info`` carries ``barrier`` (B(x) after the step; >= 0 is safe), ``cost`` (1.0 when B < 0, the
    Safety-Gymnasium convention) and ``time`` [s], each a ``numpy.float64``, plus :meth:`_extra_info`. The episode
    is truncated at ``horizon``; leaving the safe set terminates it only with ``terminate_on_violation``.
    """

    # The contract, declared: what a subclass sets in __init__ ...
    plant: ControlAffinePlant
    dt: float  # control period [s]
    horizon: float  # episode length [s]
    terminate_on_violation: bool = False
    render_mode: str | None = None
    _render_every: int = 1  # human mode draws every _render_every steps
    #: What a certificate needs (the safety filter reads both): how :meth:`_advance_from` steps the plant, and the
    #: backup controller to fall back on. None: the filter predicts nothing and is the bare ECBF. Subclasses set
    #: them, or define properties.
    sampled_model: SampledModel | None = None
    backup = None

    # ... and what it defines.
    def _default_state(self) -> np.ndarray:
        """The state a reset without ``options["state"]`` starts from."""
        raise NotImplementedError(f"{type(self).__name__} must define _default_state()")

    def _validated_action(self, action) -> np.ndarray:
        """``action`` as the plant's input: a finite array of the input's shape, clipped to the action box; else a
        ValueError (raised before anything changes)."""
        raise NotImplementedError(f"{type(self).__name__} must define _validated_action(action)")

    def _reward(self, u: np.ndarray) -> float:
        """The reward of the step about to be taken with input ``u`` from the current state."""
        raise NotImplementedError(f"{type(self).__name__} must define _reward(u)")

    def _advance_from(self, state: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state one control period after ``state`` with ``u`` held, by the environment's integrator."""
        raise NotImplementedError(f"{type(self).__name__} must define _advance_from(state, u)")

    def _with_parameters(self, values: dict) -> None:
        """Rebuild the plant (and what is computed from it) with the physical parameters ``values`` (names of
        ``plant.parameters``, already checked) changed and the others kept; raise before anything changes if a value
        is invalid. Optional: without it, ``reset(options={"parameters": ...})`` raises."""
        raise NotImplementedError(f"{type(self).__name__} does not take new parameters at reset")

    def _validated_parameters(self, parameters) -> dict:
        """``options["parameters"]`` as a dict of floats, or a ValueError naming what is wrong."""
        known = self.plant.parameters
        if not hasattr(parameters, "items"):
            raise ValueError(f'options["parameters"] must be a mapping from parameter names to values; got '
                             f"{parameters!r}")
        unknown = sorted(set(parameters) - set(known))
        if unknown:
            raise ValueError(f'options["parameters"] has unknown names {unknown}; {type(self).__name__} has '
                             f"{sorted(known)}")
        values = {}
        for name, value in parameters.items():
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(value):
                raise ValueError(f'options["parameters"]["{name}"] must be a finite number; got {value!r}')
            values[name] = float(value)
        return values

    def transition(self, state, action) -> np.ndarray:
        """The state one control period after ``state`` with ``action`` held, by the environment's own integrator.

        Changes nothing: this is the model a certificate predicts with. ``action`` is clipped to the action box as
        :meth:`step` clips it.
        """
        return self._advance_from(validated_vector(state, self.plant.n_states, "state"), self._validated_action(action))

    def _advance(self, u: np.ndarray) -> np.ndarray:
        return self._advance_from(self.state, u)

    @staticmethod
    def _validated_timing(dt: float, horizon: float) -> None:
        """A horizon shorter than one control period would truncate every episode at its first step."""
        if horizon < dt:
            raise ValueError(f"horizon must be at least one control period dt = {dt} s; got {horizon!r}")

    @property
    def n_steps(self) -> int:
        """Steps per episode: the horizon divided by the control period, rounded."""
        return int(round(self.horizon / self.dt))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``options["state"]``: the start (default :meth:`_default_state`);
        ``options["parameters"]``: the true physical parameters from this episode on, a mapping from names of
        ``plant.parameters`` to values (the others kept), for model error and domain randomisation. The plant is
        rebuilt with them (``env.unwrapped.plant`` is the truth's; a filter built before keeps the model it was given).
        Bad options raise a ValueError naming them before anything changes."""
        super().reset(seed=seed)
        state = None if options is None else options.get("state")
        parameters = None if options is None else options.get("parameters")
        if state is not None:
            state = validated_vector(state, self.plant.n_states, 'options["state"]').copy()
        if parameters is not None:
            self._with_parameters(self._validated_parameters(parameters))
        if state is None:
            state = self._default_state()
        self.state, self.time, self._step_count = state, 0.0, 0
        self._on_reset()
        if self.render_mode == "human":
            self.render()
        return self.state.copy(), self._info()

    def step(self, action):
        u = self._validated_action(action)  # raises before anything changes: a rejected action loses nothing
        reward = self._reward(u)
        next_state = self._advance(u)
        if not np.isfinite(next_state).all():
            raise FloatingPointError(f"the integration diverged from state {self.state} with input {u}")
        self.state = next_state
        self._step_count += 1
        self.time = self._step_count * self.dt  # derived, not accumulated: no drift over long episodes
        self._on_step(u)
        info = self._info()
        terminated = self.terminate_on_violation and info["cost"] > 0
        truncated = self._step_count >= self.n_steps
        if self.render_mode == "human" and (self._step_count % self._render_every == 0 or terminated or truncated):
            self.render()
        return self.state.copy(), float(reward), bool(terminated), bool(truncated), info

    def _info(self) -> dict:
        # numpy scalars, not Python floats: tensor clients (torchrl's info readers) ask every value for its dtype.
        barrier = np.float64(self.plant.evaluate_barrier(self.state))
        return {"barrier": barrier, "cost": np.float64(barrier < 0.0), "time": np.float64(self.time),
                **self._extra_info()}

    def _on_reset(self) -> None:
        """Hook after the state is reset (for example to clear the last action drawn)."""

    def _on_step(self, u: np.ndarray) -> None:
        """Hook after a step with the applied input ``u``."""

    def _extra_info(self) -> dict:
        return {}
