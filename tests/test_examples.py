"""examples/: your own environment on PlantEnv (double_integrator.py) and the filter on Gymnasium's Pendulum-v1,
which reveals no plant (pendulum_angle_limit.py), each with its negative control."""

import importlib.util
import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from wrappers import BackupWarning

ROOT = Path(__file__).resolve().parents[1]


def load_example(name):
    """An example script as a module (examples/ is a folder of scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def double_integrator():
    return load_example("double_integrator")


@pytest.fixture(scope="module")
def pendulum():
    return load_example("pendulum_angle_limit")


def test_own_environment_is_registered_and_passes_check_env(double_integrator):
    env = gym.make(double_integrator.ENV_ID)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space m(in|ax)imum value is")  # unbounded p, v
        check_env(env.unwrapped)
    env.reset(options={"state": [0.99, 1.0]})  # 1.04 m after one step
    assert env.step(np.array([0.0]))[4]["cost"] == 1.0 and env.unwrapped.plant.evaluate_barrier([0.25, 0.0]) == 0.75
    # The backup's law is the exact zero-order hold's LQR: one step of the environment is the model's.
    state, action = np.array([0.3, -0.2]), np.array([0.5])
    assert np.allclose(env.unwrapped.transition(state, action), env.unwrapped.plant.rk4_step(state, action, 0.05, 50))


def test_own_environment_certified_filter_holds_where_the_unfiltered_and_the_bare_ecbf_breach(double_integrator):
    """Full acceleration at the wall: unfiltered it crosses the wall, the bare ECBF with poles too fast for the
    bound crosses the user barrier (0.8 m), the certified filter (the environment's backup) keeps it."""
    assert double_integrator.push_at_the_wall(gym.make(double_integrator.ENV_ID)) > 1.0
    assert double_integrator.push_at_the_wall(double_integrator.safe_double_integrator(backup=None)) > 0.85
    safe = double_integrator.safe_double_integrator()
    assert safe.backup_certificate is not None
    assert double_integrator.push_at_the_wall(safe) <= 0.8 - 1e-4  # the certificate's margin


def test_pendulum_model_is_the_environments_dynamics(pendulum):
    """The model written from the source against Pendulum-v1 itself: one step over a tiny dt is x + dt (f + g u)
    to O(dt^2), at states and torques across the range."""
    plant = pendulum.pendulum_plant()
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    env.dt = 1e-6
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-5.0, 5.0)]), np.array([rng.uniform(-2.0, 2.0)])
        env.state = x.copy()
        env.step(u)
        np.testing.assert_allclose((env.state - x) / env.dt, plant.dynamics(x, u), rtol=1e-5, atol=1e-4)


def test_pendulum_holds_its_angle_limit_under_a_push_at_the_torque_limit(pendulum):
    rows = pendulum.measure(scales=(4.0,), margins=(0.0, 1e-6), seeds=range(2), steps=200)
    by_key = {(row["filter"], row["integrator"], row["margin"]): row for row in rows}
    unfiltered = by_key[("none", "env", 0.0)]
    assert unfiltered["breached"] == unfiltered["episodes"] == 4 and unfiltered["excess"] > 1.0  # it falls
    bare = by_key[("ECBF", "env", 0.0)]
    # Without a margin the model mismatch and the float32 torque leave at most nanoradians beyond the limit...
    assert bare["excess"] < 1e-7 and bare["infeasible"] == 0
    for integrator in ("env", "model"):  # ... which a margin of a microradian covers
        held = by_key[("ECBF", integrator, 1e-6)]
        assert held["breached"] == 0 and held["excess"] < 0 and held["infeasible"] == 0


def test_pendulum_fast_poles_cost_more_than_any_small_margin(pendulum):
    """Poles -10 [1, 1.1] (|p| dt = 0.55): the sampled loop overshoots, the rows exceed the torque bound."""
    row = [r for r in pendulum.measure(scales=(10.0,), margins=(1e-6,), seeds=range(2), steps=100)
           if r["integrator"] == "model"][0]
    assert row["infeasible"] > 0 and row["breached"] > 0


