"""How the filter's cost grows: with the number of barriers, with the relative degree, with the number of envs.

- **Barriers** (1 to 8, CartSpring-v0): the environment's own x3 <= 3.15 m, then upper and lower limits on each
  cart's position (relative degree 2, 4 or 6) and a limit either side on cart 1's velocity (relative degree 1).
- **Relative degree** (CartSpring-v0 with ``n_carts`` = 1 to 8: relative degree 2 to 16): the step's cost, and where
  the numbers give way. The gains K_b from pole placement (python-control, as :class:`wrappers.ExponentialCBF`
  computes them) are compared with the exact characteristic-polynomial coefficients (for a chain of integrators
  K_b is the polynomial prod_i (s - p_i) read backwards, computed here in rational arithmetic), as is
  ``np.poly``; along a filtered rollout the ECBF inequality a u >= b is checked at the applied input.
- **Environments** (1 to 1024 CartSpring-v0 copies): N single wrappers stepped in a loop against N bare
  environments in a loop, and any "filter a batch" callable (:func:`batch_filter_cost`) against the loop of single
  filters, for example :class:`wrappers.vector_filter.BatchSafetyFilter` when it is there.

Poles for a barrier of relative degree r are the paper's pattern -1.2 [1, 1.1, ..., 1 + 0.1 (r - 1)] (Sec. IV.A
uses r = 6).
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable

import control
import gymnasium as gym
import numpy as np
import sympy

import safe_envs  # noqa: F401  (registers the environments)
from benchmarks.filter_cost import LONG_HORIZON, paired_step_times, states_by_outcome
from benchmarks.timing import cpu_clock, ratio, summary
from wrappers import ECBFSafetyWrapper
from wrappers.ecbf import chain_of_integrators

__all__ = [
    "EXTRA_BARRIERS",
    "barrier_count_cost",
    "batch_filter_cost",
    "exact_gains",
    "looped_filter",
    "n_envs_cost",
    "relative_degree_cost",
    "scaled_poles",
    "vector_filter_factory",
]

# (description, B(x) as a function of the state vector, relative degree); the limits are a few metres from rest,
# so the pushing policy below reaches some of them. State: x1, x2, x3, v1, v2, v3.
EXTRA_BARRIERS = (
    ("x3 <= 3.15 (the env's own)", None, 6),
    ("x2 <= 3.3", lambda x: 3.3 - x[1], 4),
    ("x1 <= 3.5", lambda x: 3.5 - x[0], 2),
    ("x3 >= -3.15", lambda x: x[2] + 3.15, 6),
    ("x2 >= -3.3", lambda x: x[1] + 3.3, 4),
    ("x1 >= -3.5", lambda x: x[0] + 3.5, 2),
    ("v1 <= 2", lambda x: 2.0 - x[3], 1),
    ("v1 >= -2", lambda x: x[3] + 2.0, 1),
)


def scaled_poles(relative_degree: int) -> list[float]:
    """The paper's CartSpring pole pattern extended to any relative degree: -1.2 (1 + 0.1 k), k = 0..r-1."""
    return (-1.2 * (1.0 + 0.1 * np.arange(relative_degree))).tolist()


