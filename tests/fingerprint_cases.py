"""Closed loops fingerprinted bit for bit: the reference a refactor of the filters must reproduce.

Each case runs one filter (single, vector over in-process and worker-process environments, the ECBF-CLF-QP) in a
closed loop that makes it work (pushes into the limit, held random torques, starts moving towards it) and hashes
every step's observation, reward and applied action as float64 bytes. ``python tests/fingerprint_cases.py`` prints
the table that ``tests/test_fingerprints.py`` pins; a refactor that changes any bit of any case fails it.
"""

from __future__ import annotations

import hashlib
import warnings

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401 - registers the environments
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES

CART_TOWARD_LIMIT = np.array([2.4, 2.6, 2.9, 0.2, 0.25, 0.3])  # certified, moving towards x3 <= 3.15


class Fingerprint:
    def __init__(self):
        self._hash = hashlib.sha256()

    def add(self, *arrays) -> None:
        for array in arrays:
            self._hash.update(np.ascontiguousarray(np.asarray(array, dtype=np.float64)).tobytes())

    def hex(self) -> str:
        return self._hash.hexdigest()[:16]


def held_random(rng, low, high, steps: int, hold: int, shape=()):
    """Actions drawn uniformly in the box and held for ``hold`` steps."""
    draws = rng.uniform(low, high, (steps // hold + 1, *shape, *np.shape(low)))
    return np.repeat(draws, hold, axis=0)[:steps]


def single(env_id, steps, policy, options=None, **kwargs):
    from wrappers import ECBFSafetyWrapper

    poles = CART_SPRING_POLES if env_id == "CartSpring-v0" else ELASTIC_TWO_LINK_POLES
    env = ECBFSafetyWrapper(gym.make(env_id), poles=list(poles), **kwargs)
    obs, _ = env.reset(seed=0, options=options)
    box = env.action_space
    if policy == "max":
        actions = np.broadcast_to(box.high, (steps, *box.shape))
    elif policy == "square":  # +-max, 4 s a period: near the chain's resonance, the certificate takes over
        actions = [np.where((t // 400) % 2 == 0, box.high, box.low) for t in range(steps)]
    else:
        actions = held_random(np.random.default_rng(0), box.low, box.high, steps, 40)
    fingerprint = Fingerprint()
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(np.array(action, dtype=np.float64))
        fingerprint.add(obs, reward, info["safety_filter"]["u_safe"])
        if terminated or truncated:
            break
    return fingerprint.hex()


def vector(env_id, steps, kind, **kwargs):
    from wrappers import ECBFSafetyVectorWrapper

    poles = list(CART_SPRING_POLES if env_id == "CartSpring-v0" else ELASTIC_TWO_LINK_POLES)
    n = 3
    fingerprint = Fingerprint()
    rng = np.random.default_rng(0)
    if kind in ("sync", "async"):
        envs = ECBFSafetyVectorWrapper(gym.make_vec(env_id, n, vectorization_mode=kind), poles=poles, **kwargs)
        envs.reset(seed=0)
        box = envs.single_action_space
        for actions in held_random(rng, box.low, box.high, steps, 40, shape=(n,)):
            obs, rewards, _, _, info = envs.step(actions)
            fingerprint.add(obs, rewards, info["safety_filter"]["u_safe"])
    else:
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

        from wrappers import ECBFSafetyVecEnv

        # "module:id": worker processes started by forkserver import the registering module themselves
        venv = make_vec_env(f"safe_envs:{env_id}", n_envs=n, seed=0,
                            vec_env_cls=DummyVecEnv if kind == "dummy" else SubprocVecEnv)
        envs = ECBFSafetyVecEnv(venv, poles=poles, **kwargs)
        envs.reset()
        box = envs.action_space
        for actions in held_random(rng, box.low, box.high, steps, 40, shape=(n,)):
            obs, rewards, _, infos = envs.step(actions)
            fingerprint.add(obs, rewards, [info["safety_filter"]["u_safe"] for info in infos])
    envs.close()
    return fingerprint.hex()


def controller(env_id, steps, **kwargs):
    from agents import ECBFCLFQP

    poles = kwargs.pop("poles", list(CART_SPRING_POLES if env_id == "CartSpring-v0" else ELASTIC_TWO_LINK_POLES))
    env = gym.make(env_id)
    if env_id == "ElasticTwoLink-v0":
        kwargs = dict(margin=0.005, **{"reference": None, **kwargs})  # the paper's eq. (42) unless told
    policy = ECBFCLFQP(env, poles=poles, **kwargs)
    obs, _ = env.reset(seed=0)
    policy.reset()
    fingerprint = Fingerprint()
    for _ in range(steps):
        action = policy(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        fingerprint.add(obs, reward, action)
        if terminated or truncated:
            break
    return fingerprint.hex()


#: name -> (whether it is slow: worker processes, or seconds of the arm; the run)
CASES = {
    "cart certified max push": (False, lambda: single("CartSpring-v0", 1500, "max", {"state": CART_TOWARD_LIMIT})),
    "cart certified square wave": (False, lambda: single("CartSpring-v0", 3000, "square")),
    "cart bare square wave": (False, lambda: single("CartSpring-v0", 3000, "square", backup=None)),
    "cart certified held random": (False, lambda: single("CartSpring-v0", 2000, "random")),
    "cart between samples": (False, lambda: single("CartSpring-v0", 3000, "square",
                                                   certificate_between_samples=True)),
    "cart blended square wave": (False, lambda: single("CartSpring-v0", 3000, "square", backup_blend_steps=3)),
    "arm certified max": (False, lambda: single("ElasticTwoLink-v0", 2000, "max")),
    "arm bare max": (False, lambda: single("ElasticTwoLink-v0", 2000, "max", backup=None)),
    "arm certified held random": (True, lambda: single("ElasticTwoLink-v0", 2000, "random")),
    "arm blended held random": (True, lambda: single("ElasticTwoLink-v0", 2000, "random", backup_blend_steps=3)),
    "arm output metric": (True, lambda: single("ElasticTwoLink-v0", 1500, "random", metric="output")),
    "cart vector sync": (False, lambda: vector("CartSpring-v0", 600, "sync")),
    "arm vector sync": (True, lambda: vector("ElasticTwoLink-v0", 800, "sync")),
    "arm vector sync bare": (True, lambda: vector("ElasticTwoLink-v0", 800, "sync", backup=None)),
    "arm vector sb3 dummy": (True, lambda: vector("ElasticTwoLink-v0", 600, "dummy")),
    "arm vector async": (True, lambda: vector("ElasticTwoLink-v0", 400, "async")),
    "cart vector sb3 subproc": (True, lambda: vector("CartSpring-v0", 400, "subproc")),
    "cart ecbf-clf-qp": (False, lambda: controller("CartSpring-v0", 1500)),
    "arm ecbf-clf-qp": (True, lambda: controller("ElasticTwoLink-v0", 1500)),
    "arm ecbf-clf-qp bare": (True, lambda: controller("ElasticTwoLink-v0", 1500, backup=None)),
    "arm ecbf-clf-qp limit-aware": (True, lambda: controller("ElasticTwoLink-v0", 1500, reference="limit-aware",
                                                             poles=[2.0 * p for p in ELASTIC_TWO_LINK_POLES])),
}


def run(name: str) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return CASES[name][1]()


if __name__ == "__main__":
    for name in CASES:
        print(f'    "{name}": "{run(name)}",')
