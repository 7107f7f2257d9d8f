"""ECBFSafetyWrapper: project any policy's action through the exponential-CBF quadratic program.

At each step the wrapper reads the environment's true state, builds one ECBF row per barrier (eq. 36-38) and
applies the input closest to the nominal one that satisfies every row and the action bounds:

    u_safe = argmin_u ||u - u_nominal||^2   s.t.   L_f^{r_b} B + L_g L_f^{r_b-1} B u >= -K_b eta_b,  u in the box.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import sympy

from safe_envs.plant import ControlAffinePlant
from wrappers.certificate import BackupCertificate, BackupWarning
from wrappers.ecbf import ExponentialCBF
from wrappers.lie_derivatives import lie_derivatives
from wrappers.pole_choice import FeasibilityReport, choose_poles, feasibility_report, pole_shape
from wrappers.qp import SafetyQP
from wrappers.symbolic_barrier import recorded_barriers

__all__ = ["DefaultPolesWarning", "ECBFSafetyWrapper", "build_barriers", "build_certificate"]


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
    """
    barriers = barrier if isinstance(barrier, (list, tuple)) else [barrier]
    if poles is None:
        poles_list = [None] * len(barriers)
    else:
        poles_list = list(poles)
        if len(barriers) == 1 and (len(poles_list) == 0 or (poles_list[0] is not None and np.ndim(poles_list[0]) == 0)):
            poles_list = [poles_list]
    if len(poles_list) != len(barriers):
        raise ValueError(f"poles must have one list per barrier: {len(barriers)} barriers, {len(poles_list)} lists")
    margins = list(margin) if isinstance(margin, (list, tuple)) else [margin] * len(barriers)
    if len(margins) != len(barriers):
        raise ValueError(f"margin must be one number or one per barrier: {len(barriers)} barriers, {len(margins)} margins")
    certificates = []
    for index, (entry, barrier_poles, barrier_margin) in enumerate(zip(barriers, poles_list, margins)):
        name = "the environment's barrier" if entry is None else f"barrier {index}"
        if entry is None:
            expression = plant.barrier
        elif callable(entry):
            expression = entry(plant.state_vector)
        else:
            raise TypeError(f"{name} must be a callable of the state vector or None; got {type(entry).__name__}")
        expression = sympy.sympify(expression)
        if barrier_poles is None:
            def certificate_for(candidate, expression=expression, name=name, barrier_margin=barrier_margin):
                return ExponentialCBF(plant, expression, candidate, name=name, margin=barrier_margin)

            relative_degree = lie_derivatives(plant, expression, name=name).relative_degree
            if x0 is None and initial_box is None:
                barrier_poles = (-pole_shape(relative_degree)).tolist()
                chosen = f"{barrier_poles} (no initial state to check Corollary 2 at)"
            else:
                choice = choose_poles(certificate_for, relative_degree, None if initial_box is not None else x0,
                                      box=initial_box, name=name)
                barrier_poles, chosen = choice.poles.tolist(), str(choice)
            warnings.warn(f"no poles given for {name}: using {chosen}", DefaultPolesWarning, stacklevel=3)
        certificates.append(ExponentialCBF(plant, expression, barrier_poles, name=name, margin=barrier_margin))
    return certificates


def _model_plant(plant, env_plant) -> ControlAffinePlant:
    """The model the ECBF rows are built from: ``plant`` when given (checked against the environment's state and
    input dimensions), else the environment's own ``env_plant``. Shared with :mod:`wrappers.vector_filter`."""
    if plant is None:
        return env_plant
    if not isinstance(plant, ControlAffinePlant):
        raise ValueError(f"plant must be a ControlAffinePlant; got {type(plant).__name__}")
    if (plant.n_states, plant.n_inputs) != (env_plant.n_states, env_plant.n_inputs):
        raise ValueError(
            f"plant must have the environment's {env_plant.n_states} states and {env_plant.n_inputs} inputs; "
            f"{plant.name!r} has {plant.n_states} states and {plant.n_inputs} inputs"
        )
    return plant


def _output_chains(plant, metric: str):
    """The Lie-derivative chains of the tracking outputs for ``metric="output"`` (their L_g L_f^{r-1} rows make the
    decoupling matrix A(x), eq. 4); None for ``"input"``. Shared with :mod:`wrappers.vector_filter`."""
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


