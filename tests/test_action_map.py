"""The filter under action wrappers (RescaleAction, ClipAction, others refused), its numeric infos and its record at
reset (wrappers/action_map.py, wrappers/filter_record.py).

Each safety claim stands beside its negative control: the same push through the same wrapper with the map ignored
(the filter reading the wrapper's units as the plant's), or without the certificate, breaches.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import ClipAction, RescaleAction, StickyAction, TransformAction

import safe_envs  # noqa: F401 - registers the environments
import wrappers.safety_filter as safety_filter
from safe_envs.paper import CART_SPRING_POLES, ELASTIC_TWO_LINK_POLES
from wrappers import ECBFSafetyVectorWrapper, ECBFSafetyWrapper, ModelMismatchWarning
from wrappers.action_map import ActionMap, ActionMapError, action_map_of
from wrappers.filter_record import STATUS_CODES, STATUS_NAMES, numeric_record, status_code

CART_POLES = list(CART_SPRING_POLES)
ARM_POLES = list(ELASTIC_TWO_LINK_POLES)


def lowest_barrier(env, action, steps: int) -> float:
    env.reset(seed=0)
    return min(float(env.step(np.array(action))[4]["barrier"]) for _ in range(steps))


def blind_to_wrappers(monkeypatch):
    """The filter as it was before it read the wrappers: the outermost action space taken as the plant's input."""
    def identity(env, owner):
        space = env.action_space
        return ActionMap(np.ones(space.shape), np.zeros(space.shape), np.asarray(space.low, dtype=float),
                         np.asarray(space.high, dtype=float))
    monkeypatch.setattr(safety_filter, "action_map_of", identity)


@pytest.mark.slow
def test_rescale_action_under_the_filter_is_composed_and_holds_where_ignoring_it_breaches(monkeypatch):
    # The case: +-10 is 5 N; a filter that reads it as newtons brakes with half the force it plans with.
    def make():
        return ECBFSafetyWrapper(RescaleAction(gym.make("CartSpring-v0"), -10.0, 10.0), poles=CART_POLES)

    safe = make()
    assert np.array_equal(safe.action_map.scale, [0.5]) and safe.action_map.wrappers == ("RescaleAction",)
    assert lowest_barrier(safe, [10.0], 3000) >= 0.0
    _, _, _, _, info = safe.step(np.array([10.0]))
    record = info["safety_filter"]
    np.testing.assert_allclose(record["plant_input"], 0.5 * record["u_safe"], rtol=1e-15)
    assert record["intervened"] and abs(record["plant_input"][0]) <= 5.0
    with monkeypatch.context() as patch:
        blind_to_wrappers(patch)
        blind = make()
        # The mismatch monitor sees that the plant gets half the force planned (and the backup then holds the
        # limit); blinded to that too, the filter is the negative control.
        blind.backup_certificate.MISMATCH_TOLERANCE = np.inf
        assert lowest_barrier(blind, [10.0], 3000) < -1e-3
        watched = make()
        with pytest.warns(ModelMismatchWarning):
            assert lowest_barrier(watched, [10.0], 3000) >= 0.0


@pytest.mark.parametrize("backup", ["auto", None], ids=["certified", "bare"])
@pytest.mark.slow
def test_an_untouched_action_goes_down_exactly_as_the_policy_gave_it(backup):
    safe = ECBFSafetyWrapper(RescaleAction(gym.make("ElasticTwoLink-v0"), -1.0, 1.0), poles=ARM_POLES,
                             backup=backup)
    safe.reset(seed=0)
    action = np.array([0.1, -0.05])
    _, _, _, _, info = safe.step(action)
    assert not info["safety_filter"]["intervened"]
    np.testing.assert_array_equal(info["safety_filter"]["u_safe"], action)
    np.testing.assert_array_equal(info["safety_filter"]["plant_input"], 600.0 * action)


@pytest.mark.slow
def test_clip_action_under_the_filter_is_the_box_and_holds_where_the_bare_ecbf_falls():
    # ClipAction's space is Box(-inf, inf): the filter must still project into the arm's +-600 N m.
    certified = ECBFSafetyWrapper(ClipAction(gym.make("ElasticTwoLink-v0")), poles=ARM_POLES)
    assert np.array_equal(certified.action_map.low, [-600.0, -600.0])
    assert certified.action_map.identity
    assert lowest_barrier(certified, [1e6, 1e6], 3000) >= 0.0
    bare = ECBFSafetyWrapper(ClipAction(gym.make("ElasticTwoLink-v0")), poles=ARM_POLES, backup=None)
    assert lowest_barrier(bare, [1e6, 1e6], 3000) < -0.1  # negative control: no certificate, the arm falls


def test_unbounded_actions_under_a_certificate_are_refused_and_the_bare_ecbf_takes_them(monkeypatch):
    # What ClipAction looked like to the filter before: an unbounded box.
    with monkeypatch.context() as patch:
        blind_to_wrappers(patch)
        with pytest.raises(ValueError, match="finite action bounds.*backup=None"):
            ECBFSafetyWrapper(ClipAction(gym.make("ElasticTwoLink-v0")), poles=ARM_POLES)
        ECBFSafetyWrapper(ClipAction(gym.make("ElasticTwoLink-v0")), poles=ARM_POLES, backup=None)


