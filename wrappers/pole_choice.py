"""Choosing ECBF poles and checking them against the action bounds (the paper's Sec. IV-C: the poles depend on the
initial conditions through Corollary 2, and with bounded initial conditions they can be chosen from the bounds).

Two questions before a run:

- **Corollary 2.** Which poles make every output y_i = (d/dt + p_i) y_{i-1}, y_0 = B, i = 1..r_b-1 (eqs. 39-41)
  non-negative at the initial state, or over a box of initial states? :func:`choose_poles` scales a fixed shape,
  poles = -s [1, 1.1, 1.2, ...], and returns the slowest s on a grid that works, with the smallest admissible s
  found by bisection.
- **Bounds.** The ECBF knows nothing of the action bounds: fast poles brake late and hard. Over sampled states of the
  ECBF's safe set (every y_i >= 0, every barrier), in how many is the ECBF QP infeasible within the action box, and
  by how much at worst? :func:`feasibility_report` answers it (and :meth:`ECBFSafetyWrapper.feasibility_report`
  on a wrapper's own rows).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from wrappers.ecbf import ExponentialCBF
from wrappers.qp import SafetyQP

__all__ = ["FeasibilityReport", "PoleChoice", "PoleChoiceError", "box_states", "choose_poles", "feasibility_report",
           "pole_shape"]

DEFAULT_SCALES = tuple(2.0 ** np.arange(11))  # s = 1, 2, 4, ..., 1024 [1/s]
_BISECTION_STEPS = 30


class PoleChoiceError(ValueError):
    """No pole scale in the searched range satisfies Corollary 2 at the given states."""


def pole_shape(relative_degree: int) -> np.ndarray:
    """The shape [1, 1.1, 1.2, ...] that :func:`choose_poles` scales (distinct poles, so ``control.place`` applies)."""
    return 1.0 + 0.1 * np.arange(relative_degree)


def box_states(lows, highs, n_samples: int = 256, seed: int = 0, max_vertices: int = 4096) -> np.ndarray:
    """States of the box [lows, highs]: its vertices (when at most ``max_vertices``), its centre and uniform samples.

    Parameters
    ----------
    lows, highs : array_like, shape (n,)
        The box's corners, in the state's units; ``lows <= highs``, finite.
    n_samples : int
        Uniform samples drawn in the box (seeded by ``seed``).

    Returns
    -------
    ndarray, shape (k, n)
    """
    lows, highs = np.asarray(lows, dtype=float).reshape(-1), np.asarray(highs, dtype=float).reshape(-1)
    if lows.shape != highs.shape or not (np.all(np.isfinite(lows)) and np.all(np.isfinite(highs))):
        raise ValueError(f"lows and highs must be finite vectors of one shape; got {lows.shape} and {highs.shape}")
    if np.any(lows > highs):
        raise ValueError(f"lows must not exceed highs; got {lows} and {highs}")
    states = [(lows + highs) / 2.0]
    if 2 ** lows.size <= max_vertices:
        states += [np.array(v) for v in itertools.product(*zip(lows, highs))]
    rng = np.random.default_rng(seed)
    states += list(rng.uniform(lows, highs, size=(int(n_samples), lows.size)))
    return np.array(states)


def _states_argument(states, box, n_samples, seed) -> np.ndarray:
    if (states is None) == (box is None):
        raise ValueError("give either states (one state or an array of them) or box=(lows, highs), not both")
    if box is not None:
        lows, highs = box
        return box_states(lows, highs, n_samples=n_samples, seed=seed)
    return np.atleast_2d(np.asarray(states, dtype=float))


@dataclass(frozen=True)
class PoleChoice:
    """What :func:`choose_poles` found.

    Attributes
    ----------
    poles : ndarray, shape (r_b,)
        -scale * shape [1/s], the slowest grid poles that satisfy Corollary 2 at every state checked.
    scale : float
        Their scale s [1/s], a grid value.
    smallest_scale : float
        The smallest s (bisected between ``scale`` and the next grid value below it, relative tolerance 1e-9; the
        first grid value when that one already works) at which Corollary 2 still holds: poles -s' shape work for s'
        in [smallest_scale, scale], and on the grid for every value from ``scale`` up to the largest tried
        (``largest_scale``).
    largest_scale : float
        The largest grid scale tried.
    n_states : int
        How many states were checked.
    """

    poles: np.ndarray
    scale: float
    smallest_scale: float
    largest_scale: float
    n_states: int

    def __str__(self) -> str:
        return (f"{np.round(self.poles, 4).tolist()} (scale {self.scale:g}; Corollary 2 holds at the "
                f"{self.n_states} states checked for scales from {self.smallest_scale:.4g})")


def choose_poles(
    certificate_for: Callable[[Sequence[float]], ExponentialCBF],
    relative_degree: int,
    states=None,
    *,
    box=None,
    n_samples: int = 256,
    seed: int = 0,
    scales: Sequence[float] = DEFAULT_SCALES,
    name: str = "barrier",
) -> PoleChoice:
    """The slowest poles -s [1, 1.1, ...] on the grid ``scales`` satisfying Corollary 2 at every given state.

    Parameters
    ----------
    certificate_for : callable
        ``certificate_for(poles)`` builds the :class:`ExponentialCBF` (barrier, margin) for candidate poles.
    relative_degree : int
        r_b, the number of poles.
    states : array_like, shape (n,) or (k, n), optional
        The initial state(s) [state units].
    box : (lows, highs), optional
        Instead of ``states``: a box of initial states, checked at its vertices, centre and ``n_samples`` uniform
        samples (:func:`box_states`).
    scales : sequence of float
        The grid of s [1/s], searched in increasing order (default 1, 2, 4, ..., 1024).

    Returns
    -------
    PoleChoice

    Raises
    ------
    PoleChoiceError
        If no scale in ``scales`` works (a state outside the safe set, B < 0, never does; nor does one whose
        barrier derivatives are too negative for the fastest poles tried).

    Notes
    -----
    Faster poles weight B itself more in every y_i (y_i = p_1 ... p_i B + ... for large p), so for a state with
    B > 0 Corollary 2 holds from some scale on; the slowest such poles brake earliest and most gently, which leaves
    the most room within the action bounds (check with :func:`feasibility_report`).
    """
    checked = _states_argument(states, box, n_samples, seed)
    shape = pole_shape(relative_degree)
    grid = sorted(float(s) for s in scales)
    if not grid or grid[0] <= 0:
        raise ValueError(f"scales must be positive; got {scales!r}")

    def holds(scale: float) -> bool:
        certificate = certificate_for((-scale * shape).tolist())
        return all(not certificate.corollary2_failures(x) for x in checked)

    previous = None
    for scale in grid:
        if holds(scale):
            low, high = (previous, scale) if previous is not None else (scale, scale)
            for _ in range(_BISECTION_STEPS if previous is not None else 0):
                middle = 0.5 * (low + high)
                if holds(middle):
                    high = middle
                else:
                    low = middle
                if high - low <= 1e-9 * high:
                    break
            return PoleChoice(poles=-scale * shape, scale=scale, smallest_scale=high, largest_scale=grid[-1],
                              n_states=len(checked))
        previous = scale
    worst = certificate_for((-grid[-1] * shape).tolist())
    failing = next(x for x in checked if worst.corollary2_failures(x))
    outputs = worst.outputs(failing)
    raise PoleChoiceError(
        f"no poles -s {np.round(shape, 2).tolist()} with s in [{grid[0]:g}, {grid[-1]:g}] satisfy Corollary 2 for "
        f"{name} at all {len(checked)} states: at state {np.round(failing, 4).tolist()} the fastest give y = "
        f"{np.round(outputs, 4).tolist()} (B = {outputs[0]:.4g}{', outside the safe set' if outputs[0] < 0 else ''}); "
        "give poles explicitly, a larger range of scales, or start inside the safe set"
    )


@dataclass(frozen=True)
class FeasibilityReport:
    """How often the ECBF rows can be met within the action bounds, over sampled states of the safe set.

    Attributes
    ----------
    n_sampled : int
        States drawn.
    n_safe : int
        Of them, those where every barrier's Corollary 2 outputs are >= 0 (the set the ECBF keeps invariant).
    n_infeasible : int
        Safe states where no input in the box meets every ECBF row.
    fraction_infeasible : float
        n_infeasible / n_safe (NaN when no sampled state is safe).
    worst_violation : float
        The largest sum of row violations of the least-violating input, in the rows' own units (B^{(r_b)}, for
        CartSpring [m/s^6]).
    worst_state : ndarray or None
        Where it happens.
    """

    n_sampled: int
    n_safe: int
    n_infeasible: int
    fraction_infeasible: float
    worst_violation: float
    worst_state: np.ndarray | None

    def __str__(self) -> str:
        where = "" if self.worst_state is None else f" at {np.round(self.worst_state, 4).tolist()}"
        return (f"ECBF QP infeasible within the bounds at {self.n_infeasible} of {self.n_safe} safe states "
                f"({self.fraction_infeasible:.1%}; {self.n_sampled} sampled); worst violation "
                f"{self.worst_violation:.4g}{where}")


def feasibility_report(
    certificates: Sequence[ExponentialCBF],
    u_min,
    u_max,
    states=None,
    *,
    box=None,
    n_samples: int = 1000,
    seed: int = 0,
) -> FeasibilityReport:
    """Sample states, keep those in the ECBF's safe set and check whether the ECBF QP is feasible in the bounds.

    Parameters
    ----------
    certificates : sequence of ExponentialCBF
        The barriers and their poles.
    u_min, u_max : array_like, shape (m,)
        The action bounds [input units].
    states, box
        The states to check, as for :func:`choose_poles` (a box is sampled, its vertices included).

    Returns
    -------
    FeasibilityReport
    """
    checked = _states_argument(states, box, n_samples, seed)
    plant = certificates[0].plant
    qp = SafetyQP(plant.n_inputs, n_hard=len(certificates), u_min=u_min, u_max=u_max)
    identity = np.eye(plant.n_inputs)
    n_safe = n_infeasible = 0
    worst_violation, worst_state = 0.0, None
    for x in checked:
        if any(certificate.corollary2_failures(x) for certificate in certificates):
            continue
        n_safe += 1
        rows = [certificate.row(x) for certificate in certificates]
        result = qp.solve(identity, np.zeros(plant.n_inputs), hard_a=np.array([row.a for row in rows]),
                          hard_b=np.array([row.b for row in rows]), cost_minimiser=np.zeros(plant.n_inputs))
        if not result.feasible:
            n_infeasible += 1
            violation = float(result.hard_slack.sum())
            if worst_state is None or violation > worst_violation:
                worst_violation, worst_state = violation, x.copy()
    return FeasibilityReport(
        n_sampled=len(checked), n_safe=n_safe, n_infeasible=n_infeasible,
        fraction_infeasible=n_infeasible / n_safe if n_safe else float("nan"),
        worst_violation=worst_violation, worst_state=worst_state,
    )