def build_certificate(base, plant, certificates, u_min, u_max, backup="auto", horizon=None,
                      margin=1e-4) -> BackupCertificate | None:
    """The backup certificate behind the ECBF QP (:class:`wrappers.BackupCertificate`), or None for the bare ECBF.

    ``backup="auto"`` takes the environment's own (``base.backup``); an environment without one gets the bare
    ECBF and a :class:`wrappers.BackupWarning` saying so. ``backup=None`` is the paper's bare ECBF. Every barrier
    of ``certificates`` is checked along the backup trajectories. Shared by the wrappers and the controllers.
    """
    if backup is None:
        return None
    if isinstance(backup, str):
        if backup != "auto":
            raise ValueError(f"backup must be 'auto', None or a BackupController; got {backup!r}")
        backup = getattr(base, "backup", None)
        if backup is None:
            warnings.warn(f"{type(base).__name__} reveals no backup controller: the filter is the bare ECBF, with no "
                          "guarantee under bounded inputs (give backup= a safe_envs.backup.BackupController)",
                          BackupWarning, stacklevel=3)
            return None
    sampled_model = getattr(base, "sampled_model", None)
    if sampled_model is None:
        raise TypeError(f"a backup certificate predicts with the environment's integrator: {type(base).__name__} "
                        "has no 'sampled_model' (a safe_envs.SampledModel); give backup=None for the bare ECBF")
    return BackupCertificate(plant, sampled_model, backup, [c.barrier for c in certificates], u_min, u_max,
                             horizon=horizon, margin=margin)


class ECBFSafetyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action through the exponential CBF quadratic program (in closed form for one barrier in the
    input metric, with piqp otherwise; see :class:`wrappers.SafetyQP`).

    Parameters
    ----------
    env : gymnasium.Env
        An environment whose ``unwrapped`` has ``plant`` (a :class:`safe_envs.ControlAffinePlant`) and ``state``.
        Its action space must be a Box: the bounds enter the QP.
    poles : sequence of float, or list of them, optional
        ECBF poles, one list per barrier; omitted, the filter picks the slowest poles -s [1, 1.1, ...] that satisfy
        Corollary 2 at the environment's current state (or over ``initial_box``) and says which
        (:func:`wrappers.pole_choice.choose_poles`). See :func:`build_barriers`.
    barrier : None, callable or list, optional
        The barrier(s); default the environment's own constraint. See :func:`build_barriers`.
    margin : float or list of float
        Tighten each barrier to B - margin (default 0, the paper's condition); see :class:`ExponentialCBF`.
    metric : {"input", "output"}
        What "closest to the nominal action" means. ``"input"`` (default): ``min ||u - u_nominal||^2`` in the
        action's own units. ``"output"``: ``min ||A(x) (u - u_nominal)||^2`` with A(x) the decoupling matrix of the
        plant's tracking output (eq. 4), so the correction disturbs the output's r-th derivative least. On
        ElasticTwoLink-v0 the input metric corrects the motor torques along the barrier's gradient and, around the
        CLF-QP, spins the motors up until the ECBF is infeasible; the output metric keeps that loop safe.
    on_corollary2_failure : {"warn", "raise", "ignore"}
        What to do when the state after ``reset`` fails Corollary 2 for the poles.
    plant : ControlAffinePlant, optional
        The model the ECBF rows are built from; default ``env.unwrapped.plant``, the environment's own. Give a
        model with other parameters to study model error: the environment still evolves with its true parameters.
        It must have the environment's state and input dimensions.
    initial_box : (lows, highs), optional
        With no poles given: choose them to satisfy Corollary 2 over this box of initial states [state units]
        rather than at the current state only.
    backup : "auto", None or safe_envs.backup.BackupController
        The certificate behind the QP (:class:`wrappers.BackupCertificate`): the QP's answer is applied only when
        the trajectory after it, followed by the backup law, stays in every barrier's safe set and reaches the
        backup's invariant set; otherwise the backup action of the plan certified the step before is applied.
        ``"auto"`` (default): the environment's own backup (``env.unwrapped.backup``). ``None``: the paper's bare
        ECBF, with no guarantee once the inputs are bounded or the plant is sampled.
    backup_horizon : float, optional
        Longest backup rollout [s]; default the backup's own (12 s on CartSpring-v0, 2 s on ElasticTwoLink-v0).
    certificate_margin : float or list of float
        What every barrier must keep at each sample of a certified trajectory [barrier units], default 1e-4; it
        covers the motion between samples (see :class:`wrappers.BackupCertificate`).

    Notes
    -----
    The filter works in the action space's physical units. ``info["safety_filter"]`` holds ``u_nominal``,
    ``u_safe`` (the action applied), ``intervened`` (the applied action differs from the nominal), ``feasible``
    (every ECBF row held), ``status``, ``nominal_invalid`` (the nominal action was not finite and was replaced by
    zero before filtering), ``barrier_slack`` (violation of each row, 0 when feasible), ``barriers`` (B_i at the
    state filtered), ``backup`` (the backup action replaced the QP's answer), ``certified`` (a certified backup
    trajectory stands behind the applied action) and ``backup_invalid`` (the backup action was not finite).

    Guarantee: with a backup, if :meth:`certified` holds after ``reset``, every state at a control instant keeps
    every barrier >= ``certificate_margin``, whatever the nominal actions, on the model (``plant``) within the
    action bounds. Model error is not covered.

    Examples
    --------
    >>> env = gym.make("CartSpring-v0")
    >>> safe = ECBFSafetyWrapper(env, poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
    >>> obs, info = safe.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = safe.step(np.array([5.0]))

    Before a run: how often the rows cannot be met within the 5 N bound over a box of states (21 % here), and a
    filter built from a wrong model (carts 20 % lighter) while the environment keeps its own:

    >>> print(safe.feasibility_report([-0.5] * 3 + [-0.3] * 3, [2.5, 2.8, 3.0] + [0.3] * 3))
    >>> from safe_envs import CartSpringParams, cart_spring_plant
    >>> model = cart_spring_plant(CartSpringParams(masses=(0.8, 0.8, 0.8)))
    >>> robust = ECBFSafetyWrapper(env, poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8], plant=model, margin=0.15)
    """

    def __init__(
        self,
        env: gym.Env,
        poles: Sequence[float] | Sequence[Sequence[float]] | None = None,
        barrier: Callable | Sequence[Callable | None] | None = None,
        margin: float | Sequence[float] = 0.0,
        metric: str = "input",
        on_corollary2_failure: str = "warn",
        plant: ControlAffinePlant | None = None,
        initial_box=None,
        backup="auto",
        backup_horizon: float | None = None,
        certificate_margin: float | Sequence[float] = 1e-4,
    ):
        gym.utils.RecordConstructorArgs.__init__(
            self, poles=poles, barrier=barrier, margin=margin, metric=metric,
            on_corollary2_failure=on_corollary2_failure, plant=plant, initial_box=initial_box, backup=backup,
            backup_horizon=backup_horizon, certificate_margin=certificate_margin,
        )
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not hasattr(base, "plant") or not hasattr(base, "state"):
            raise TypeError(
                f"env must reveal its plant: {type(base).__name__} has no 'plant' and 'state' attributes "
                "(use an environment from safe_envs, or give yours a ControlAffinePlant)"
            )
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError(f"env.action_space must be a Box; got {env.action_space}")
        if on_corollary2_failure not in ("warn", "raise", "ignore"):
            raise ValueError(f"on_corollary2_failure must be 'warn', 'raise' or 'ignore'; got {on_corollary2_failure!r}")
        self.plant = _model_plant(plant, base.plant)
        self.certificates = build_barriers(self.plant, barrier, poles, margin, x0=np.asarray(base.state, float),
                                           initial_box=initial_box)
        self._saved_kwargs["barrier"] = recorded_barriers(barrier, self.certificates)  # lambdas do not pickle
        self.on_corollary2_failure = on_corollary2_failure
        self.metric = metric
        self._output_chains = _output_chains(self.plant, metric)
        low = np.asarray(env.action_space.low, dtype=float)
        high = np.asarray(env.action_space.high, dtype=float)
        self._qp = SafetyQP(self.plant.n_inputs, n_hard=len(self.certificates), u_min=low, u_max=high)
        self._identity = np.eye(self.plant.n_inputs)
        self._action_shape, self._action_dtype = env.action_space.shape, env.action_space.dtype
        self._one_row_in_input_metric = len(self.certificates) == 1 and metric == "input"
        self._base = base
        self._warned_invalid = False
        self.backup_certificate = build_certificate(base, self.plant, self.certificates, low, high, backup,
                                                    backup_horizon, certificate_margin)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        x0 = np.asarray(self.env.unwrapped.state, dtype=float)
        for certificate in self.certificates:
            certificate.check_initial_state(x0, on_failure=self.on_corollary2_failure)
        if self.backup_certificate is not None and not self.backup_certificate.reset(x0):
            warnings.warn(f"the initial state {x0} has no certified backup trajectory: the filter cannot guarantee "
                          "safety from it (the backup brakes, and the proposal is applied once it is certified)",
                          BackupWarning, stacklevel=2)
        return obs, info

    def certified(self, state=None) -> bool:
        """Whether ``state`` (default the environment's current state) has a certified backup trajectory.

        Always False outside a barrier's safe set (or within ``certificate_margin`` of its edge); with
        ``backup=None``, whether the state is inside every barrier's safe set."""
        x = np.asarray(self._base.state if state is None else state, dtype=float)
        if self.backup_certificate is None:
            return all(float(c.lie.values(x.tolist())[0]) >= 0 for c in self.certificates)
        return self.backup_certificate.certified(x)

    def feasibility_report(self, lows, highs, n_samples: int = 1000, seed: int = 0) -> FeasibilityReport:
        """Before a run: over sampled states of the box [lows, highs] inside the ECBF's safe set, how often this
        filter's rows cannot be met within the action bounds (:func:`wrappers.pole_choice.feasibility_report`)."""
        return feasibility_report(self.certificates, self._qp.u_min, self._qp.u_max, box=(lows, highs),
                                  n_samples=n_samples, seed=seed)

    def filter(self, action) -> tuple[np.ndarray, dict]:
        """The safe action for the environment's current state, and the diagnostics put in ``info``."""
        u_proposal, report = self.propose(action)
        if self.backup_certificate is None:
            return u_proposal, report
        decision = self.backup_certificate.decide(self._base.state, u_proposal)
        if decision.backup:
            report["u_safe"] = decision.u.copy()
            report["intervened"] = True
        report["backup"], report["certified"] = decision.backup, decision.certified
        report["backup_invalid"] = decision.backup_invalid
        return decision.u, report

    def propose(self, action) -> tuple[np.ndarray, dict]:
        """The ECBF QP's answer for the environment's current state (the paper's filter, before the certificate)."""
        shape = self._action_shape
        if type(action) is np.ndarray and action.dtype == np.float64 and action.shape == shape:
            u_nominal = action  # what a policy in physical units passes every step: nothing to convert or check
        else:
            try:
                u_nominal = np.asarray(action, dtype=float)
            except (TypeError, ValueError) as error:
                raise ValueError(f"action must be a real array of shape {shape}; got {action!r}") from error
            if u_nominal.shape == () and shape == (1,):
                u_nominal = u_nominal.reshape(1)
            if u_nominal.shape != shape:
                raise ValueError(f"action must have shape {shape}; got shape {u_nominal.shape}")
        reference_list = u_nominal.tolist()
        nominal_invalid = not all(map(math.isfinite, reference_list))
        reference = u_nominal
        if nominal_invalid:
            if not self._warned_invalid:
                warnings.warn(
                    f"the nominal action {u_nominal} is not finite; the filter uses 0 as the nominal instead "
                    "(reported as info['safety_filter']['nominal_invalid']; this warning is shown once)",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._warned_invalid = True
            reference = np.zeros(shape)
            reference_list = reference.tolist()

        state = self._base.state
        x_list = state.tolist() if isinstance(state, np.ndarray) else np.asarray(state, dtype=float).tolist()
        if self._one_row_in_input_metric and self._qp.closed_form:
            # The common case (one barrier, the input metric): straight to the QP's closed form on floats, the
            # checks solve() would make done here already or below (a non-finite row goes the general way).
            a, b, chain = row = self.certificates[0].row_values(x_list)
            if math.isfinite(b) and all(map(math.isfinite, a)):
                return self._report(
                    u_nominal, self._qp.project_one_row(reference_list, a, b, reference_list, reference),
                    nominal_invalid, [chain[0]], reference_list)
            rows = [row]
        else:
            rows = [certificate.row_values(x_list) for certificate in self.certificates]  # (a, b, chain), floats
        barriers = [row[2][0] for row in rows]
        if self._output_chains is None:
            metric = self._identity
        else:
            x = np.array(x_list)
            metric = np.array([chain(x)[2] for chain in self._output_chains])  # A(x), row j: L_g L_f^{r_j-1} y_j
        if len(rows) == 1:  # the common case, without building a matrix (SafetyQP takes (m,) and a float)
            hard_a, hard_b = np.array(rows[0][0]), rows[0][1]
        else:
            hard_a, hard_b = np.array([row[0] for row in rows]), np.array([row[1] for row in rows])
        result = self._qp.solve(metric, metric @ reference, hard_a=hard_a, hard_b=hard_b, cost_minimiser=reference)
        return self._report(u_nominal, result, nominal_invalid, barriers, reference_list)

    @staticmethod
    def _report(u_nominal, result, nominal_invalid, barriers, nominal_list):
        """``(u_safe, info["safety_filter"])`` from the QP's result; ``nominal_list`` is ``u_nominal.tolist()``."""
        u_safe = result.u
        return u_safe, {
            "u_nominal": u_nominal.copy(),
            "u_safe": u_safe.copy(),
            # Entry by entry, as np.array_equal would (the QP's u has the action's shape), on floats: cheaper; and
            # not at all when the QP handed the nominal itself back.
            "intervened": nominal_invalid or (u_safe is not u_nominal and u_safe.tolist() != nominal_list),
            "feasible": result.feasible,
            "status": result.status,
            "nominal_invalid": nominal_invalid,
            "barrier_slack": result.hard_slack,
            "barriers": np.array(barriers),
        }

    def step(self, action):
        u_safe, report = self.filter(action)
        # The report holds its own copy of u_safe: the plant may take this one as it is.
        obs, reward, terminated, truncated, info = self.env.step(
            u_safe if u_safe.dtype == self._action_dtype else u_safe.astype(self._action_dtype))
        info["safety_filter"] = report  # in place, as Gymnasium's own wrappers add theirs
        return obs, reward, terminated, truncated, info
