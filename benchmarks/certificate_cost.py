"""What the backup certificate costs: the certified wrapper's step against the bare ECBF's, batched certification,
and the first use (compilation) with and without numba's cache.

Each ratio compares two measurements of this run: the default ``ECBFSafetyWrapper(env)`` step against
``ECBFSafetyWrapper(env, backup=None)`` under the same policy from the same start (the certified run may leave the
bare one's path where its backup takes over), in CPU time per step.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import warnings

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401
from agents import CLFQP
from agents.adversaries import ConstantPolicy, HeldRandomPolicy
from benchmarks.timing import summary
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyVectorWrapper, ECBFSafetyWrapper

__all__ = ["certificate_cost", "compile_times", "robust_cost"]

POLES = {"CartSpring-v0": list(CART_SPRING_POLES), "ElasticTwoLink-v0": list(ELASTIC_TWO_LINK_POLES)}


def _policies(env):
    high = env.action_space.high
    return {
        "CLF-QP (the paper's nominal)": CLFQP(env),
        "random held 100 ms": HeldRandomPolicy(env.action_space, round(0.1 / env.unwrapped.dt), seed=0),
        "constant 0.1 max": ConstantPolicy(0.1 * high),
    }


def _step_times(safe, policy, n_steps: int) -> tuple[np.ndarray, int]:
    if hasattr(policy, "reset"):
        policy.reset()
    obs, _ = safe.reset(seed=0)
    times = np.empty(n_steps)
    takeovers = 0
    for k in range(n_steps):
        action = policy(obs)
        start = time.thread_time()
        obs, _, _, _, info = safe.step(action)
        times[k] = time.thread_time() - start
        takeovers += bool(info["safety_filter"].get("backup", False))
    return times, takeovers


def certificate_cost(n_steps=(4000, 2000), batch_envs: int = 256, batch_steps: int = 50) -> dict:
    """Per environment and policy: the certified and bare steps [s] and their ratio; the batched certified
    filter's cost per environment against the single certified wrapper's."""
    results = {"policies": [], "batch": []}
    for env_id, steps in zip(POLES, n_steps):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            certified = ECBFSafetyWrapper(gym.make(env_id, horizon=1e6), poles=POLES[env_id])
            bare = ECBFSafetyWrapper(gym.make(env_id, horizon=1e6), poles=POLES[env_id], backup=None)
            _step_times(certified, ConstantPolicy(np.zeros(certified.action_space.shape)), 5)  # compile first
            for name, policy in _policies(certified.unwrapped).items():
                times_c, takeovers = _step_times(certified, policy, steps)
                times_b, _ = _step_times(bare, policy, steps)
                results["policies"].append({
                    "env": env_id, "policy": name, "steps": steps, "takeover_rate": takeovers / steps,
                    "certified": {**summary(times_c), "mean_us": float(times_c.mean() * 1e6)},
                    "bare": {**summary(times_b), "mean_us": float(times_b.mean() * 1e6)},
                    "ratio_mean": float(times_c.mean() / times_b.mean()),
                })
            envs = gym.make_vec(env_id, num_envs=batch_envs, vectorization_mode="sync", horizon=1e6)
            vector = ECBFSafetyVectorWrapper(envs, poles=POLES[env_id])
            vector_bare = gym.make_vec(env_id, num_envs=batch_envs, vectorization_mode="sync", horizon=1e6)
            rng = np.random.default_rng(0)
            actions = [rng.uniform(envs.single_action_space.low, envs.single_action_space.high,
                                   (batch_envs, envs.single_action_space.shape[0])) * 0.1 for _ in range(batch_steps)]
            vector.reset(seed=0)
            vector_bare.reset(seed=0)
            vector.step(actions[0])
            start = time.thread_time()
            for action in actions:
                vector.step(action)
            batched = (time.thread_time() - start) / batch_steps / batch_envs
            start = time.thread_time()
            for action in actions:
                vector_bare.step(action)
            unfiltered = (time.thread_time() - start) / batch_steps / batch_envs
            # The single wrapper over the same stretch of episode as the batch: the first batch_steps + 1 steps from
            # the start, the first one (as the batch's warm-up) not counted.
            policy = HeldRandomPolicy(certified.action_space, 1, seed=0)
            single, _ = _step_times(certified, lambda obs: 0.1 * policy(obs), batch_steps + 1)
            single = single[1:]
            plain = gym.make(env_id, horizon=1e6)
            plain.reset(seed=0)
            plain_times = np.empty(batch_steps)
            policy.reset()
            policy(None)
            for k in range(batch_steps):
                action = 0.1 * policy(None)
                start = time.thread_time()
                plain.step(action)
                plain_times[k] = time.thread_time() - start
            single_filter = float(np.mean(single) - np.mean(plain_times))
            results["batch"].append({
                "env": env_id, "n_envs": batch_envs, "batched_per_env_s": batched, "unfiltered_per_env_s": unfiltered,
                "single_s": float(np.mean(single)), "single_filter_s": single_filter,
                # the filter's cost per environment: the batch's over the unfiltered vector step, the single
                # wrapper's over the unwrapped environment's step
                "ratio_to_single": float((batched - unfiltered) / max(single_filter, 1e-12)),
            })
    return results


def robust_cost(n_steps: int = 3000, fractions=(0.02, 0.05, 0.2)) -> list[dict]:
    """CartSpring-v0 (the plant the robust certificate covers): the robust certified step (``model_error=F``)
    against the nominal certified step and the bare ECBF's, per declared F and policy, from the same start on the
    model. The policies are the certificate section's and a constant full push (the adversary that keeps the
    certificate rejecting at the limit), in CPU time per step."""
    rows = []
    for fraction in fractions:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            make = dict(id="CartSpring-v0", horizon=1e6)
            robust = ECBFSafetyWrapper(gym.make(**make), poles=POLES["CartSpring-v0"], model_error=fraction)
            nominal = ECBFSafetyWrapper(gym.make(**make), poles=POLES["CartSpring-v0"])
            bare = ECBFSafetyWrapper(gym.make(**make), poles=POLES["CartSpring-v0"], backup=None)
            policies = {**_policies(robust.unwrapped), "constant max": ConstantPolicy(robust.action_space.high)}
            for safe in (robust, nominal):
                _step_times(safe, ConstantPolicy(np.zeros(safe.action_space.shape)), 5)  # compile first
            for name, policy in policies.items():
                times_r, takeovers = _step_times(robust, policy, n_steps)
                times_n, _ = _step_times(nominal, policy, n_steps)
                times_b, _ = _step_times(bare, policy, n_steps)
                rows.append({"model_error": fraction, "policy": name, "steps": n_steps,
                             "takeover_rate": takeovers / n_steps, "robust_us": float(times_r.mean() * 1e6),
                             "robust_p99_us": float(np.percentile(times_r, 99) * 1e6),
                             "nominal_us": float(times_n.mean() * 1e6), "bare_us": float(times_b.mean() * 1e6),
                             "vs_nominal": float(times_r.mean() / times_n.mean()),
                             "vs_bare": float(times_r.mean() / times_b.mean())})
    return rows


def rollout_step_times(n_steps: int = 2000) -> list[dict]:
    """One closed-loop integration step of the rollout, per environment: the plant's own numpy path
    (``ControlAffinePlant.rk4_step`` / the exact ZOH product with lambdified f + g u) against the compiled one."""
    rows = []
    for env_id in POLES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            safe = ECBFSafetyWrapper(gym.make(env_id), poles=POLES[env_id])
        base, kernel = safe.unwrapped, safe.backup_certificate._kernel
        x, u = base.state.copy(), 0.1 * safe.action_space.high
        kernel.step(x, u)
        start = time.thread_time()
        for _ in range(n_steps):
            base.transition(x, u)
        numpy_s = (time.thread_time() - start) / n_steps
        start = time.thread_time()
        for _ in range(n_steps):
            kernel.step(x, u)
        compiled_s = (time.thread_time() - start) / n_steps
        # Inside the rollout the step runs in the compiled loop: a whole rollout of n_steps (nothing stops it: no
        # level to reach, no margin to breach), divided by n_steps.
        certificate = safe.backup_certificate
        anchor = kernel.anchors(x)[: len(base.backup.anchor_symbols)].copy()
        arguments = (x, anchor, -1.0, np.full(len(safe.certificates), -np.inf), n_steps, certificate._centre,
                     certificate._half, certificate._fraction, False)
        kernel.rollout(*arguments)  # compiles this entry point
        start = time.thread_time()
        kernel.rollout(*arguments)
        in_loop_s = (time.thread_time() - start) / n_steps
        rows.append({"env": env_id, "numpy_us": 1e6 * numpy_s, "compiled_call_us": 1e6 * compiled_s,
                     "in_rollout_us": 1e6 * in_loop_s, "speedup": numpy_s / in_loop_s})
    return rows


def compile_times(env_ids=("CartSpring-v0", "ElasticTwoLink-v0")) -> dict:
    """Wall time of building the default certified wrappers of ``env_ids`` in a fresh process: with an empty cache
    directory (compilation), then again with the cache it left (numba's cache across processes)."""
    code = ("import time, warnings; t = time.perf_counter(); import gymnasium as gym, safe_envs; "
            "from wrappers import ECBFSafetyWrapper; warnings.simplefilter('ignore'); "
            f"[ECBFSafetyWrapper(gym.make(i)).reset(seed=0) for i in {tuple(env_ids)!r}]; "
            "print(time.perf_counter() - t)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "ECBF_CACHE_DIR": cache}
        for label in ("cold cache", "warm cache"):
            result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                                    cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            out[label] = float(result.stdout.strip().splitlines()[-1])
    return out
