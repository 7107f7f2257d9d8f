"""References that respect the limit: what the CLF tracks instead of the constant target, so that the CLF and the
ECBF do not pull apart (the CBF-CLF deadlock; docs/results.md, "Fig. 4").

With a constant target theta_d the paper's CLF pulls the arm straight at theta_d, through the limit, and the ECBF
pushes back: where the two conflict the QP relaxes the CLF, and the run stalls against the limit or spins up. A
reference y_r(t) that itself keeps every barrier above its margin, and that the ECBF's pole placement admits
(:func:`ecbf_admissible`), removes the conflict: tracked, it leaves the ECBF nothing to refuse.

- :class:`RestToRestReference` joins waypoints of the tracking output by smooth moves from rest to rest, with the
  derivatives the RES-CLF needs (up to the output's relative degree).
- :func:`serial_chain_paths` gives a planar serial arm's candidate paths: straight in the joint angles, and each
  link's world angle moved alone while the others hold theirs (so a two-link arm passes the bottom folded).
- :func:`limit_aware_reference` keeps the first candidate path along which every barrier that is a function of the
  joint angles is ECBF-admissible, with each move as short as that allows.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import numpy as np
import sympy

__all__ = ["RestToRestReference", "ReferencePlanningError", "ecbf_admissible", "limit_aware_reference",
           "serial_chain_paths", "smooth_step"]

#: The smooth step s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9 on [0, 1]: s(0) = 0, s(1) = 1,
#: and its first four derivatives vanish at both ends, so a rest-to-rest move has a continuous fourth derivative (the
#: elastic arm's outputs have relative degree 4: the RES-CLF needs y_r up to y_r'''' ).
_SMOOTH_STEP = np.polynomial.Polynomial([0, 0, 0, 0, 0, 126, -420, 540, -315, 70])
#: The move durations tried [s], shortest first.
DEFAULT_DURATIONS = tuple(np.round(np.arange(1.0, 10.001, 0.25), 2))


class ReferencePlanningError(ValueError):
    """No candidate path keeps the barriers ECBF-admissible within the durations tried."""


_SMOOTH_STEP_DERIVATIVES = tuple(_SMOOTH_STEP.deriv(k) for k in range(10))  # built once: a reference is called
# every control period


def smooth_step(tau, order: int = 0) -> np.ndarray:
    """The ``order``-th derivative of :data:`_SMOOTH_STEP` at ``tau`` (clipped to [0, 1]: 0 before, 1 after)."""
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return _SMOOTH_STEP_DERIVATIVES[order](tau) if order < 10 else np.zeros_like(tau)


class RestToRestReference:
    """A reference y_r(t) through ``waypoints`` of the tracking output, resting at each one.

    Parameters
    ----------
    waypoints : array_like, shape (k + 1, p)
        The output at rest at the start of each move and at the end [output units]; the last is usually 0 (the
        target).
    durations : sequence of float, length k
        Each move's duration T_i [s]: y_r = w_i + s((t - t_i) / T_i) (w_(i+1) - w_i) with :func:`smooth_step`.
    order : int
        The highest derivative returned (the outputs' relative degree).

    Calling the reference at time t [s] from its start returns an array of shape (p, order + 1): row j holds
    y_r,j and its time derivatives up to ``order``. After the last move it rests at the last waypoint.
    """

    def __init__(self, waypoints, durations: Sequence[float], order: int = 4):
        self.waypoints = np.atleast_2d(np.asarray(waypoints, dtype=float))
        self.durations = np.asarray(durations, dtype=float).reshape(-1)
        if len(self.waypoints) != len(self.durations) + 1:
            raise ValueError(f"durations must give one duration per move ({len(self.waypoints) - 1}); got "
                             f"{len(self.durations)}")
        if not np.all(np.isfinite(self.waypoints)):
            raise ValueError("waypoints must be finite")
        if not (np.all(np.isfinite(self.durations)) and np.all(self.durations > 0)):
            raise ValueError(f"durations must be positive and finite [s]; got {self.durations.tolist()}")
        if int(order) != order or order < 0:
            raise ValueError(f"order must be a non-negative integer; got {order!r}")
        self.order = int(order)
        self.starts = np.concatenate([[0.0], np.cumsum(self.durations)])

    @property
    def duration(self) -> float:
        """[s] from the start to the rest at the last waypoint."""
        return float(self.starts[-1])

    def __call__(self, t: float) -> np.ndarray:
        p = self.waypoints.shape[1]
        derivatives = np.zeros((p, self.order + 1))
        if t >= self.duration:
            derivatives[:, 0] = self.waypoints[-1]
            return derivatives
        move = max(int(np.searchsorted(self.starts, t, side="right")) - 1, 0)
        length, start = self.durations[move], self.waypoints[move]
        step = self.waypoints[move + 1] - start
        tau = min(max((t - self.starts[move]) / length, 0.0), 1.0)
        derivatives[:, 0] = start + float(_SMOOTH_STEP_DERIVATIVES[0](tau)) * step
        for k in range(1, self.order + 1):
            rate = float(_SMOOTH_STEP_DERIVATIVES[k](tau)) if k < 10 else 0.0
            derivatives[:, k] = rate / length**k * step
        return derivatives


def serial_chain_paths(start, target) -> list[np.ndarray]:
    """Candidate paths of a planar serial arm from the joint angles ``start`` to ``target`` [rad], relative angles
    (link i's world angle is the sum of the first i joint angles).

    The straight path first; then, for each order of the links, paths that move one link's world angle from its
    start to its target while the other links hold theirs. On the two-link arm, moving link 1 first with link 2
    held upright in the world takes the end effector through the bottom folded, at the shoulder's height.

    Returns a list of arrays of shape (k + 1, n): the waypoints in joint angles.
    """
    start, target = np.asarray(start, dtype=float), np.asarray(target, dtype=float)
    n = len(start)
    to_world = np.tril(np.ones((n, n)))  # world angles = to_world @ joint angles
    world_start, world_target = to_world @ start, to_world @ target
    paths = [np.array([start, target])]
    for order in itertools.permutations(range(n)):
        world = world_start.copy()
        waypoints = [start]
        for link in order:
            if world[link] != world_target[link]:  # a link already at its target holds: no move of zero length
                world[link] = world_target[link]
                waypoints.append(np.linalg.solve(to_world, world))
        if len(waypoints) > 2:  # one link moved alone is the straight path again
            paths.append(np.array(waypoints))
    return paths


@functools.lru_cache(maxsize=64)
def _barrier_along_a_move(barrier, coordinates: tuple, order: int):
    """B along a move from a to b at unit duration, and its derivatives in tau up to ``order``, compiled:
    f(a, b, tau) -> (order + 1, len(tau))."""
    a = sympy.symbols(f"_a0:{len(coordinates)}", real=True)
    b = sympy.symbols(f"_b0:{len(coordinates)}", real=True)
    tau = sympy.symbols("_tau", real=True)
    s = sum(float(c) * tau**k for k, c in enumerate(_SMOOTH_STEP.coef))
    along = barrier.subs({q: a_i + s * (b_i - a_i) for q, a_i, b_i in zip(coordinates, a, b)}, simultaneous=True)
    chain = [along]
    for _ in range(order):
        chain.append(sympy.diff(chain[-1], tau))
    return sympy.lambdify((a, b, tau), chain, "numpy")


def _move_derivatives(barrier, coordinates, order: int, start, end, samples: int) -> np.ndarray:
    """B and its derivatives in tau up to ``order`` along a unit-duration move, shape (order + 1, samples)."""
    chain = _barrier_along_a_move(barrier, tuple(coordinates), order)
    tau = np.linspace(0.0, 1.0, samples)
    return np.array([np.broadcast_to(np.asarray(v, dtype=float), tau.shape)
                     for v in chain(tuple(map(float, start)), tuple(map(float, end)), tau)])


def _outputs_at_least(tau_derivatives: np.ndarray, poles: np.ndarray, margin: float, duration: float,
                      slack: float) -> bool:
    """Whether y_0..y_(r_b) >= slack along the move in ``duration`` (see :func:`ecbf_admissible`)."""
    scales = float(duration) ** -np.arange(len(tau_derivatives))  # d^k/dt^k = T^-k d^k/dtau^k
    derivatives = tau_derivatives * scales[:, None]
    derivatives[0] = derivatives[0] - margin
    coefficients = np.array([1.0])  # y_i = sum_k c_k B^(k), lowest derivative first
    for pole in poles:
        if (coefficients @ derivatives[: len(coefficients)]).min() < slack:
            return False
        coefficients = np.concatenate([[0.0], coefficients]) - pole * np.concatenate([coefficients, [0.0]])
    # y_r >= 0 is the ECBF row itself (eq. 38): met by the reference, the row does not bend it.
    return bool((coefficients @ derivatives[: len(coefficients)]).min() >= slack)


def ecbf_admissible(barrier, coordinates, poles, margin: float, start, end, duration: float,
                    samples: int = 801, slack: float = 0.0) -> bool:
    """Whether a move from ``start`` to ``end`` (joint angles [rad]) in ``duration`` [s], tracked exactly, keeps the
    ECBF's outputs y_0 = B - margin, y_i = (d/dt - p_i) y_(i-1), i = 1..r_b (paper eqs. 39-41) at least ``slack``
    throughout.

    y_0..y_(r_b - 1) >= 0 is Corollary 2 along the path and y_(r_b) >= 0 the ECBF row (eq. 38) itself: an
    ECBF-CLF-QP tracking the move meets its CLF and its barrier at once. ``barrier`` is a sympy expression of the
    symbols ``coordinates`` only. Checked on ``samples`` points of the move.
    """
    poles = np.asarray(poles, dtype=float)
    along = _move_derivatives(barrier, coordinates, len(poles), start, end, samples)
    return _outputs_at_least(along, poles, margin, duration, slack)


def limit_aware_reference(plant, start_state, certificates, paths, durations: Sequence[float] = DEFAULT_DURATIONS,
                          order: int = 4, max_speed: float | None = None) -> RestToRestReference:
    """The reference along the first of ``paths`` whose every move is ECBF-admissible for every certificate whose
    barrier is a function of the joint angles, each move in the shortest of ``durations`` that is (and that keeps
    every coordinate's peak speed within ``max_speed``).

    Parameters
    ----------
    plant : ControlAffinePlant
        Its tracking output must be y = x[coordinates] - ``output_target``.
    start_state : ndarray
        The state the reference starts from (at rest: its speeds are not planned for).
    certificates : sequence of wrappers.ExponentialCBF
        The ECBF rows the controller enforces (barrier, poles, margin).
    paths : callable
        ``paths(start, target)`` -> candidate waypoint arrays in the coordinates (:func:`serial_chain_paths`).
    durations : sequence of float
        The move durations tried [s], shortest first.
    order : int
        The highest derivative of the reference (the outputs' relative degree).
    max_speed : float, optional
        The fastest a coordinate may move along the reference [its units per s]: a move of length d takes at
        least max s' d / max_speed = 2.46 d / max_speed. The ECBF's admissibility bounds how fast the reference may
        approach the limit, not how fast the controller can follow it: where the limit leaves room, the shortest
        admissible move may outrun the CLF (:data:`agents.clf_qp.REFERENCE_PLAN_SETTINGS`). None: no bound.

    Raises
    ------
    ReferencePlanningError
        If the output is not of that form, or no path fits.
    """
    x = plant.state_symbols
    output = sympy.Matrix(plant.output)
    coordinates, target = [], []
    for row in output:
        used = [s for s in x if row.has(s)]
        offset = sympy.simplify(used[0] - row) if len(used) == 1 else None
        if offset is None or offset.free_symbols:
            raise ReferencePlanningError("a limit-aware reference needs an output y = x[i] - target per row; "
                                         f"plant {plant.name!r} has {row}")
        coordinates.append(used[0])
        target.append(float(offset))
    indices = [x.index(s) for s in coordinates]
    barriers = [c for c in certificates if c.barrier.free_symbols <= set(coordinates)]
    start = np.asarray(start_state, dtype=float)[indices]
    target = np.array(target)
    if max_speed is not None and not (np.isfinite(max_speed) and max_speed > 0):
        raise ValueError(f"max_speed must be positive and finite; got {max_speed!r}")
    peak_rate = float(_SMOOTH_STEP_DERIVATIVES[1](0.5))  # max s' over the move, at its middle
    for path in paths(start, target):
        chosen = []
        for a, b in zip(path[:-1], path[1:]):
            along = [_move_derivatives(c.barrier, coordinates, len(c.poles), a, b, 801) for c in barriers]
            shortest = 0.0 if max_speed is None else peak_rate * float(np.abs(b - a).max()) / max_speed
            fits = (t for t in durations if t >= shortest and all(
                _outputs_at_least(d, np.asarray(c.poles, dtype=float), c.margin, t, 0.0)
                for d, c in zip(along, barriers)))
            duration = next(fits, None)
            if duration is None:
                break
            chosen.append(duration)
        else:
            return RestToRestReference(path - target, chosen, order=order)
    raise ReferencePlanningError(
        f"no candidate path from {np.round(start, 4).tolist()} to {target.tolist()} keeps the barriers above their "
        f"margins with the ECBF's poles within moves of {min(durations)}-{max(durations)} s: pass reference=None "
        "(the constant target) or faster poles")
