"""Works wherever Gymnasium goes: light imports, pickled plants, environments and filters, process-based vector
environments and Ray."""

import functools
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sympy

import safe_envs  # noqa: F401 - registers the environments
from wrappers import ECBFSafetyVecEnv, ECBFSafetyVectorWrapper, ECBFSafetyWrapper
from wrappers.symbolic_barrier import SymbolicBarrier

ROOT = Path(__file__).resolve().parents[1]  # the fresh processes import this checkout's packages

HEAVY = ("control", "matplotlib", "pygame", "torch")


@pytest.mark.parametrize("statement", [
    "import safe_envs",
    "import wrappers",
    "import safe_envs, wrappers, gymnasium as gym; gym.make('CartSpring-v0'); gym.make('ElasticTwoLink-v0')",
])
@pytest.mark.slow
def test_importing_and_making_the_envs_leaves_heavy_modules_out(statement):
    """python-control, matplotlib, pygame and torch are imported only where they are used (placing gains, plots,
    rendering, PPO): not by importing the packages or making the environments."""
    check = f"{statement}; import sys; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    completed = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True, cwd=ROOT)
    assert completed.stdout.split() == []


@pytest.mark.slow
def test_placing_gains_imports_python_control():
    """The other side of the test above: the check sees python-control once a filter places its gains."""
    check = ("import sys, gymnasium as gym, wrappers; wrappers.ECBFSafetyWrapper(gym.make('CartSpring-v0'), "
             "poles=[-1, -2, -3, -4, -5, -6]); print('control' in sys.modules)")
    completed = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True, cwd=ROOT)
    assert completed.stdout.split() == ["True"]


# -- pickling ------------------------------------------------------------------------------------------------------

PAPER_POLES = [-1.2, -1.32, -1.44, -1.56, -1.68, -1.8]
ACTION_SCALE = {"CartSpring-v0": 8.0, "ElasticTwoLink-v0": 600.0}  # beyond the bounds: the filter has work to do


def steps_after_round_trip(env, loaded, actions, step):
    """Step ``env`` and its unpickled copy ``loaded`` with the same actions; the two lists of step results."""
    return [step(env, u) for u in actions], [step(loaded, u) for u in actions]


def single_step(env, u):
    obs, reward, terminated, truncated, info = env.step(u)
    return obs, reward, info.get("safety_filter", {}).get("u_safe"), info.get("safety_filter", {}).get("intervened")


def assert_same_steps(original, loaded):
    assert len(original) == len(loaded)
    for ours, theirs in zip(original, loaded):
        for a, b in zip(ours, theirs):
            assert np.array_equal(a, b), (a, b)