def _square_wave(box, period_steps: int):
    """Full force one way for ``period_steps`` steps, then the other way: it pushes into both sides' limits."""
    step = [0]

    def policy():
        sign = 1.0 if (step[0] // period_steps) % 2 == 0 else -1.0
        step[0] += 1
        return sign * box.high

    return policy


def _rollout(wrapped, policy, n_steps: int) -> tuple[np.ndarray, np.ndarray, list, list]:
    """States, nominal actions, filter statuses and applied inputs along a filtered rollout from the default start."""
    wrapped.reset(seed=0)
    base = wrapped.unwrapped
    states, actions, statuses, applied = [], [], [], []
    for _ in range(n_steps):
        states.append(base.state.copy())
        actions.append(policy())
        _, _, _, _, info = wrapped.step(actions[-1])
        statuses.append(info["safety_filter"]["status"])
        applied.append(info["safety_filter"]["u_safe"])
    return np.array(states), np.array(actions), statuses, np.array(applied)


def _overhead_row(wrapped, bare, states, actions, statuses) -> dict:
    times = paired_step_times(wrapped, bare, states, actions)
    stats = {name: summary(samples) for name, samples in times.items()}
    return {
        "bare_median_us": stats["bare"]["median_us"], "overhead_median_us": stats["overhead"]["median_us"],
        "overhead_p99_us": stats["overhead"]["p99_us"], "overhead_vs_bare": ratio(stats["overhead"], stats["bare"]),
        "solved_share": float(np.mean([s != "unconstrained" for s in statuses])), "_overhead": stats["overhead"],
    }


def _relative_to_first(rows: list[dict]) -> list[dict]:
    """Each row's overhead over the first row's (median and p99), then the raw summaries dropped."""
    first = rows[0]["_overhead"]
    for row in rows:
        row["overhead_vs_first"] = ratio(row.pop("_overhead"), first)
    return rows


def barrier_count_cost(counts=range(1, 9), n_steps: int = 2000) -> dict:
    """Filter overhead on CartSpring-v0 with the first k of :data:`EXTRA_BARRIERS`, k in ``counts``.

    States come from a filtered rollout of ``n_steps`` under a square-wave push (+-5 N, 4 s each way). Each row has
    the overhead [us], its ratio to the bare step and to the first count's overhead, and the share of steps where a
    QP was solved.
    """
    rows = []
    for count in counts:
        chosen = EXTRA_BARRIERS[:count]
        barrier = [entry for _, entry, _ in chosen]
        poles = [scaled_poles(degree) for _, _, degree in chosen]
        wrapped = ECBFSafetyWrapper(gym.make("CartSpring-v0", **LONG_HORIZON), poles=poles, barrier=barrier,
                                    on_corollary2_failure="ignore")
        bare = gym.make("CartSpring-v0", **LONG_HORIZON)
        bare.reset(seed=0)
        policy = _square_wave(wrapped.action_space, period_steps=int(round(4.0 / wrapped.unwrapped.dt)))
        states, actions, statuses, _ = _rollout(wrapped, policy, n_steps)
        rows.append({"barriers": count, "added": chosen[-1][0],
                     **_overhead_row(wrapped, bare, states, actions, statuses)})
    return {"rows": _relative_to_first(rows)}


def exact_gains(poles) -> np.ndarray:
    """K_b for the chain of integrators, exactly: the coefficients of prod_i (s - p_i), constant term first.

    The poles are read as the decimal numbers they print as and multiplied out in rational arithmetic, so the only
    rounding is the final conversion to float.
    """
    s = sympy.Symbol("s")
    polynomial = sympy.Poly(sympy.prod([s - sympy.Rational(repr(float(p))) for p in poles]), s)
    coefficients = polynomial.all_coeffs()[1:]  # highest power first, leading 1 dropped
    return np.array([float(c) for c in reversed(coefficients)])


def _relative_error(value: np.ndarray, reference: np.ndarray) -> float:
    return float(np.max(np.abs(value - reference) / np.abs(reference)))


def relative_degree_cost(n_carts_list=range(1, 9), n_steps: int = 3000) -> dict:
    """Cost and accuracy of the filter on CartSpring-v0 chains of ``n_carts`` carts (relative degree 2 n_carts).

    For each chain: the overhead per step [us] (and its ratio to the bare step and to the first chain's), the
    largest relative error of K_b from python-control and from ``np.poly`` against :func:`exact_gains`, the
    closed-loop pole error of the ECBF's K_b (eigenvalues of F_b - G_b K_b against the poles; with the exact
    K_b for comparison, since those eigenvalues are ill-conditioned themselves), and along a
    filtered rollout pushing at full force for ``n_steps`` steps: the worst ECBF residual (a u - b) / (|a| |u| +
    |b|) at the applied input where the QP was solved (negative: the row is violated; a few 1e-16 is rounding),
    the largest |b| (the scale of L_f^r B), the smallest barrier value [m] and the share of infeasible steps.
    """
    rows = []
    for n_carts in n_carts_list:
        env_kwargs = {**LONG_HORIZON, "n_carts": n_carts}
        degree = 2 * n_carts
        poles = scaled_poles(degree)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            wrapped = ECBFSafetyWrapper(gym.make("CartSpring-v0", **env_kwargs), poles=poles,
                                        on_corollary2_failure="ignore")
        certificate = wrapped.certificates[0]
        reference = exact_gains(poles)
        f_b, g_b = chain_of_integrators(degree)
        achieved = np.sort(np.linalg.eigvals(f_b - g_b @ certificate.gains[None, :]).real)
        # The eigenvalues of a companion matrix are themselves ill-conditioned: the exact K's give the floor.
        floor = np.sort(np.linalg.eigvals(f_b - g_b @ reference[None, :]).real)
        bare = gym.make("CartSpring-v0", **env_kwargs)
        bare.reset(seed=0)
        box = wrapped.action_space
        states, actions, statuses, applied = _rollout(wrapped, lambda: box.high.copy(), n_steps)
        residuals, largest_b = [], 0.0
        for state, u, status in zip(states, applied, statuses):
            row = certificate.row(state)
            largest_b = max(largest_b, abs(row.b))
            if status == "solved":
                residuals.append((row.a @ u - row.b) / (np.linalg.norm(row.a) * np.linalg.norm(u) + abs(row.b)))
        barrier_values = [certificate.lie(state)[0][0] for state in states]
        rows.append({
            "n_carts": n_carts, "relative_degree": degree,
            # python-control on its own, and the ECBF's K_b (which falls back to the exact coefficients past 1e-9)
            "place_gain_error": _relative_error(np.ravel(control.place(f_b, g_b, poles)), reference),
            "ecbf_gain_error": _relative_error(certificate.gains, reference),
            "np_poly_gain_error": _relative_error(np.poly(poles)[1:][::-1], reference),
            "pole_error": _relative_error(achieved, np.sort(poles)),
            "pole_error_exact_gains": _relative_error(floor, np.sort(poles)),
            "worst_ecbf_residual": float(min(residuals)) if residuals else float("nan"),
            "largest_b": float(largest_b), "min_barrier": float(min(barrier_values)),
            "infeasible_share": float(np.mean([s == "relaxed" for s in statuses])),
            "warnings": sorted({str(w.message) for w in caught}),
            **_overhead_row(wrapped, bare, states, actions, statuses),
        })
    return {"rows": _relative_to_first(rows)}


def looped_filter(wrappers) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """N single wrappers as one "filter a batch" callable: each put at its state, then its ``filter`` called."""
    bases = [wrapper.unwrapped for wrapper in wrappers]

    def filter_batch(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        safe = np.empty_like(actions)
        for k, (wrapper, base) in enumerate(zip(wrappers, bases)):
            base.state = states[k]
            safe[k] = wrapper.filter(actions[k])[0]
        return safe

    return filter_batch


def batch_filter_cost(filter_batch: Callable[[np.ndarray, np.ndarray], np.ndarray], batches) -> dict:
    """:func:`summary` of the CPU time [s] of ``filter_batch(states, actions)``, one call per batch.

    ``filter_batch`` takes states (N, n) and nominal actions (N, m) and returns the safe actions (N, m): the hook
    for a batched filter, timed the same way as :func:`looped_filter`. ``batches`` is a sequence of
    (states, actions) pairs.
    """
    filter_batch(*batches[0])  # warm-up: first calls compile and set up solvers
    times = []
    for states, actions in batches:
        start = cpu_clock()
        filter_batch(states, actions)
        times.append(cpu_clock() - start)
    return summary(times)


def vector_filter_factory():
    """A factory ``(prototype_env) -> filter a batch`` for :class:`wrappers.vector_filter.BatchSafetyFilter`, or
    None when that module is not importable."""
    try:
        from wrappers.vector_filter import BatchSafetyFilter
    except ImportError:
        return None

    def factory(prototype):
        batch = BatchSafetyFilter(prototype.plant, prototype.action_space, poles=scaled_poles(6))
        return lambda states, actions: batch.filter(states, actions)[0]

    # The vector filter is written alongside this suite: a version that does not fit this call is left out (the
    # column is then missing) rather than failing every benchmark.
    prototype = gym.make("CartSpring-v0").unwrapped
    try:
        factory(prototype)(np.zeros((1, prototype.plant.n_states)), np.zeros((1, prototype.plant.n_inputs)))
    except (AttributeError, TypeError, ValueError):
        return None
    return factory


def n_envs_cost(n_envs_list=(1, 4, 16, 64, 256, 1024), env_steps: int = 4096, min_rounds: int = 5,
                batch_factories: dict | None = None, pool_steps: int = 2000, pool_size: int = 64,
                seed: int = 0) -> dict:
    """Cost per environment of N CartSpring-v0 copies, filtered one by one, as N grows.

    The copies are shallow copies of one unwrapped environment: each has its own state, clock and wrapper (with
    its own QP), and they share the compiled plant, as a vector environment's copies would. Every round starts each
    copy at a state, with a nominal force, where the filter solves a QP (cycled from the ``active`` states of
    :func:`benchmarks.filter_cost.states_by_outcome`); round j gives copy k the pool entry (j N + k) mod P of a pool
    of P = ``pool_size`` states, so that every N sees the same mix of states and only the scaling differs. Each N
    runs ``max(min_rounds, env_steps // N)`` rounds.

    Per N: the CPU time per environment [us] of one round of N filtered steps and of N bare steps (median and p99
    over rounds), their ratio, the loop of single filters alone (:func:`looped_filter`) and, for each entry of
    ``batch_factories`` (name -> factory(prototype env) -> filter a batch; default: the vector filter when it is
    there), that callable's time per environment and its speed-up over the loop.
    """
    if batch_factories is None:
        factory = vector_filter_factory()
        batch_factories = {} if factory is None else {"vector_filter": factory}
    prototype = gym.make("CartSpring-v0", **LONG_HORIZON).unwrapped
    poles = scaled_poles(6)
    pool_states, pool_actions = states_by_outcome(
        ECBFSafetyWrapper(copy.copy(prototype), poles=poles, on_corollary2_failure="ignore"), pool_steps, seed
    )["active"]
    spread = np.linspace(0, len(pool_states) - 1, min(pool_size, len(pool_states))).astype(int)  # along the rollouts
    pool_states, pool_actions = pool_states[spread], pool_actions[spread]
    rows = []
    for n_envs in n_envs_list:
        rounds = max(min_rounds, env_steps // n_envs)
        bare_envs = [copy.copy(prototype) for _ in range(n_envs)]
        wrappers = [ECBFSafetyWrapper(copy.copy(prototype), poles=poles, on_corollary2_failure="ignore")
                    for _ in range(n_envs)]
        batches = []
        for j in range(rounds):
            take = (j * n_envs + np.arange(n_envs)) % len(pool_states)
            batches.append((pool_states[take], pool_actions[take]))
        for k in range(n_envs):
            wrappers[k].reset(seed=seed)
            bare_envs[k].reset(seed=seed)
        stepped = {"wrapped": [], "bare": []}
        for states, actions in batches:
            for name, envs in (("wrapped", wrappers), ("bare", bare_envs)):
                for k, env in enumerate(envs):
                    env.unwrapped.state = states[k].copy()
                    if getattr(env, "backup_certificate", None) is not None:
                        env.backup_certificate.forget_predictions()  # placed by hand, not reached by the plant
                start = cpu_clock()
                for k, env in enumerate(envs):
                    env.step(actions[k])
                stepped[name].append((cpu_clock() - start) / n_envs)
        stats = {name: summary(samples) for name, samples in stepped.items()}
        loop = batch_filter_cost(looped_filter(wrappers), batches)
        row = {
            "n_envs": n_envs, "rounds": rounds,
            "wrapped_per_env_us": stats["wrapped"]["median_us"], "bare_per_env_us": stats["bare"]["median_us"],
            "wrapped_vs_bare": ratio(stats["wrapped"], stats["bare"]),
            "loop_filter_per_env_us": loop["median_us"] / n_envs,
            "_loop": loop,
        }
        for name, make_filter in batch_factories.items():
            batch = batch_filter_cost(make_filter(prototype), batches)
            row[f"{name}_per_env_us"] = batch["median_us"] / n_envs
            row[f"loop_vs_{name}"] = ratio(loop, batch)
        rows.append(row)
    first = rows[0]["_loop"]
    for row in rows:
        loop = row.pop("_loop")
        per_env = {key: loop[key] / row["n_envs"] for key in ("median_us", "p99_us")}
        row["loop_filter_vs_first"] = ratio(per_env, first)
    return {"rows": rows, "batch_columns": sorted(batch_factories)}
