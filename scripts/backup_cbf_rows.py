"""Backup-CBF rows in the ECBF QP: do they lower the certificate's takeover? (issue 11's "also try").

    python scripts/backup_cbf_rows.py                          # both environments, gammas 0.1 and 0.01
    python scripts/backup_cbf_rows.py --write-docs docs/safety.md

The backup CBF of Gurriet et al. 2018-2020 and Chen, Jankovic, Santillo and Ames 2021 constrains the proposal so
that the backup's trajectory from the state stays safe: for each sample tau_i of the backup's flow phi,
``grad h(phi(tau_i)) S(tau_i) (f + g u) >= -alpha (h(phi(tau_i)) - mu)``, S the flow's sensitivity. On this
package's sampled plants the certificate rolls the backup out from the state after one period of the proposal u
(:class:`wrappers.BackupCertificate`), so the row here is that condition for one period, linearised in u:

    H_i(u) = min over the plan's samples of B_i      (the plan: u for one period, then the backup; plan_barriers)
    H_i(u_qp) + J_i (u - u_qp) >= (1 - gamma) H_i(previous)     for every barrier i

with H measured from the barrier's margin, J_i = dH_i/du by finite differences at the ECBF QP's answer u_qp (the
sample of the minimum held fixed), H_i(previous) the plan applied at the step before, and gamma in (0, 1] the
share of it the plan may lose per period (alpha = gamma / dt). The rows go into the same QP as the ECBF rows, as
soft rows (``wrappers.qp.SafetyQP``: they never make it infeasible), and the certificate still decides, so safety
is unchanged: what the rows could change is how often the backup takes over and how far the applied action is from
the policy's. The episodes are the battery's (``scripts/safety_battery.py``) from the default start, with the
default wrapper, run and counted by the battery's own ``run_episode`` and ``summary`` (violations at and between
control instants, the backup's share, the override).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the environments)
from agents.adversaries import battery
from agents.report import command_line, format_table, table, write_block
from safety_battery import run_episode
from safety_battery import summary as battery_summary
from wrappers import ECBFSafetyWrapper
from wrappers.qp import SafetyQP

COLUMNS = [
    ("env", "environment", "s"), ("policy", "policy", "s"), ("filter", "filter", "s"),
    ("violations", "steps below the limit", "d"), ("between", "between instants", "d"),
    ("takeover_rate", "takeover rate", ".3f"),
    ("rows_active", "rows active", ".3f"), ("sensitivity", "median |J|", ".3g"), ("override", "mean override", ".3f"),
    ("lowest", "lowest barrier", ".4g"),
    ("wall_s", "wall [s]", ".1f"),
]
SUMMARY_COLUMNS = [c for c in COLUMNS if c[0] != "policy"]


class BackupRowFilter(ECBFSafetyWrapper):
    """The default wrapper with the backup-CBF rows above in its QP (``gamma``: the share of the plan's margin it
    may lose per period). The certificate decides as in the parent."""

    def __init__(self, env, gamma: float, **kwargs):
        super().__init__(env, **kwargs)
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
        certificate = self.backup_certificate
        self.gamma = gamma
        m, n_rows = self.action_space.shape[0], len(certificate.margins)
        self._qp_rows = SafetyQP(m, n_hard=len(self.certificates), n_soft=n_rows, u_min=certificate.u_min,
                                 u_max=certificate.u_max)
        self._step = 1e-4 * (certificate.u_max - certificate.u_min) / 2  # finite-difference step per input
        self._previous = None  # H of the plan applied at the step before
        self.rows_active = 0
        self.sensitivities = []  # |J_i| [barrier units per input unit] of each active row

    def reset(self, **kwargs):
        self._previous = None
        return super().reset(**kwargs)

    def _lowest(self, state, action, anchor, index=None):
        plan = self.backup_certificate.plan_barriers(state, action, anchor) - self.backup_certificate.margins
        if index is None:
            index = np.argmin(plan, axis=0)
        return plan[index, np.arange(plan.shape[1])], index

    def filter(self, action):
        state = np.asarray(self.unwrapped.state, dtype=float)
        u_qp, report = self.propose(action)
        certificate = self.backup_certificate
        u = u_qp
        anchor = certificate.anchor
        if anchor is not None and self._previous is not None:
            low, index = self._lowest(state, u_qp, anchor)
            need = (1.0 - self.gamma) * self._previous - low  # > 0: u_qp loses more than gamma of the margin
            if (need > 0).any():
                jacobian = np.empty((len(low), len(u_qp)))
                for j, step in enumerate(self._step):
                    moved = u_qp.copy()
                    moved[j] += step
                    jacobian[:, j] = (self._lowest(state, moved, anchor, index)[0] - low) / step
                rows = [c.row_values(state.tolist()) for c in self.certificates]
                result = self._qp_rows.solve(
                    np.eye(len(u_qp)), report["u_nominal"], hard_a=np.array([r[0] for r in rows]),
                    hard_b=np.array([r[1] for r in rows]), soft_a=jacobian,
                    soft_b=jacobian @ u_qp + need)
                u = result.u
                self.rows_active += 1
                self.sensitivities += np.linalg.norm(jacobian, axis=1).tolist()
        decision = certificate.decide(state, u)
        if certificate.anchor is not None:
            self._previous = self._lowest(state, decision.u, certificate.anchor)[0]
        report["u_safe"], report["backup"] = decision.u.copy(), decision.backup
        report["intervened"] = not np.array_equal(decision.u, report["u_nominal"])
        return decision.u, report


def make(env_id: str, gamma: float | None, horizon: float, poles):
    env = gym.make(env_id, horizon=horizon)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if gamma is None:
            return ECBFSafetyWrapper(env, poles=poles)
        return BackupRowFilter(env, gamma, poles=poles)


def run(env_ids, gammas, horizons, policy_names) -> list[dict]:
    rows = []
    for env_id in env_ids:
        probe = make(env_id, None, horizons[env_id], None)
        poles = [c.poles.tolist() for c in probe.certificates]
        policies = battery(probe)
        # Compile (or load) the rollout kernels before any episode is timed: the plain certificate's and the rows'.
        # One gamma suffices: gamma is a Python number of the rows' filter, not part of the compiled source.
        for gamma in (None, *gammas[:1]):
            warm = make(env_id, gamma, horizons[env_id], poles)
            warm.reset(seed=0)
            warm.step(np.zeros(warm.action_space.shape, dtype=warm.action_space.dtype))
        for name in policy_names or list(policies):
            for gamma in (None, *gammas):
                safe = make(env_id, gamma, horizons[env_id], poles)
                began = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    outcome = run_episode(safe, policies[name], None)
                sensitivities = getattr(safe, "sensitivities", [])
                rows.append({"env": env_id, "policy": name,
                             "filter": "certified" if gamma is None else f"+ backup-CBF rows, gamma {gamma:g}",
                             **outcome, "takeover_rate": outcome["takeovers"] / outcome["steps"],
                             "rows_active": getattr(safe, "rows_active", 0) / outcome["steps"],
                             "sensitivity": float(np.median(sensitivities)) if sensitivities else float("nan"),
                             "wall_s": time.perf_counter() - began})
                print(format_table([rows[-1]], COLUMNS).splitlines()[-1], flush=True)
    return rows


def summary(rows) -> list[dict]:
    """The battery's summary per environment and filter, with the rows' share of active steps and median |J|."""
    out = battery_summary(rows)
    for entry in out:
        chosen = [r for r in rows if r["env"] == entry["env"] and r["filter"] == entry["filter"]]
        sensitivities = [r["sensitivity"] for r in chosen if np.isfinite(r["sensitivity"])]
        entry["rows_active"] = sum(r["rows_active"] * r["steps"] for r in chosen) / sum(r["steps"] for r in chosen)
        entry["sensitivity"] = float(np.median(sensitivities)) if sensitivities else float("nan")
    return out


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["CartSpring-v0", "ElasticTwoLink-v0"])
    parser.add_argument("--gammas", type=float, nargs="+", default=[0.1, 0.01])
    parser.add_argument("--policies", nargs="+", default=None, help="battery policies (default all)")
    parser.add_argument("--cart-horizon", type=float, default=20.0, help="CartSpring-v0 episode [s] (default 20)")
    parser.add_argument("--arm-horizon", type=float, default=3.0, help="ElasticTwoLink-v0 episode [s] (default 3)")
    parser.add_argument("--out", type=Path, default=Path("results/backup_cbf_rows"))
    parser.add_argument("--write-docs", type=Path, default=None, help="write the tables into this markdown page")
    args = parser.parse_args(argv)
    if not all(0.0 < g <= 1.0 for g in args.gammas):
        parser.error(f"--gammas must lie in (0, 1]; got {args.gammas}")
    began = time.perf_counter()
    rows = run(args.env, args.gammas, {"CartSpring-v0": args.cart_horizon, "ElasticTwoLink-v0": args.arm_horizon},
               args.policies)
    wall_s = time.perf_counter() - began
    print()
    print(format_table(summary(rows), SUMMARY_COLUMNS))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "backup_cbf_rows.json").write_text(json.dumps({"rows": rows, "summary": summary(rows)}, indent=2))
    if args.write_docs:
        command = command_line("python scripts/backup_cbf_rows.py", sys.argv[1:] if argv is None else argv)
        write_block(args.write_docs, "backup-cbf-rows", [table("", summary(rows), SUMMARY_COLUMNS),
                                                         table("", rows, COLUMNS, details="Every episode")],
                    command, wall_s)
    return rows


if __name__ == "__main__":
    main()