@pytest.mark.parametrize("wrapper", [
    lambda env: TransformAction(env, lambda a: 2.0 * a, env.action_space),
    lambda env: StickyAction(env, 0.5),
], ids=["TransformAction", "StickyAction"])
def test_action_wrappers_the_filter_cannot_invert_are_refused(wrapper):
    with pytest.raises(ActionMapError, match="put the filter directly on the environment"):
        ECBFSafetyWrapper(wrapper(gym.make("CartSpring-v0")), poles=CART_POLES)


class ResizedActions(gym.Wrapper):
    """Not an ActionWrapper, yet it changes the action space (and, presumably, what an action means)."""

    def __init__(self, env):
        super().__init__(env)
        self.action_space = gym.spaces.Box(-1.0, 1.0, env.action_space.shape)


class Subtle(RescaleAction):
    """A RescaleAction whose action() is not its bounds' affine map."""

    def action(self, action):
        return super().action(action) ** 3 / 25.0


@pytest.mark.parametrize("wrapper", [ResizedActions, lambda env: Subtle(env, -1.0, 1.0)],
                         ids=["resized space", "RescaleAction subclass"])
def test_wrappers_that_change_actions_otherwise_are_refused(wrapper):
    with pytest.raises(ActionMapError, match="above"):
        ECBFSafetyWrapper(wrapper(gym.make("CartSpring-v0")), poles=CART_POLES)


def test_the_composed_map_is_what_the_wrappers_themselves_compute():
    """Against the wrappers' own action() chain, on random stacks of rescalings and clippings."""
    rng = np.random.default_rng(3)
    for _ in range(30):
        env = gym.make("ElasticTwoLink-v0")
        for _ in range(rng.integers(1, 4)):
            if rng.random() < 0.3 or not np.isfinite(env.action_space.low).all():  # Rescale needs a finite box
                env = ClipAction(env) if np.isfinite(env.action_space.low).all() else env
            else:
                low = rng.uniform(-5.0, 0.0, 2)
                env = RescaleAction(env, low, low + rng.uniform(0.1, 5.0, 2))
        action_map = action_map_of(env)
        outer = env.action_space
        for _ in range(5):
            a = rng.uniform(np.where(np.isfinite(outer.low), outer.low, -3.0),
                            np.where(np.isfinite(outer.high), outer.high, 3.0))
            expected, level = a, env
            while isinstance(level, gym.Wrapper):
                expected = level.action(expected) if isinstance(level, gym.ActionWrapper) else expected
                level = level.env
            np.testing.assert_allclose(np.clip(action_map.to_plant(a), action_map.low, action_map.high), expected,
                                       rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(action_map.to_action(action_map.to_plant(a)), a, rtol=1e-12, atol=1e-12)


def test_rescale_action_above_the_filter_is_harmless_and_the_same_push_unfiltered_breaches():
    above = RescaleAction(ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=CART_POLES), -1.0, 1.0)
    assert lowest_barrier(above, [1.0], 3000) >= 0.0
    assert lowest_barrier(RescaleAction(gym.make("CartSpring-v0"), -1.0, 1.0), [1.0], 3000) < 0.0


def test_the_vector_filter_composes_the_sub_environments_rescaling_as_the_single_filter_does():
    def make():
        return RescaleAction(gym.make("CartSpring-v0"), -1.0, 1.0)

    vector = ECBFSafetyVectorWrapper(gym.vector.SyncVectorEnv([make, make]), poles=CART_POLES)
    single = ECBFSafetyWrapper(make(), poles=CART_POLES)
    vector.reset(seed=0)
    single.reset(seed=0)
    for _ in range(1500):
        _, _, _, _, info = vector.step(np.ones((2, 1), dtype=np.float32))
        _, _, _, _, single_info = single.step(np.ones(1, dtype=np.float32))
    np.testing.assert_allclose(info["safety_filter"]["u_safe"][0], single_info["safety_filter"]["u_safe"],
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(info["safety_filter"]["plant_input"], 5.0 * info["safety_filter"]["u_safe"])
    assert info["safety_filter"]["intervened"].all() and (info["barrier"] >= 0.0).all()
    def different():  # the same outer space over another box
        return RescaleAction(gym.make("CartSpring-v0", max_force=4.0), -1.0, 1.0)

    with pytest.raises(ValueError, match="one action map"):
        ECBFSafetyVectorWrapper(gym.vector.SyncVectorEnv([make, different]), poles=CART_POLES)


@pytest.mark.slow
def test_infos_are_numpy_scalars_and_the_flat_record_has_a_dtype_everywhere():
    safe = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=ARM_POLES)
    _, reset_info = safe.reset(seed=0)
    _, _, _, _, info = safe.step(np.array([600.0, 600.0]))
    for key in ("cost", "barrier", "time"):
        assert type(info[key]) is np.float64 and type(reset_info[key]) is np.float64
    flat = numeric_record(info["safety_filter"])
    assert set(flat) == {f"safety_filter_{field}" for field in info["safety_filter"]}
    assert all(hasattr(value, "dtype") for value in flat.values())
    assert flat["safety_filter_status"] == STATUS_CODES[info["safety_filter"]["status"]]
    flat_env = ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=ARM_POLES, flat_info=True)
    flat_env.reset(seed=0)
    _, _, _, _, flat_info = flat_env.step(np.array([600.0, 600.0]))
    assert "safety_filter" not in flat_info
    for key, value in flat.items():
        np.testing.assert_array_equal(flat_info[key], value)
        assert flat_info[key].dtype == value.dtype
    with pytest.raises(TypeError, match="flat_info must be a bool"):
        ECBFSafetyWrapper(gym.make("ElasticTwoLink-v0"), poles=ARM_POLES, flat_info="yes")