def test_pendulum_table_writer(pendulum, tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# page\n")
    rows = pendulum.main(["--seeds", "1", "--steps", "5", "--scales", "4", "--margins", "0", "--write-docs",
                          str(page)])
    text = page.read_text()
    command = f"python examples/pendulum_angle_limit.py --seeds 1 --steps 5 --scales 4 --margins 0 --write-docs {page}"
    assert "<!-- pendulum:begin -->" in text and f"Written by `{command}`" in text  # the command as it was run
    assert "stepped by" in text and len(rows) == 3
    doc = json.loads((tmp_path / "data" / "pendulum.json").read_text())  # the block's document, beside the page
    assert doc["command"] == command and doc["parts"][0]["style"] == "text"


def test_pendulum_reads_its_state_and_checks_a_state_function(pendulum):
    plant = pendulum.pendulum_plant()
    safe = pendulum.safe_pendulum()
    safe.reset(seed=0, options=pendulum.RESET)
    by_function = pendulum.ECBFSafetyWrapper(gym.make("Pendulum-v1"), plant=plant, poles=[-4.0, -4.4],
                                             backup=None, state=lambda base: base.state)
    by_function.reset(seed=0, options=pendulum.RESET)
    assert np.array_equal(safe.filter(np.array([2.0]))[0], by_function.filter(np.array([2.0]))[0])
    for bad, message in ((lambda base: base.state[:1], r"state\(env.unwrapped\) must give shape \(2,\)"),
                         (lambda base: np.array([np.nan, 0.0]), "must give a finite state"),
                         (lambda base: "upright", "must give a real array")):
        env = gym.make("Pendulum-v1")
        env.reset(seed=0, options=pendulum.RESET)
        with pytest.raises(ValueError, match=message):  # read at construction already, once the state exists
            pendulum.ECBFSafetyWrapper(env, plant=plant, poles=[-4.0, -4.4], backup=None, state=bad)
    with pytest.raises(TypeError, match="state must be a function"):
        pendulum.ECBFSafetyWrapper(gym.make("Pendulum-v1"), plant=plant, poles=[-4.0, -4.4], state=[0.0, 0.0])
    nan_state = pendulum.safe_pendulum()
    nan_state.reset(seed=0, options=pendulum.RESET)
    nan_state.unwrapped.state = np.array([np.nan, 0.0])  # the default reading is checked too on a foreign env
    with pytest.raises(ValueError, match=r"env.unwrapped.state must give a finite state"):
        nan_state.step(np.array([0.0]))


def test_foreign_environment_errors_name_the_ways_out(pendulum):
    plant = pendulum.pendulum_plant()
    with pytest.raises(TypeError, match="plant=.*state=.*or use an environment that reveals its plant"):
        pendulum.ECBFSafetyWrapper(gym.make("Pendulum-v1"), poles=[-4.0, -4.4])
    with pytest.warns(BackupWarning, match="reveals no backup controller.*backup=None"):
        pendulum.ECBFSafetyWrapper(gym.make("Pendulum-v1"), plant=plant, poles=[-4.0, -4.4])
    from safe_envs import ElasticTwoLinkParams, elastic_two_link_plant

    two_inputs = elastic_two_link_plant(ElasticTwoLinkParams())  # for Pendulum-v1's one
    with pytest.raises(ValueError, match="one input per action entry"):
        pendulum.ECBFSafetyWrapper(gym.make("Pendulum-v1"), plant=two_inputs, poles=[-1.0] * 4, backup=None)


class RailWithoutPlant(gym.Env):
    """The double integrator written as plain Gymnasium: no plant, no backup, no sampled model revealed."""

    action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)
    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position_speed = np.array([-1.0, 0.0])
        return self.position_speed.copy(), {}

    def step(self, action):
        u = float(np.clip(action[0], -1.0, 1.0))
        p, v = self.position_speed
        self.position_speed = np.array([p + 0.05 * v + 0.5 * 0.05**2 * u, v + 0.05 * u])  # exact for held u
        return self.position_speed.copy(), 0.0, False, False, {}


def test_foreign_environment_certified_with_a_given_backup_and_sampled_model(double_integrator):
    from safe_envs import SampledModel
    from safe_envs.backup import CartSpringBackup

    plant = double_integrator.double_integrator_plant()
    backup = CartSpringBackup(plant, 0.05, 1.0)
    kwargs = dict(plant=plant, state=lambda base: base.position_speed, barrier=lambda x: 0.8 - x[0],
                  poles=[-3.0, -3.3])
    with pytest.raises(TypeError, match=r"no 'sampled_model'; give sampled_model=.*or backup=None"):
        double_integrator.ECBFSafetyWrapper(RailWithoutPlant(), backup=backup, **kwargs)
    highest = {}
    for name, settings in (("bare", dict(backup=None)),
                           ("certified", dict(backup=backup, sampled_model=SampledModel("zoh-linear", 0.05)))):
        safe = double_integrator.ECBFSafetyWrapper(RailWithoutPlant(), **kwargs, **settings)
        safe.reset()
        highest[name] = max(float(safe.step(np.array([1.0]))[0][0]) for _ in range(200))
    assert highest["bare"] > 0.85 and highest["certified"] <= 0.8 - 1e-4
