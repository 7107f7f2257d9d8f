"""The ECBF safety filter for vector environments: one call filters the actions of every sub-environment.

At N states x_k with nominal actions u_k the filter solves, for each k, the problem of
:class:`wrappers.ECBFSafetyWrapper`,

    u_safe_k = argmin_u ||u - u_k||^2   s.t.   L_f^{r_b} B(x_k) + L_g L_f^{r_b-1} B(x_k) u >= -K_b eta_b(x_k),
                                              u_min <= u <= u_max,

with the ECBF rows (eqs. 36-38) of all N states evaluated in one call of the compiled Lie derivatives. With one
barrier and the input metric the problem is the Euclidean projection onto a halfspace intersected with a box, which
has an exact solution computed for the whole batch at once (:func:`project_onto_halfspace_box`); several barriers,
or the output metric, are solved state by state with :class:`wrappers.SafetyQP` (piqp).

Two wrappers put the filter in front of a vector environment: :class:`ECBFSafetyVectorWrapper` for Gymnasium's
``SyncVectorEnv`` (``gym.make_vec(..., vectorization_mode="sync")``) and :class:`ECBFSafetyVecEnv` for a
stable-baselines3 ``DummyVecEnv`` (stable-baselines3, the optional ``rl`` extra, is imported on its first use).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.plant import ControlAffinePlant
from wrappers.qp import _ROW_SCALE_FLOOR, SafetyQP
from wrappers.safety_filter import _model_plant, _output_chains, build_barriers

__all__ = [
    "BatchFilterReport",
    "BatchProjection",
    "BatchSafetyFilter",
    "ECBFSafetyVecEnv",
    "ECBFSafetyVectorWrapper",
    "project_onto_halfspace_box",
]

# SafetyQP's thresholds (the row-norm floor imported, this one as SafetyQP._relaxed has it), so that both filters
# take the same decisions at the same state: a least-violating input this close to the normalised row is feasible.
_RELAXED_FEASIBILITY_TOLERANCE = 1e-9


@dataclass(frozen=True)
class BatchProjection:
    """The exact solution of N halfspace-and-box projections (see :func:`project_onto_halfspace_box`).

    Attributes
    ----------
    u : ndarray, shape (N, m)
        The inputs [action units], finite and within the bounds.
    feasible : ndarray of bool, shape (N,)
        Whether the row holds within the bounds.
    status : ndarray of str, shape (N,)
        As :class:`wrappers.QPResult`: ``"unconstrained"`` (the reference already met the row and the bounds: it is
        returned unchanged), ``"solved"`` or ``"relaxed"`` (the row cannot be met within the bounds; least-violating
        input).
    slack : ndarray, shape (N,)
        How much the row is violated by ``u`` (0 when feasible), in the row's own units.
    """

    u: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    slack: np.ndarray


def project_onto_halfspace_box(reference, a, b, u_min, u_max, relaxation_penalty: float = 1e6) -> BatchProjection:
    """Project N references onto {u : a_k . u >= b_k, u_min <= u <= u_max}, exactly and all at once.

    Parameters
    ----------
    reference : ndarray, shape (N, m)
        The points to project (the nominal actions) [action units].
    a : ndarray, shape (N, m)
        One row per problem (an ECBF row L_g L_f^{r_b-1} B(x_k), eq. 38).
    b : ndarray, shape (N,)
        Its bound (-L_f^{r_b} B(x_k) - K_b eta_b(x_k)).
    u_min, u_max : ndarray, shape (m,)
        The bounds (may be infinite).
    relaxation_penalty : float
        rho of :class:`wrappers.SafetyQP`'s relaxed problem, used where the row cannot be met.

    Returns
    -------
    BatchProjection

    Notes
    -----
    The KKT conditions of ``min ||u - reference||^2`` over the intersection give u(lam) = clip(reference + lam a,
    u_min, u_max) with a multiplier lam >= 0 that is 0 when clip(reference) already satisfies the row and otherwise
    solves a . u(lam) = b. The function a . u(lam) is piecewise linear and nondecreasing in lam, with kinks where
    an entry of u(lam) reaches a bound; the segment where it crosses b fixes which entries are at a bound, and on it
    lam is one division. For m = 1 this is clipping to an interval.

    When max over the box of a . u is below b no input satisfies the row. The least-violating input is then the one
    of SafetyQP's relaxed problem, ``min ||u - reference||^2 / 2 + rho' s + s^2`` with a . u + s >= b, s >= 0 (its
    cost scaling, rho' = rho max(1, max_i |reference_i|)): the same search with a . u(lam) + s(lam),
    s(lam) = max(0, (lam - rho') / 2), which adds one kink at lam = rho'. Its answer is the box vertex that
    maximises a . u, except along inputs whose (normalised) row entry is below about max_i |reference_i| / rho',
    which the penalty leaves inside the box; entries with a_i = 0 keep the clipped reference.

    A reference that already satisfies the row and the bounds is returned bit for bit. As in SafetyQP, rows are
    scaled to unit norm first, the normalised bound is clipped to just outside the row's range over the box, and a
    row with (numerically) no input direction is ignored by the projection and reported infeasible when it fails.
    """
    reference = np.asarray(reference, dtype=float)
    a_raw = np.asarray(a, dtype=float)
    b_raw = np.asarray(b, dtype=float)
    u_min = np.broadcast_to(np.asarray(u_min, dtype=float), reference.shape[1:])
    u_max = np.broadcast_to(np.asarray(u_max, dtype=float), reference.shape[1:])

    norms = np.linalg.norm(a_raw, axis=1)
    inert = norms < _ROW_SCALE_FLOOR
    safe_norms = np.where(inert, 1.0, norms)
    a_unit = np.where(inert[:, None], 0.0, a_raw / safe_norms[:, None])
    b_unit = np.where(inert, -1.0, b_raw / safe_norms)
    with np.errstate(invalid="ignore"):  # 0 * inf where a row ignores an unbounded input
        reach_high = np.where(a_unit == 0, 0.0, a_unit * np.where(a_unit > 0, u_max, u_min)).sum(axis=1)
        reach_low = np.where(a_unit == 0, 0.0, a_unit * np.where(a_unit > 0, u_min, u_max)).sum(axis=1)
    # SafetyQP clips the normalised bound to just outside the row's range over the box; the relaxed answer's
    # feasibility is judged against that bound, so it is used here too.
    b_unit = np.clip(b_unit, reach_low - 1.0, reach_high + 1.0)

    in_box = np.all((reference >= u_min) & (reference <= u_max), axis=1)
    unconstrained = in_box & ((a_unit * reference).sum(axis=1) >= b_unit)
    infeasible = reach_high < b_unit
    # A hard row (no slack: infinite penalty) where it can be met, SafetyQP's exact penalty where it cannot.
    penalty = np.where(infeasible, relaxation_penalty * np.maximum(1.0, np.abs(reference).max(axis=1)), np.inf)

    u = np.clip(reference, u_min, u_max)
    needs_multiplier = ~unconstrained & ((a_unit * u).sum(axis=1) < b_unit)
    if np.any(needs_multiplier):
        rows = np.flatnonzero(needs_multiplier)
        u[rows] = _on_row(reference[rows], a_unit[rows], b_unit[rows], u_min, u_max, penalty[rows])
    u[unconstrained] = reference[unconstrained]  # bit for bit, as SafetyQP returns a safe nominal action

    relaxed_feasible = np.maximum(b_unit - (a_unit * u).sum(axis=1), 0.0) <= _RELAXED_FEASIBILITY_TOLERANCE
    feasible = np.where(infeasible, relaxed_feasible, True) & ~(inert & (b_raw > 0))
    status = np.where(unconstrained, "unconstrained", np.where(infeasible & ~relaxed_feasible, "relaxed", "solved"))
    slack = np.maximum(b_raw - (a_raw * u).sum(axis=1), 0.0)
    return BatchProjection(u=u, feasible=feasible, status=status.astype(object), slack=slack)


def _on_row(reference, a, b, u_min, u_max, penalty) -> np.ndarray:
    """u(lam) = clip(reference + lam a) with the lam > 0 at which a . u(lam) + max(0, (lam - penalty) / 2) = b.

    Every problem has a . clip(reference) < b; a row that the box can meet has an infinite penalty (no slack).
    """
    n_batch = reference.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        # Where entry i of reference + lam a meets its lower and upper bound (inf where a_i = 0 or the bound is),
        # and where the slack starts to take up the rest.
        kinks = np.concatenate([(u_min - reference) / a, (u_max - reference) / a, penalty[:, None]], axis=1)
    kinks = np.where(np.isfinite(kinks) & (kinks > 0), kinks, np.inf)
    lams = np.sort(np.concatenate([np.zeros((n_batch, 1)), kinks], axis=1), axis=1)  # (N, 2m + 2)
    with np.errstate(invalid="ignore"):
        at_kinks = np.clip(reference[:, None, :] + lams[:, :, None] * a[:, None, :], u_min, u_max)
        row_at_kinks = np.where(a[:, None, :] == 0, 0.0, a[:, None, :] * at_kinks).sum(axis=2)
        row_at_kinks += np.maximum(0.0, 0.5 * (lams - penalty[:, None]))
    row_at_kinks = np.where(np.isfinite(lams), row_at_kinks, np.inf)
    # The last kink still below b starts the segment that crosses it (kink 0, lam = 0, always is below).
    segment = np.sum(row_at_kinks < b[:, None], axis=1) - 1
    start = np.take_along_axis(lams, segment[:, None], axis=1)[:, 0]
    end = np.take_along_axis(lams, np.minimum(segment + 1, lams.shape[1] - 1)[:, None], axis=1)[:, 0]
    inside = np.where(np.isfinite(end) & (end > start), 0.5 * (start + end), start + 1.0)
    with np.errstate(invalid="ignore"):
        probe = reference + inside[:, None] * a
    free = (a != 0) & (probe > u_min) & (probe < u_max)
    with_slack = inside > penalty
    at_bound = np.where(free, 0.0, np.clip(np.where(a == 0, reference, probe), u_min, u_max))
    # On the segment the free entries (and the slack, past its kink) move with lam and the others stay put:
    # a . u(lam) + s(lam) = b is linear in lam there.
    fixed_part = np.where(free, a * reference, a * at_bound).sum(axis=1) - np.where(with_slack, 0.5 * penalty, 0.0)
    gain = np.where(free, a * a, 0.0).sum(axis=1) + np.where(with_slack, 0.5, 0.0)
    # No gain is left only past every kink of a row that the box meets exactly at its best vertex (up to
    # rounding): the answer is that vertex.
    lam = np.where(gain > 0, (b - fixed_part) / np.where(gain > 0, gain, 1.0), 0.0)
    return np.clip(np.where(free, reference + lam[:, None] * a, at_bound), u_min, u_max)


@dataclass(frozen=True)
class BatchFilterReport:
    """The diagnostics of one batched filter call: per environment, what ``info["safety_filter"]`` of
    :class:`wrappers.ECBFSafetyWrapper` holds, stacked along the first axis.

    Attributes
    ----------
    u_nominal, u_safe : ndarray, shape (N, m)
        The actions asked for and applied [action units].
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
    """

    u_nominal: np.ndarray
    u_safe: np.ndarray
    intervened: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    nominal_invalid: np.ndarray
    barrier_slack: np.ndarray
    barriers: np.ndarray

    def for_env(self, index: int) -> dict:
        """Environment ``index``'s entry, the same dict (types included) as the single wrapper's
        ``info["safety_filter"]``."""
        return {
            "u_nominal": self.u_nominal[index].copy(),
            "u_safe": self.u_safe[index].copy(),
            "intervened": bool(self.intervened[index]),
            "feasible": bool(self.feasible[index]),
            "status": str(self.status[index]),
            "nominal_invalid": bool(self.nominal_invalid[index]),
            "barrier_slack": self.barrier_slack[index].copy(),
            "barriers": self.barriers[index].copy(),
        }

    def vector_info(self) -> dict:
        """Gymnasium's vector form: each field an array over environments with its ``"_<field>"`` mask (all
        True: every environment is filtered at every step), as ``VectorEnv._add_info`` builds it."""
        info = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            info[field.name] = value.copy()
            info[f"_{field.name}"] = np.ones(len(value), dtype=bool)
        return info


class BatchSafetyFilter:
    """The ECBF filter of :class:`wrappers.ECBFSafetyWrapper` for N states at once.

    Parameters
    ----------
    plant : ControlAffinePlant
        The model the ECBF rows are built from.
    action_space : gymnasium.spaces.Box
        One environment's action space: its bounds [action units] enter the QP.
    poles, barrier, margin, metric
        As for :class:`wrappers.ECBFSafetyWrapper` (see :func:`wrappers.build_barriers`).
    x0 : ndarray, shape (n,), optional
        The state default poles must satisfy Corollary 2 at (when ``poles`` is omitted).
    initial_box : (lows, highs), optional
        With no poles given: the box of initial states [state units] they must satisfy Corollary 2 over instead.

    Notes
    -----
    With one barrier and ``metric="input"`` every problem is solved by :func:`project_onto_halfspace_box`; else each
    state's QP goes to one :class:`wrappers.SafetyQP`, as in the single wrapper. Either way u_safe agrees with the
    single wrapper's at the same state and nominal action, with the same flags: to about 1e-9 of the action bounds,
    and to about 1e-6 of them where the row cannot be met (piqp's relaxed answer is not polished; the closed form
    solves that problem exactly).
    """

    def __init__(
        self,
        plant,
        action_space: gym.spaces.Box,
        poles=None,
        barrier=None,
        margin=0.0,
        metric: str = "input",
        x0: np.ndarray | None = None,
        initial_box=None,
    ):
        if not isinstance(action_space, gym.spaces.Box):
            raise TypeError(f"action_space must be a Box; got {action_space}")
        self.plant = plant
        self.action_shape = (plant.n_inputs,)
        if action_space.shape != self.action_shape:
            raise ValueError(f"action_space must have shape {self.action_shape}, one entry per plant input; got "
                             f"{action_space.shape}")
        self.certificates = build_barriers(plant, barrier, poles, margin, x0=x0, initial_box=initial_box)
        self.metric = metric
        self._output_chains = _output_chains(plant, metric)
        self.u_min = np.asarray(action_space.low, dtype=float).reshape(self.action_shape)
        self.u_max = np.asarray(action_space.high, dtype=float).reshape(self.action_shape)
        self._qp = SafetyQP(plant.n_inputs, n_hard=len(self.certificates), u_min=self.u_min, u_max=self.u_max)
        self._warned_invalid = False

    @property
    def closed_form(self) -> bool:
        """Whether the batch is solved exactly in closed form (one barrier, input metric) rather than by piqp."""
        return len(self.certificates) == 1 and self._output_chains is None

    def filter(self, states, actions) -> tuple[np.ndarray, BatchFilterReport]:
        """The safe actions at ``states`` (shape (N, n)) for the nominal ``actions`` (shape (N, m)) [action units].

        Returns u_safe, shape (N, m), and the diagnostics.

        Raises
        ------
        ValueError
            If ``states`` does not have shape (N, n) or ``actions`` shape (N, m) (a flat (N,) is accepted when
            m = 1).
        FloatingPointError
            If an ECBF row is not finite at some state (the environments are named).
        """
        states = np.asarray(states, dtype=float)
        if states.ndim != 2 or states.shape[1] != self.plant.n_states:
            raise ValueError(f"states must have shape (N, {self.plant.n_states}), one state per row; got shape "
                             f"{states.shape}")
        n_batch = states.shape[0]
        u_nominal = self._validated_actions(actions, n_batch)
        nominal_invalid = ~np.all(np.isfinite(u_nominal), axis=1)
        reference = u_nominal
        if np.any(nominal_invalid):
            if not self._warned_invalid:
                warnings.warn(
                    f"the nominal actions of environments {np.flatnonzero(nominal_invalid).tolist()} are not finite; "
                    "the filter uses 0 as their nominal instead (reported as info['safety_filter']['nominal_invalid']; "
                    "this warning is shown once)",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._warned_invalid = True
            reference = np.where(nominal_invalid[:, None], 0.0, u_nominal)

        rows = [certificate.rows(states) for certificate in self.certificates]
        a = np.stack([row.a for row in rows], axis=1)  # (N, n_barriers, m)
        b = np.stack([row.b for row in rows], axis=1)  # (N, n_barriers)
        broken = ~(np.all(np.isfinite(a), axis=(1, 2)) & np.all(np.isfinite(b), axis=1))
        if np.any(broken):
            raise FloatingPointError(
                f"the ECBF rows are not finite at the states of environments {np.flatnonzero(broken).tolist()}"
            )
        if self.closed_form:
            solution = project_onto_halfspace_box(reference, a[:, 0], b[:, 0], self.u_min, self.u_max,
                                                  relaxation_penalty=self._qp.relaxation_penalty)
            u_safe, feasible, status, slack = solution.u, solution.feasible, solution.status, solution.slack[:, None]
        else:
            u_safe, feasible, status, slack = self._solve_each(states, reference, a, b)
        return u_safe, BatchFilterReport(
            u_nominal=u_nominal.copy(),
            u_safe=u_safe.copy(),
            intervened=nominal_invalid | np.any(u_safe != u_nominal, axis=1),
            feasible=np.asarray(feasible, dtype=bool),
            status=np.asarray(status, dtype=object),
            nominal_invalid=nominal_invalid,
            barrier_slack=slack,
            barriers=np.stack([row.eta[:, 0] for row in rows], axis=1),
        )

    def _solve_each(self, states, reference, a, b):
        """State by state with piqp: several barriers, or the output metric."""
        n_batch = states.shape[0]
        if self._output_chains is None:
            metrics = np.broadcast_to(np.eye(self.plant.n_inputs), (n_batch, self.plant.n_inputs, self.plant.n_inputs))
        else:
            # A(x_k), row j: L_g L_f^{r_j-1} y_j (eq. 4), for all states in one call per output.
            metrics = np.stack([chain.evaluate_batch(states)[2] for chain in self._output_chains], axis=1)
        u_safe = np.empty_like(reference)
        feasible = np.empty(n_batch, dtype=bool)
        status = np.empty(n_batch, dtype=object)
        slack = np.empty(b.shape)
        for k in range(n_batch):
            result = self._qp.solve(metrics[k], metrics[k] @ reference[k], hard_a=a[k], hard_b=b[k],
                                    cost_minimiser=reference[k])
            u_safe[k], feasible[k], status[k], slack[k] = result.u, result.feasible, result.status, result.hard_slack
        return u_safe, feasible, status, slack

    def _validated_actions(self, actions, n_batch: int) -> np.ndarray:
        expected = (n_batch, *self.action_shape)
        try:
            u = np.asarray(actions, dtype=float)
        except (TypeError, ValueError) as error:
            raise ValueError(f"actions must be a real array of shape {expected}; got {actions!r}") from error
        if u.shape == (n_batch,) and self.action_shape == (1,):
            u = u.reshape(expected)
        if u.shape != expected:
            raise ValueError(f"actions must have shape {expected}, one row per environment; got shape {u.shape}")
        return u

    def check_initial_states(self, states, on_failure: str) -> None:
        """Check Corollary 2 at each state (rows of ``states``) for every barrier; see
        :meth:`wrappers.ExponentialCBF.check_initial_state`."""
        for x0 in np.asarray(states, dtype=float):
            for certificate in self.certificates:
                certificate.check_initial_state(x0, on_failure=on_failure)


def _filter_over(envs, action_space, owner: str, poles, barrier, margin, metric, plant, initial_box):
    """The unwrapped sub-environments, and the batched filter built on ``plant`` or, by default, on their plant
    (checked to be one), with default poles chosen at the first sub-environment's state as the single wrapper
    chooses them at its own."""
    bases = [env.unwrapped for env in envs]
    for base in bases:
        if not hasattr(base, "plant") or not hasattr(base, "state"):
            raise TypeError(
                f"{owner} needs environments that reveal their plant: {type(base).__name__} has no 'plant' and "
                "'state' attributes (use an environment from safe_envs, or give yours a ControlAffinePlant)"
            )
    env_plant = bases[0].plant
    for index, base in enumerate(bases[1:], start=1):
        other = base.plant
        # A model given explicitly may stand for sub-environments that differ (randomised parameters, say).
        if plant is None and other is not env_plant and not (
            other.state_symbols == env_plant.state_symbols
            and other.drift == env_plant.drift
            and other.input_matrix == env_plant.input_matrix
            and other.barrier == env_plant.barrier
        ):
            raise ValueError(f"{owner} filters all sub-environments with one model: sub-environment {index} has a "
                             f"different plant from sub-environment 0 ({other.name!r} vs {env_plant.name!r}); "
                             "give the model to filter with as plant=")
    batch_filter = BatchSafetyFilter(_model_plant(plant, env_plant), action_space, poles=poles, barrier=barrier,
                                     margin=margin, metric=metric, x0=np.asarray(bases[0].state, dtype=float),
                                     initial_box=initial_box)
    return bases, batch_filter


def _stacked_states(bases) -> np.ndarray:
    return np.array([base.state for base in bases], dtype=float)


def _validated_on_failure(on_corollary2_failure: str) -> str:
    if on_corollary2_failure not in ("warn", "raise", "ignore"):
        raise ValueError(f"on_corollary2_failure must be 'warn', 'raise' or 'ignore'; got {on_corollary2_failure!r}")
    return on_corollary2_failure


class ECBFSafetyVectorWrapper(gym.vector.VectorWrapper, gym.utils.RecordConstructorArgs):
    """Filter the actions of every sub-environment of a Gymnasium ``SyncVectorEnv`` through the ECBF QP.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        From ``gym.make_vec(id, num_envs, vectorization_mode="sync")`` (possibly wrapped), over environments whose
        ``unwrapped`` has ``plant`` and ``state`` (those of :mod:`safe_envs`), all with the same plant.
    poles, barrier, margin, metric, on_corollary2_failure, plant, initial_box
        As for :class:`wrappers.ECBFSafetyWrapper`; ``plant`` (default: the sub-environments' own, which must then be
        one) is the model every sub-environment is filtered with.

    Notes
    -----
    ``info["safety_filter"]`` holds the single wrapper's fields (``u_nominal``, ``u_safe``, ``intervened``,
    ``feasible``, ``status``, ``nominal_invalid``, ``barrier_slack``, ``barriers``) as arrays over the sub-
    environments, each with its ``"_<field>"`` mask, and ``info["_safety_filter"]`` marks every environment: the
    layout Gymnasium gives dict-valued infos. Corollary 2 is checked after ``reset`` and after each autoreset.
    With the default autoreset mode (next step) the step that resets a sub-environment ignores its action; the
    filter still reports on it, at the state before the reset.

    Only ``SyncVectorEnv`` is supported: the sub-environments of an ``AsyncVectorEnv`` live in other processes and
    their plant (compiled with ``sympy.lambdify``) cannot be pickled back.

    Examples
    --------
    >>> envs = gym.make_vec("CartSpring-v0", num_envs=8, vectorization_mode="sync")
    >>> safe = ECBFSafetyVectorWrapper(envs, poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
    >>> obs, info = safe.reset(seed=0)
    >>> obs, rewards, terminations, truncations, info = safe.step(safe.action_space.sample())
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        poles: Sequence[float] | Sequence[Sequence[float]] | None = None,
        barrier: Callable | Sequence[Callable | None] | None = None,
        margin: float | Sequence[float] = 0.0,
        metric: str = "input",
        on_corollary2_failure: str = "warn",
        plant: ControlAffinePlant | None = None,
        initial_box=None,
    ):
        gym.utils.RecordConstructorArgs.__init__(
            self, poles=poles, barrier=barrier, margin=margin, metric=metric,
            on_corollary2_failure=on_corollary2_failure, plant=plant, initial_box=initial_box,
        )
        gym.vector.VectorWrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, gym.vector.SyncVectorEnv):
            raise TypeError(
                "ECBFSafetyVectorWrapper supports gymnasium.vector.SyncVectorEnv only (gym.make_vec(..., "
                f"vectorization_mode='sync')); got {type(base).__name__}: the sub-environments of an AsyncVectorEnv "
                "live in other processes and their plant, compiled with sympy.lambdify, cannot be pickled back"
            )
        self.on_corollary2_failure = _validated_on_failure(on_corollary2_failure)
        self._bases, self.batch_filter = _filter_over(base.envs, env.single_action_space, "ECBFSafetyVectorWrapper",
                                                      poles, barrier, margin, metric, plant, initial_box)
        self._reset_next_step = np.zeros(self.num_envs, dtype=bool)

    @property
    def certificates(self) -> list:
        """The ECBFs, one per barrier (shared by all sub-environments)."""
        return self.batch_filter.certificates

    def states(self) -> np.ndarray:
        """The true states of the sub-environments, shape (num_envs, n) [state units]."""
        return _stacked_states(self._bases)

    def filter(self, actions) -> tuple[np.ndarray, BatchFilterReport]:
        """The safe actions for the sub-environments' current states, and the diagnostics."""
        return self.batch_filter.filter(self.states(), actions)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._reset_next_step[:] = False
        self.batch_filter.check_initial_states(self.states(), self.on_corollary2_failure)
        return obs, info

    def step(self, actions):
        u_safe, report = self.filter(actions)
        obs, rewards, terminations, truncations, info = self.env.step(
            u_safe.astype(self.single_action_space.dtype)
        )
        mode = self.env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        just_reset = np.zeros(self.num_envs, dtype=bool)
        if mode == gym.vector.AutoresetMode.NEXT_STEP:
            just_reset, self._reset_next_step = self._reset_next_step, np.logical_or(terminations, truncations)
        elif mode == gym.vector.AutoresetMode.SAME_STEP:
            just_reset = np.logical_or(terminations, truncations)
        if np.any(just_reset):
            self.batch_filter.check_initial_states(self.states()[just_reset], self.on_corollary2_failure)
        info = dict(info)
        info["safety_filter"] = report.vector_info()
        info["_safety_filter"] = np.ones(self.num_envs, dtype=bool)
        return obs, rewards, terminations, truncations, info


