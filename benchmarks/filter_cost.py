"""Filter cost per step: the wrapper's overhead against a plain cvxpy formulation of the same QP and against piqp.

The overhead is ``ECBFSafetyWrapper.step`` minus the bare ``env.step`` it calls, both on ``gym.make`` environments
at the same state with the same (filtered) input, sampled in pairs. It is compared with

- **cvxpy**, what most CBF code does: the same compiled Lie derivatives give the row ``a u >= b``, then a
  ``cp.Problem(min ||u - u_nominal||^2, a u >= b, bounds)`` with ``cp.Parameter`` for a, b and u_nominal, solved
  by cvxpy's default solver;
- **the piqp floor**: piqp's own update and solve of the same QP (set up once, the row normalised as the wrapper
  does, the wrapper's tolerances), without the rows' evaluation or any checks. It calls piqp directly, outside
  ``wrappers.qp``, because measuring that module against the bare solver is the point.

States come from filtered rollouts and are grouped by what the filter had to do there: ``passes`` (the nominal
input already satisfies the ECBF row: no QP is solved), ``active`` (one QP solved with the row active) and
``infeasible`` (no input in the box meets the row: the wrapper solves its relaxed second QP).
"""

from __future__ import annotations

import collections
import contextlib
import os
import sys
import warnings

import gymnasium as gym
import numpy as np
import piqp

import safe_envs  # noqa: F401  (registers the environments)
from benchmarks.timing import cpu_clock, ratio, summary
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyWrapper

__all__ = [
    "PAPER_POLES", "CvxpyFilter", "PiqpFloor", "filter_cost", "make_pair", "paired_step_times", "silenced_stdout",
    "states_by_outcome",
]

PAPER_POLES = {
    "CartSpring-v0": list(CART_SPRING_POLES),  # Sec. IV.A
    "ElasticTwoLink-v0": list(ELASTIC_TWO_LINK_POLES),  # Sec. IV.B
}
OUTCOMES = {"passes": ("unconstrained",), "active": ("solved",), "infeasible": ("relaxed",)}
# Unbounded episodes: the benchmarks set states directly and step far beyond one horizon.
LONG_HORIZON = {"horizon": 1e6}


def make_pair(env_id: str, barrier=None, poles=None, **env_kwargs):
    """A filtered environment and a bare one of the same kind, both from ``gym.make``."""
    kwargs = {**LONG_HORIZON, **env_kwargs}
    poles = PAPER_POLES[env_id] if poles is None else poles
    # The QP filter alone (backup=None): its cost against cvxpy and piqp; the certificate's is
    # benchmarks.certificate_cost.
    wrapped = ECBFSafetyWrapper(gym.make(env_id, **kwargs), poles=poles, barrier=barrier,
                                on_corollary2_failure="ignore", backup=None)
    bare = gym.make(env_id, **kwargs)
    wrapped.reset(seed=0)
    bare.reset(seed=0)
    return wrapped, bare


def states_by_outcome(wrapped, n_steps: int, seed: int = 0) -> dict:
    """States and nominal actions from filtered rollouts, grouped by the filter's outcome there.

    Three rollouts of ``n_steps`` each from the default start: the largest action held (pushing into the barrier),
    uniform random actions over the box, and uniform random actions over a tenth of it. Returns
    ``{outcome: (states (k, n), actions (k, m))}`` for the outcomes in :data:`OUTCOMES` that occurred.
    """
    rng = np.random.default_rng(seed)
    box = wrapped.action_space
    policies = [lambda: box.high.copy(), lambda: rng.uniform(box.low, box.high),
                lambda: 0.1 * rng.uniform(box.low, box.high)]
    found = {outcome: ([], []) for outcome in OUTCOMES}
    base = wrapped.unwrapped
    for policy in policies:
        wrapped.reset(seed=seed)
        for _ in range(n_steps):
            state, action = base.state.copy(), policy()
            _, _, _, _, info = wrapped.step(action)
            status = info["safety_filter"]["status"]
            for outcome, statuses in OUTCOMES.items():
                if status in statuses:
                    found[outcome][0].append(state)
                    found[outcome][1].append(action)
    return {outcome: (np.array(states), np.array(actions)) for outcome, (states, actions) in found.items() if states}


def paired_step_times(wrapped, bare, states, actions, extra=None) -> dict:
    """Per-sample CPU times [s] of the filtered step and the bare step from the same states.

    For each (state, nominal action): put both environments at the state, time ``wrapped.step(action)``, then
    ``bare.step`` with the input the filter applied. ``extra`` maps names to callables ``(state, action) -> None``
    (the baselines), each timed at the same samples in a pass of its own: interleaved sample by sample, cvxpy's
    large working set would evict the wrapper's from the caches and slow both. Returns arrays under ``"wrapped"``,
    ``"bare"``, ``"overhead"`` (their difference) and each extra name.
    """
    extra = extra or {}
    times = {name: np.empty(len(states)) for name in ("wrapped", "bare", *extra)}
    wrapped_base, bare_base = wrapped.unwrapped, bare.unwrapped
    certificate = getattr(wrapped, "backup_certificate", None)
    for i, (state, action) in enumerate(zip(states, actions)):
        wrapped_base.state = state.copy()
        if certificate is not None:
            certificate.forget_predictions()  # placed here by hand: not a state the plant reached
        start = cpu_clock()
        _, _, _, _, info = wrapped.step(action)
        times["wrapped"][i] = cpu_clock() - start
        applied = info["safety_filter"]["u_safe"]
        bare_base.state = state.copy()
        start = cpu_clock()
        bare.step(applied)
        times["bare"][i] = cpu_clock() - start
    for name, call in extra.items():
        for i, (state, action) in enumerate(zip(states, actions)):
            start = cpu_clock()
            call(state, action)
            times[name][i] = cpu_clock() - start
    times["overhead"] = times["wrapped"] - times["bare"]
    return times