def test_a_plant_pickles_as_its_definition_and_compiles_again():
    plant = gym.make("ElasticTwoLink-v0").unwrapped.plant
    loaded = pickle.loads(pickle.dumps(plant))
    assert "_f" not in plant.__getstate__()  # the compiled functions are not in the pickle
    assert loaded.drift == plant.drift and loaded.barrier == plant.barrier and loaded.state_labels == plant.state_labels
    x, u = np.random.default_rng(0).normal(size=8), np.array([3.0, -2.0])
    assert np.array_equal(loaded.rk4_step(x, u, 1e-3), plant.rk4_step(x, u, 1e-3))
    assert np.array_equal(loaded.g(x), plant.g(x)) and loaded.evaluate_barrier(x) == plant.evaluate_barrier(x)


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
def test_environments_pickle_and_step_bit_for_bit(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for u in rng.uniform(-1, 1, (20, env.action_space.shape[0])) * ACTION_SCALE[env_id]:
        env.step(u)  # from a state away from the start
    loaded = pickle.loads(pickle.dumps(env))
    assert loaded.unwrapped is not env.unwrapped
    actions = rng.uniform(-1, 1, (200, env.action_space.shape[0])) * ACTION_SCALE[env_id]
    assert_same_steps(*steps_after_round_trip(env, loaded, actions, single_step))


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
@pytest.mark.slow
def test_the_safety_wrapper_pickles_with_lambda_barriers_and_filters_bit_for_bit(env_id):
    if env_id == "CartSpring-v0":  # one barrier: the closed form
        safe = ECBFSafetyWrapper(gym.make(env_id), poles=PAPER_POLES)
    else:  # three barriers, two of them lambdas: piqp, whose solvers are made anew on loading
        safe = ECBFSafetyWrapper(gym.make(env_id), barrier=[None, lambda x: 30.0**2 - x[6] ** 2,
                                                            lambda x: 30.0**2 - x[7] ** 2],
                                 poles=[[-40.0, -44.0, -48.0, -80.0], [-20.0], [-20.0]], margin=[0.005, 0.0, 0.0])
    safe.reset(seed=0)
    rng = np.random.default_rng(2)
    for u in rng.uniform(-1, 1, (20, safe.action_space.shape[0])) * ACTION_SCALE[env_id]:
        safe.step(u)
    loaded = pickle.loads(pickle.dumps(safe))
    actions = rng.uniform(-1, 1, (200, safe.action_space.shape[0])) * ACTION_SCALE[env_id]
    original, copied = steps_after_round_trip(safe, loaded, actions, single_step)
    assert_same_steps(original, copied)
    assert sum(result[3] for result in original) > 0  # the filter corrected some of the actions


def test_a_recorded_lambda_barrier_rebuilds_the_same_filter():
    """The wrapper records a lambda barrier as its sympy expression: the spec's arguments build the same ECBF."""
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), barrier=lambda x: 1.0 - x[0], poles=[-2.0, -2.5])
    recorded = pickle.loads(pickle.dumps(safe.spec.additional_wrappers[0].kwargs["barrier"]))
    assert isinstance(recorded, SymbolicBarrier)
    rebuilt = ECBFSafetyWrapper(gym.make("CartSpring-v0"), barrier=recorded, poles=[-2.0, -2.5])
    assert rebuilt.certificates[0].barrier == safe.certificates[0].barrier == 1.0 - safe.plant.state_symbols[0]


def vector_steps(envs, u):
    obs, rewards, terminations, truncations, info = envs.step(u)
    return obs, rewards, info["safety_filter"]["u_safe"], info["safety_filter"]["intervened"]


def sb3_steps(venv, u):
    obs, rewards, dones, infos = venv.step(u)
    # as float32: DummyVecEnv keeps its rewards in a float32 buffer, SubprocVecEnv stacks the workers' floats
    return (obs, rewards.astype(np.float32), np.array([info["safety_filter"]["u_safe"] for info in infos]),
            np.array([info["safety_filter"]["intervened"] for info in infos]))


def test_the_vector_wrappers_pickle_and_filter_bit_for_bit():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    n_envs = 3
    rng = np.random.default_rng(3)
    gym_envs = ECBFSafetyVectorWrapper(  # make_vec's factories are closures: partials pickle
        gym.vector.SyncVectorEnv([functools.partial(gym.make, "CartSpring-v0", horizon=0.5)] * n_envs),
        poles=PAPER_POLES)
    sb3_envs = ECBFSafetyVecEnv(make_vec_env("CartSpring-v0", n_envs=n_envs, env_kwargs={"horizon": 0.5}),
                                poles=PAPER_POLES)
    for envs, step in ((gym_envs, vector_steps), (sb3_envs, sb3_steps)):
        envs.reset(seed=0) if envs is gym_envs else envs.reset()
        for u in rng.uniform(-8.0, 8.0, (20, n_envs, 1)):
            step(envs, u)
        loaded = pickle.loads(pickle.dumps(envs))
        # 200 steps over 100-step episodes: the automatic resets are stepped through too
        original, copied = steps_after_round_trip(envs, loaded, rng.uniform(-8.0, 8.0, (200, n_envs, 1)), step)
        assert_same_steps(original, copied)
        assert sum(result[3].sum() for result in original) > 0


# -- process-based vector environments: the states come back from the workers, the filter runs here -----------------