def __getattr__(name: str):
    # stable-baselines3, and torch behind it, take seconds to import: its wrapper is built on first use only, so
    # that importing wrappers stays fast and does not need the optional extra.
    if name == "ECBFSafetyVecEnv":
        globals()[name] = _sb3_vec_env_class()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _sb3_vec_env_class():
    """``ECBFSafetyVecEnv``, or a placeholder that names the extra to install when stable-baselines3 is missing."""
    try:
        from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper
    except ImportError:  # stable-baselines3 is the optional "rl" extra

        class ECBFSafetyVecEnv:
            """Placeholder: the stable-baselines3 vector wrapper needs the optional ``rl`` extra."""

            def __init__(self, *args, **kwargs):
                raise ImportError(
                    "ECBFSafetyVecEnv needs stable-baselines3: pip install 'ecbf-safe-control[rl]' "
                    "(or pip install stable-baselines3)"
                )

        return ECBFSafetyVecEnv

    class ECBFSafetyVecEnv(VecEnvWrapper):
        """Filter the actions of every environment of a stable-baselines3 ``DummyVecEnv`` through the ECBF QP.

        Parameters
        ----------
        venv : stable_baselines3.common.vec_env.VecEnv
            A ``DummyVecEnv`` (possibly wrapped, for example by ``VecMonitor``) over environments whose
            ``unwrapped`` has ``plant`` and ``state``, all with the same plant.
        poles, barrier, margin, metric, on_corollary2_failure, plant, initial_box
            As for :class:`wrappers.ECBFSafetyVectorWrapper`.

        Notes
        -----
        Each environment's info dict gets ``"safety_filter"``, the single wrapper's dict. The actions are filtered
        in ``step_async`` (the filter must see them before the environments do) and the diagnostics added in
        ``step_wait``. Corollary 2 is checked after ``reset`` and at each automatic reset. A ``SubprocVecEnv`` is not
        supported: its environments' plants cannot be pickled back from the worker processes.

        Examples
        --------
        >>> from stable_baselines3.common.env_util import make_vec_env
        >>> poles = [-1.2, -1.32, -1.44, -1.56, -1.68, -1.8]
        >>> venv = ECBFSafetyVecEnv(make_vec_env("CartSpring-v0", n_envs=4), poles=poles)
        """

        def __init__(
            self,
            venv,
            poles: Sequence[float] | Sequence[Sequence[float]] | None = None,
            barrier: Callable | Sequence[Callable | None] | None = None,
            margin: float | Sequence[float] = 0.0,
            metric: str = "input",
            on_corollary2_failure: str = "warn",
            plant: ControlAffinePlant | None = None,
            initial_box=None,
        ):
            super().__init__(venv)
            base = venv.unwrapped
            if not isinstance(base, DummyVecEnv):
                raise TypeError(
                    "ECBFSafetyVecEnv supports stable_baselines3 DummyVecEnv only; got "
                    f"{type(base).__name__}: the environments of a SubprocVecEnv live in other processes and their "
                    "plant, compiled with sympy.lambdify, cannot be pickled back"
                )
            self.on_corollary2_failure = _validated_on_failure(on_corollary2_failure)
            self._bases, self.batch_filter = _filter_over(base.envs, venv.action_space, "ECBFSafetyVecEnv", poles,
                                                          barrier, margin, metric, plant, initial_box)
            self._report: BatchFilterReport | None = None

        def states(self) -> np.ndarray:
            """The true states of the environments, shape (num_envs, n) [state units]."""
            return _stacked_states(self._bases)

        def reset(self):
            obs = self.venv.reset()
            self.batch_filter.check_initial_states(self.states(), self.on_corollary2_failure)
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            u_safe, self._report = self.batch_filter.filter(self.states(), actions)
            self.venv.step_async(u_safe.astype(self.action_space.dtype))

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            for index, info in enumerate(infos):
                info["safety_filter"] = self._report.for_env(index)
            if np.any(dones):  # DummyVecEnv has reset these already
                self.batch_filter.check_initial_states(self.states()[np.asarray(dones, dtype=bool)],
                                                       self.on_corollary2_failure)
            return obs, rewards, dones, infos

    ECBFSafetyVecEnv.__qualname__ = "ECBFSafetyVecEnv"  # built in a function, named as if at module level
    return ECBFSafetyVecEnv
