"""render_mode "rgb_array" / "human" of CartSpring-v0 and ElasticTwoLink-v0 (safe_envs.rendering)."""

import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import DependencyNotInstalled
from gymnasium.utils.env_checker import check_env

import safe_envs  # noqa: F401
from safe_envs import CartSpringEnv, ElasticTwoLinkEnv, rendering

try:
    import pygame  # noqa: F401
except ImportError:  # the render extra: the tests that draw are skipped, the one for its absence still runs
    pygame = None
needs_pygame = pytest.mark.skipif(pygame is None, reason="pygame (the render extra) is not installed")

ENV_IDS = ["CartSpring-v0", "ElasticTwoLink-v0"]


@pytest.fixture
def headless(monkeypatch):
    """No real window: SDL's dummy video driver, for human mode."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def make(env_id, **kwargs):
    return gym.make(env_id, **kwargs).unwrapped


def arm_state(theta1, theta2, motors=None):
    state = np.zeros(8)
    state[:2] = theta1, theta2
    state[2:4] = (theta1, theta2) if motors is None else motors
    return state


def is_limit_red(pixel):
    r, g, b = (int(c) for c in pixel)
    return r > 150 and g < 90 and b < 90


def is_reddish(pixel):
    r, g, b = (int(c) for c in pixel)
    return r > 200 and r - g > 20 and r - b > 20


def red_columns(row):
    return np.flatnonzero([is_limit_red(p) for p in row])


@needs_pygame
@pytest.mark.parametrize("env_id, shape", [("CartSpring-v0", (220, 800, 3)), ("ElasticTwoLink-v0", (500, 500, 3))])
def test_rgb_array_shape_and_dtype(env_id, shape):
    env = make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == shape and frame.dtype == np.uint8
    assert frame.min() < 100 and frame.max() == 255  # something is drawn on the white background
    env.close()


@needs_pygame
def test_cart_image_changes_with_state():
    env = make("CartSpring-v0", render_mode="rgb_array")
    env.reset(seed=0)
    at_rest = env.render()
    env.reset(options={"state": [0.4, 1.0, 1.7, 0, 0, 0]})
    moved = env.render()
    assert not np.array_equal(at_rest, moved)
    # Rendering is a function of the state: the same state draws the same picture.
    env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), at_rest)


@needs_pygame
def test_arm_image_changes_with_state():
    env = make("ElasticTwoLink-v0", render_mode="rgb_array")
    env.reset(options={"state": arm_state(-np.pi, 0.0)})
    upright = env.render()
    env.reset(options={"state": arm_state(-2.5, 1.0)})
    bent = env.render()
    assert not np.array_equal(upright, bent)
    env.reset(options={"state": arm_state(-2.5, 1.0, motors=(-2.2, 1.3))})
    assert not np.array_equal(bent, env.render())  # the motor angles are drawn too


@needs_pygame
def test_cart_force_arrow_follows_last_action():
    env = make("CartSpring-v0", render_mode="rgb_array")
    env.reset(seed=0)
    np.testing.assert_array_equal(env.last_action, [0.0])

    def orange_pixels(frame):
        r, g, b = (frame[..., i].astype(int) for i in range(3))
        return int(np.sum((r > 200) & (g > 100) & (g < 160) & (b < 60)))

    assert orange_pixels(env.render()) == 0
    env.step(np.array([99.0]))  # clipped to max_force
    np.testing.assert_array_equal(env.last_action, [env.max_force])
    assert orange_pixels(env.render()) > 50
    env.reset(seed=0)
    np.testing.assert_array_equal(env.last_action, [0.0])


@needs_pygame
@pytest.mark.parametrize("x3_max", [2.0, 5.0])
def test_cart_limit_line_position(x3_max):
    env = make("CartSpring-v0", render_mode="rgb_array", x3_max=x3_max, x3_target=min(1.5, x3_max - 0.5))
    env.reset(seed=0)
    frame = env.render()
    expected = env._render_layout.x_to_px(x3_max)
    columns = red_columns(frame[5])  # a row above the carts
    assert columns.size > 0 and abs(columns.mean() - expected) <= 2.0
    # The forbidden side beyond the line is shaded, the allowed side is not.
    assert is_reddish(frame[5, int(expected) + 10]) and tuple(frame[5, int(expected) - 10]) == (255, 255, 255)
    # The whole range -1 .. x3_max + 1 m for the last cart is in view.
    layout = env._render_layout
    assert 0 <= layout.x_to_px(-1.0) and layout.x_to_px(x3_max + 1.0) <= layout.width


@needs_pygame
def test_cart_limit_line_moves_with_x3_max():
    found = []
    for x3_max in (2.0, 5.0):
        env = make("CartSpring-v0", render_mode="rgb_array", x3_max=x3_max, x3_target=1.0)
        env.reset(seed=0)
        found.append(red_columns(env.render()[5]).mean())
    # With the same left edge (set by x3_target and the carts), a larger limit is further right.
    assert found[1] > found[0] + 20


@needs_pygame
@pytest.mark.parametrize("n_carts", [1, 2, 5])
def test_cart_any_number_of_carts(n_carts):
    env = make("CartSpring-v0", render_mode="rgb_array", masses=(1.0,) * n_carts)
    env.reset(seed=0)
    env.step(np.array([1.0]))
    assert env.render().shape == (220, 800, 3)


@needs_pygame
@pytest.mark.parametrize("p2y_min", [-1.0, -0.4])
def test_arm_forbidden_region_is_visible(p2y_min):
    env = make("ElasticTwoLink-v0", render_mode="rgb_array", p2y_min=p2y_min)
    env.reset(options={"state": arm_state(-2.5, 1.0)})
    frame = env.render()
    row = env._render_layout.limit_row
    assert abs(row - (250 - p2y_min * env._render_layout.scale)) < 1e-9
    assert is_reddish(frame[int(row) + 15, 5])  # below the limit, left edge, away from the arm
    assert tuple(frame[int(row) - 15, 5]) == (255, 255, 255)  # above it: background
    rows = np.flatnonzero([is_limit_red(frame[r, 5]) for r in range(frame.shape[0])])
    assert rows.size > 0 and abs(rows.mean() - row) <= 2.0


@needs_pygame
def test_arm_end_effector_drawn_where_the_env_says():
    env = make("ElasticTwoLink-v0", render_mode="rgb_array")
    env.reset(options={"state": arm_state(-2.5, 1.0)})
    frame = env.render()
    col, row = (int(round(c)) for c in env._render_layout.to_px(*env.end_effector()))
    np.testing.assert_array_equal(frame[row, col], rendering.END_EFFECTOR_BLUE)


@needs_pygame
@pytest.mark.parametrize("env_id, every", [("CartSpring-v0", 4), ("ElasticTwoLink-v0", 40)])
def test_human_mode_headless(headless, env_id, every):
    import pygame

    env = make(env_id, render_mode="human")
    assert env.metadata["render_modes"] == ["human", "rgb_array"] and env.metadata["render_fps"] > 0
    assert env._render_every == every == rendering.steps_per_frame(env.metadata["render_fps"], env.dt)
    calls = []
    real_render = env.render
    env.render = lambda: calls.append(env._step_count) or real_render()
    env.reset(seed=0)
    assert calls == [0]  # reset draws
    assert pygame.display.get_init() and pygame.display.get_surface() is not None
    for _ in range(2 * every + 1):
        env.step(env.action_space.sample() * 0.01)
    assert calls == [0, every, 2 * every]  # step draws at the frame rate, not every step
    assert real_render() is None
    env.close()
    assert not pygame.display.get_init()
    env.close()  # closing twice is harmless


@needs_pygame
def test_human_mode_draws_the_last_step_of_an_episode(headless):
    env = make("CartSpring-v0", render_mode="human", horizon=0.015)  # 3 steps, fewer than a frame
    calls = []
    real_render = env.render
    env.render = lambda: calls.append(env._step_count) or real_render()
    env.reset(seed=0)
    truncated = False
    while not truncated:
        *_, truncated, _ = env.step(np.zeros(1))
    assert calls == [0, 3]
    env.close()


@pytest.mark.parametrize("env_cls", [CartSpringEnv, ElasticTwoLinkEnv])
@pytest.mark.parametrize("mode", ["ansi", "rgb_array_list", "rgb"])
def test_invalid_render_mode_raises(env_cls, mode):
    with pytest.raises(ValueError, match="render_mode"):
        env_cls(render_mode=mode)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_invalid_render_mode_raises_through_make(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gym.make's own warning about the mode
        with pytest.raises(ValueError, match="render_mode"):
            gym.make(env_id, render_mode="ansi")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_without_mode_warns_and_returns_none(env_id):
    env = make(env_id)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    env.close()


@needs_pygame
@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("mode", [None, "rgb_array", "human"])
def test_check_env_passes_with_rendering(headless, env_id, mode):
    """check_env renders the env in its own mode and makes one per declared mode (human included)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's advice on unbounded / unnormalised boxes
        check_env(make(env_id, render_mode=mode))


@needs_pygame
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_after_close_reopens(env_id):
    env = make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    env.close()
    env.close()
    np.testing.assert_array_equal(env.render(), first)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_missing_pygame_names_the_extra(monkeypatch, env_id):
    monkeypatch.setitem(sys.modules, "pygame", None)  # `import pygame` now raises ImportError
    env = make(env_id, render_mode="rgb_array")  # making the env does not need pygame
    env.reset(seed=0)
    env.step(env.action_space.sample() * 0.0)
    with pytest.raises(DependencyNotInstalled, match=r'pip install "ecbf-safe-control\[render\]"'):
        env.render()
    env.close()
    plain = make(env_id)  # and without rendering nothing touches pygame
    plain.reset(seed=0)
    plain.step(plain.action_space.sample() * 0.0)