@pytest.mark.parametrize("env_id", ["CartSpring-v0", "ElasticTwoLink-v0"])
@pytest.mark.slow
def test_the_batched_filter_on_async_vector_envs_acts_as_on_sync_ones(env_id):
    n_envs = 2
    # Short episodes: the workers' automatic resets are stepped through. The arm's limit 5 cm below its upright
    # start, so that the random torques meet it within the 0.075 s stepped.
    kwargs = {"horizon": 0.5} if env_id == "CartSpring-v0" else {"horizon": 0.05, "p2y_min": 1.95}
    poles = PAPER_POLES if env_id == "CartSpring-v0" else [-40.0, -44.0, -48.0, -80.0]
    results = []
    for mode in ("sync", "async"):
        envs = ECBFSafetyVectorWrapper(gym.make_vec(env_id, num_envs=n_envs, vectorization_mode=mode, **kwargs),
                                       poles=poles, on_corollary2_failure="ignore")
        try:
            obs, _ = envs.reset(seed=0)
            actions = np.random.default_rng(4).uniform(-1, 1, (150, n_envs, envs.single_action_space.shape[0]))
            results.append([vector_steps(envs, u * ACTION_SCALE[env_id]) for u in actions])
        finally:
            envs.close()
    assert_same_steps(*results)
    assert sum(result[3].sum() for result in results[0]) > 0  # the filter corrected some of the actions


@pytest.mark.slow
def test_the_batched_filter_on_sb3_subproc_vec_envs_acts_as_on_dummy_ones():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    n_envs, results = 2, []
    for vec_env_cls in (DummyVecEnv, SubprocVecEnv):
        # The id names its module: the worker processes import safe_envs to make it
        vec_env = make_vec_env("safe_envs:CartSpring-v0", n_envs=n_envs, seed=0, env_kwargs={"horizon": 0.5},
                               vec_env_cls=vec_env_cls)
        venv = ECBFSafetyVecEnv(vec_env, poles=PAPER_POLES)
        try:
            venv.reset()
            actions = np.random.default_rng(5).uniform(-8.0, 8.0, (150, n_envs, 1)).astype(np.float32)
            results.append([sb3_steps(venv, u) for u in actions])
        finally:
            venv.close()
    assert_same_steps(*results)
    assert sum(result[3].sum() for result in results[0]) > 0


# -- Ray -----------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_filtered_environment_passed_to_a_ray_task_steps_as_here():
    ray = pytest.importorskip("ray")

    def filtered_rollout(env, actions):  # local, so that Ray sends it by value (tests/ is not importable there)
        env.reset(seed=0)
        steps = [env.step(u) for u in actions]
        reports = [step[4]["safety_filter"] for step in steps]
        return (np.array([step[0] for step in steps]), np.array([report["u_safe"] for report in reports]),
                sum(report["intervened"] for report in reports))

    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), barrier=[None, lambda x: 0.5 - x[0]],
                             poles=[PAPER_POLES, [-2.0, -2.5]], on_corollary2_failure="ignore")
    actions = np.random.default_rng(6).uniform(-8.0, 8.0, (200, 1))
    started_here = not ray.is_initialized()
    if started_here:
        # The workers import this checkout (the installed package may point at another one).
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    try:
        remote = ray.get(ray.remote(filtered_rollout).remote(safe, actions))  # the env is pickled to the worker
    finally:
        if started_here:
            ray.shutdown()
    here = filtered_rollout(safe, actions)
    assert np.array_equal(remote[0], here[0]) and np.array_equal(remote[1], here[1])
    assert here[2] > 0  # the user's barrier on cart 1 made the filter correct some actions


def test_equal_definitions_share_one_compiled_function_and_different_ones_do_not():
    from safe_envs.compiled import lambdified

    x = sympy.Symbol("x", real=True)
    assert lambdified((x,), [2 * x]) is lambdified((x,), [2 * x])
    # 2 and 2.0 print differently (an int and a float literal): they must not share code
    assert lambdified((x,), [2 * x]) is not lambdified((x,), [2.0 * x])
    assert lambdified((x,), [2 * x], modules="math") is not lambdified((x,), [2 * x])
    assert lambdified((x,), sympy.Matrix([[x, 1]])) is not lambdified((x,), sympy.Matrix([[x], [1]]))