class CvxpyFilter:
    """The same filter the straightforward way: the certificate's row, then a parametrised cvxpy problem."""

    def __init__(self, wrapped):
        import cvxpy as cp

        self.certificates = wrapped.certificates
        m = wrapped.action_space.shape[0]
        self.u = cp.Variable(m)
        self.a = cp.Parameter((len(self.certificates), m))
        self.b = cp.Parameter(len(self.certificates))
        self.u_nominal = cp.Parameter(m)
        low, high = wrapped.action_space.low, wrapped.action_space.high
        self.statuses = collections.Counter()
        self.problem = cp.Problem(cp.Minimize(cp.sum_squares(self.u - self.u_nominal)),
                                  [self.a @ self.u >= self.b, self.u >= low, self.u <= high])

    def __call__(self, state: np.ndarray, action: np.ndarray) -> np.ndarray | None:
        """The filtered input at ``state`` [action units]; None when cvxpy reports no solution."""
        rows = [certificate.row(state) for certificate in self.certificates]
        self.a.value = np.array([row.a for row in rows])
        self.b.value = np.array([row.b for row in rows])
        self.u_nominal.value = np.asarray(action, dtype=float)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # infeasible states: cvxpy warns; the wrapper relaxes instead
            self.problem.solve()
        self.statuses[self.problem.status] += 1
        return self.u.value


class PiqpFloor:
    """piqp alone on the same QP: ``min ||u - u_nominal||^2 s.t. a u >= b, bounds``, set up once.

    Takes the normalised row prepared outside the timing (``prepare``), so a call is one ``update`` and one
    ``solve``: the least any piqp-based filter can spend.
    """

    def __init__(self, wrapped):
        self.certificates = wrapped.certificates
        self.m = wrapped.action_space.shape[0]
        self.low = np.asarray(wrapped.action_space.low, dtype=float)
        self.high = np.asarray(wrapped.action_space.high, dtype=float)
        self.solver = piqp.DenseSolver()
        self.solver.settings.eps_abs = 1e-10  # the wrapper's tolerances (wrappers/qp.py)
        self.solver.settings.eps_rel = 1e-10
        self.solver.settings.max_iter = 200
        n_rows = len(self.certificates)
        self.solver.setup(P=np.asfortranarray(2.0 * np.eye(self.m)), c=np.zeros(self.m),
                          G=np.asfortranarray(np.zeros((n_rows, self.m))), h_u=np.zeros(n_rows),
                          x_l=self.low, x_u=self.high)
        self._prepared = {}

    def prepare(self, states, actions) -> None:
        """Evaluate and normalise the rows at each sample, outside the timing."""
        for state, action in zip(states, actions):
            rows = [certificate.row(state) for certificate in self.certificates]
            a = np.array([row.a for row in rows])
            b = np.array([row.b for row in rows])
            norms = np.maximum(np.linalg.norm(a, axis=1), 1e-12)
            self._prepared[state.tobytes() + np.asarray(action).tobytes()] = (
                -2.0 * np.asarray(action, dtype=float), np.asfortranarray(-a / norms[:, None]), -b / norms)

    def __call__(self, state: np.ndarray, action: np.ndarray) -> int:
        c, g, h_u = self._prepared[state.tobytes() + np.asarray(action).tobytes()]
        self.solver.update(c=c, G=g, h_u=h_u)
        return self.solver.solve()


@contextlib.contextmanager
def silenced_stdout():
    """Send the process's standard output (file descriptor 1, where C libraries print) to /dev/null."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def filter_cost(env_ids=("CartSpring-v0", "ElasticTwoLink-v0"), n_samples: int = 500, rollout_steps: int = 2000,
                seed: int = 0) -> dict:
    """Section 1: the wrapper's per-step overhead against cvxpy and the piqp floor, per environment and outcome.

    Returns ``{"rows": [...]}``, one row per (environment, outcome) with median and p99 times [us] of the bare
    step, the wrapper's overhead, the cvxpy filter and the piqp floor, and the ratios ``overhead / cvxpy``,
    ``overhead / piqp floor`` and ``overhead / bare step``.
    """
    rows = []
    for env_id in env_ids:
        wrapped, bare = make_pair(env_id)
        pools = states_by_outcome(wrapped, rollout_steps, seed)
        cvxpy_filter, floor = CvxpyFilter(wrapped), PiqpFloor(wrapped)
        for outcome, (states, actions) in pools.items():
            take = np.resize(np.arange(len(states)), n_samples)  # cycle through a small pool
            states, actions = states[take], actions[take]
            floor.prepare(states, actions)
            with silenced_stdout():  # OSQP (cvxpy's default here) prints a data-validation error on some states
                cvxpy_filter(states[0], actions[0])  # cvxpy compiles the problem on its first solve
                cvxpy_filter.statuses.clear()
                times = paired_step_times(wrapped, bare, states, actions,
                                          extra={"cvxpy": cvxpy_filter, "piqp": floor})
            stats = {name: summary(samples) for name, samples in times.items()}
            rows.append({
                "env": env_id, "outcome": outcome, "pool": int(len(pools[outcome][0])), **{
                    f"{name}_{key}": value for name, s in stats.items() for key, value in s.items() if key != "n"},
                "overhead_vs_cvxpy": ratio(stats["overhead"], stats["cvxpy"]),
                "overhead_vs_piqp": ratio(stats["overhead"], stats["piqp"]),
                "overhead_vs_bare": ratio(stats["overhead"], stats["bare"]),
                "n": stats["wrapped"]["n"],
                "cvxpy_statuses": dict(cvxpy_filter.statuses),
            })
    return {"rows": rows}