def test_status_codes_name_every_status_and_refuse_others():
    assert [status_code(name) for name in STATUS_NAMES] == list(range(len(STATUS_NAMES)))
    assert status_code("fallback: PIQP_MAX_ITER_REACHED") == STATUS_CODES["fallback"]
    with pytest.raises(ValueError, match="status must be one of"):
        status_code("optimal")


@pytest.mark.parametrize("backup", ["auto", None], ids=["certified", "bare"])
def test_the_record_at_reset_has_the_fields_shapes_and_types_of_a_step(backup):
    safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=CART_POLES, backup=backup)
    _, reset_info = safe.reset(seed=0)
    _, _, _, _, step_info = safe.step(np.array([1.0]))
    at_reset, at_step = reset_info["safety_filter"], step_info["safety_filter"]
    assert list(at_reset) == list(at_step)
    for field in at_step:
        assert type(at_reset[field]) is type(at_step[field]), field
        assert np.shape(at_reset[field]) == np.shape(at_step[field]), field
    assert at_reset["status"] == "reset" and not at_reset["intervened"] and np.isnan(at_reset["u_safe"]).all()
    np.testing.assert_allclose(at_reset["barriers"], [reset_info["barrier"]])
    if backup is not None:
        assert at_reset["certified"] is True
        outside = np.array([0.0, 0.0, 3.2, 0.0, 0.0, 1.0])  # beyond x3 <= 3.15: no certified trajectory
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _, uncertified = safe.reset(options={"state": outside})
        assert uncertified["safety_filter"]["certified"] is False


@pytest.mark.parametrize("mode", [gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.SAME_STEP])
def test_vector_infos_keep_the_record_across_autoresets(mode):
    def make():
        return ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=0.02), poles=CART_POLES)

    envs = gym.vector.SyncVectorEnv([make, make, make], autoreset_mode=mode)
    _, infos = envs.reset(seed=0)
    assert (infos["safety_filter"]["status"] == "reset").all()
    all_reset_steps = 0
    for _ in range(12):  # episodes of 4 steps: every environment ends and resets together
        _, _, terminations, truncations, infos = envs.step(np.ones((3, 1)))
        assert infos["_safety_filter"].all()
        all_reset_steps += bool((infos["safety_filter"]["status"] == "reset").all())
        if mode == gym.vector.AutoresetMode.SAME_STEP and truncations.all():
            # the step's own record goes with the final observation; the info is the reset's
            assert (infos["final_info"]["safety_filter"]["status"] != "reset").all()
    # next step: the steps after the 4th and the 9th reset everything; same step: the 4th, 8th and 12th do
    assert all_reset_steps == (2 if mode == gym.vector.AutoresetMode.NEXT_STEP else 3)


def test_the_vector_filter_reports_at_reset_too():
    vector = ECBFSafetyVectorWrapper(gym.make_vec("CartSpring-v0", 3, vectorization_mode="sync"), poles=CART_POLES)
    _, infos = vector.reset(seed=0)
    _, _, _, _, step_infos = vector.step(np.ones((3, 1)))
    assert set(infos["safety_filter"]) == set(step_infos["safety_filter"])
    assert (infos["safety_filter"]["status"] == "reset").all() and infos["safety_filter"]["certified"].all()
    for field, value in step_infos["safety_filter"].items():
        assert np.shape(infos["safety_filter"][field]) == np.shape(value), field


@pytest.mark.slow
def test_torchrl_reads_cost_and_barrier_of_the_filtered_environment():
    """The issue's call: torchrl's default reader on the nested record (it reads only the keys it is given)."""
    pytest.importorskip("torchrl")
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    env = GymWrapper(ECBFSafetyWrapper(gym.make("CartSpring-v0", horizon=0.1), poles=CART_POLES))
    env.set_info_dict_reader(default_info_dict_reader(["cost", "barrier"]))
    rollout = env.rollout(10)
    assert rollout["next", "barrier"].dtype.is_floating_point and (rollout["next", "cost"] == 0).all()
