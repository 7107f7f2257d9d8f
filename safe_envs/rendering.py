"""Pygame drawing for CartSpring-v0 and ElasticTwoLink-v0 (``render_mode`` "human" or "rgb_array").

pygame is an optional dependency (the ``render`` extra) and is imported only when a frame is drawn, so the
environments themselves work without it. :class:`PygameCanvas` owns the surface / window / clock of one
environment; :func:`draw_cart_spring` and :func:`draw_elastic_two_link` paint one frame on a surface. Drawing is
done directly in pixel coordinates, y down; the ``*Layout`` classes hold the world-to-pixel maps (y up in the
world), so that tests can locate what was drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.error import DependencyNotInstalled

__all__ = [
    "CartSpringLayout",
    "ElasticTwoLinkLayout",
    "PygameCanvas",
    "draw_cart_spring",
    "draw_elastic_two_link",
    "import_pygame",
    "steps_per_frame",
    "validated_render_mode",
    "warn_no_render_mode",
]

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
LIMIT_RED = (210, 30, 30)
FORBIDDEN_SHADE = (255, 215, 215)
TARGET_GREEN = (30, 150, 60)
CART_FILL = (90, 130, 200)
LAST_CART_FILL = (40, 70, 140)
SPRING_GREY = (80, 80, 80)
FORCE_ORANGE = (235, 130, 20)
LINK_TEAL = (0, 204, 204)
JOINT_YELLOW = (204, 204, 0)
MOTOR_MAGENTA = (170, 40, 170)
END_EFFECTOR_BLUE = (20, 40, 120)


def import_pygame():
    """pygame and pygame.gfxdraw, or :class:`gymnasium.error.DependencyNotInstalled` naming the extra."""
    try:
        import pygame
        from pygame import gfxdraw
    except ImportError as e:
        raise DependencyNotInstalled(
            'pygame is not installed, run `pip install "ecbf-safe-control[render]"`'
        ) from e
    return pygame, gfxdraw


def validated_render_mode(render_mode: str | None, render_modes: Sequence[str]) -> str | None:
    """``render_mode`` if it is None or one of ``render_modes`` (an env's ``metadata["render_modes"]``)."""
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode must be None or one of {list(render_modes)}; got {render_mode!r}")
    return render_mode


def warn_no_render_mode(env_id: str) -> None:
    """Gymnasium's warning for ``render()`` on an environment made without a render mode."""
    gym.logger.warn(
        "You are calling render method without specifying any render mode. You can specify the render_mode at "
        f'initialization, e.g. gym.make("{env_id}", render_mode="rgb_array")'
    )


def steps_per_frame(fps: float, dt: float) -> int:
    """Environment steps between two frames in human mode, so that frames come at ``fps`` of simulated time."""
    return max(1, int(round(1.0 / (fps * dt))))


class PygameCanvas:
    """The surface (rgb_array) or window (human) of one environment, with its clock.

    Created lazily at the first :meth:`draw`, so a missing pygame surfaces only when a frame is requested.
    """

    def __init__(self, render_mode: str, size: tuple[int, int], fps: float, caption: str = ""):
        if render_mode not in ("human", "rgb_array"):
            raise ValueError(f"render_mode must be 'human' or 'rgb_array'; got {render_mode!r}")
        self.render_mode = render_mode
        self.size = (int(size[0]), int(size[1]))
        self.fps = fps
        self.caption = caption
        self.screen = None
        self.clock = None

    def draw(self, paint: Callable[[Any], None]) -> np.ndarray | None:
        """Call ``paint(surface)`` on a cleared surface and show it: None in human mode, else an (H, W, 3) uint8."""
        pygame, _ = import_pygame()
        if self.screen is None:
            if self.render_mode == "human":
                pygame.display.init()
                pygame.display.set_caption(self.caption)
                self.screen = pygame.display.set_mode(self.size)
            else:
                self.screen = pygame.Surface(self.size)
            self.clock = pygame.time.Clock()
        self.screen.fill(WHITE)
        paint(self.screen)
        if self.render_mode == "human":
            pygame.event.pump()
            pygame.display.flip()
            self.clock.tick(self.fps)
            return None
        return np.transpose(np.array(pygame.surfarray.pixels3d(self.screen), dtype=np.uint8), axes=(1, 0, 2))

    def close(self) -> None:
        """Release the window (human mode) or drop the surface; safe to call more than once."""
        if self.screen is not None and self.render_mode == "human":
            import pygame

            pygame.display.quit()
            pygame.quit()
        self.screen = None
        self.clock = None


# ---------------------------------------------------------------------------------------------------- CartSpring


@dataclass(frozen=True)
class CartSpringLayout:
    """World-to-pixel map of the cart-spring picture.

    The model's springs have zero rest length (all carts start at 0), so the picture spreads the carts out: the
    last cart is drawn at its true position x_N, cart i at ``x_i - (N - i) * spacing``. The limit ``x3_max`` and
    the target ``x3_target``, which concern the last cart, are therefore at their true positions. The window
    shows the last cart's positions from about ``min(0, x3_target, x3_max) - 1`` to ``max(...) + 1`` [m], plus
    room on the left for the other carts.
    """

    n_carts: int
    x3_max: float
    x3_target: float
    width: int = 800
    height: int = 220
    spacing: float = 1.0  # visual rest length between cart centres [m]
    cart_width: float = 0.45  # [m]

    @property
    def world_left(self) -> float:
        return min(0.0, self.x3_target, self.x3_max) - 1.0 - (self.n_carts - 1) * self.spacing

    @property
    def world_right(self) -> float:
        return max(0.0, self.x3_target, self.x3_max) + 1.0

    @property
    def scale(self) -> float:
        """Pixels per metre."""
        return self.width / (self.world_right - self.world_left)

    @property
    def track_y(self) -> int:
        """Pixel row of the track (the carts' wheels rest on it)."""
        return int(round(0.72 * self.height))

    def x_to_px(self, x: float) -> float:
        return (x - self.world_left) * self.scale

    def drawn_position(self, state: np.ndarray, cart: int) -> float:
        """Where cart ``cart`` (0-based) is drawn [m, picture coordinates]."""
        return float(state[cart]) - (self.n_carts - 1 - cart) * self.spacing


def _zigzag(start: tuple[float, float], end: tuple[float, float], coils: int, amplitude: float) -> list:
    """Points of a spring from ``start`` to ``end`` (horizontal), straight leads at both ends."""
    (x0, y), (x1, _) = start, end
    length = x1 - x0
    lead = 0.15 * length
    points = [(x0, y), (x0 + lead, y)]
    n = 2 * coils
    for j in range(n):
        points.append((x0 + lead + (j + 0.5) * (length - 2 * lead) / n, y + (amplitude if j % 2 == 0 else -amplitude)))
    points += [(x1 - lead, y), (x1, y)]
    return points


def _arrow(pygame, surface, start: tuple[float, float], end: tuple[float, float], color, width: int = 4) -> None:
    """A straight arrow from ``start`` to ``end`` [px] with a filled head."""
    start_v, end_v = pygame.math.Vector2(start), pygame.math.Vector2(end)
    direction = end_v - start_v
    if direction.length() < 1.0:
        return
    direction = direction.normalize()
    head = min(12.0, 0.6 * (end_v - start_v).length())
    base = end_v - direction * head
    normal = pygame.math.Vector2(-direction.y, direction.x) * head * 0.55
    pygame.draw.line(surface, color, start_v, base, width)
    pygame.draw.polygon(surface, color, [end_v, base + normal, base - normal])


def draw_cart_spring(surface, layout: CartSpringLayout, state: np.ndarray, force: float, max_force: float) -> None:
    """One frame of CartSpring-v0: track, forbidden region beyond x3_max, target marker, carts, springs, force."""
    pygame, gfxdraw = import_pygame()
    width, height = layout.width, layout.height
    track_y = layout.track_y
    cart_w = layout.cart_width * layout.scale
    cart_h = float(np.clip(0.6 * cart_w, 16, 60))
    wheel_r = max(3, int(round(0.12 * cart_h)))
    cart_bottom = track_y - 2 * wheel_r
    cart_top = cart_bottom - cart_h
    mid_y = cart_bottom - cart_h / 2

    # Forbidden region for the last cart's centre and its limit line.
    limit_px = layout.x_to_px(layout.x3_max)
    if limit_px < width:
        left = max(0, int(round(limit_px)))
        pygame.draw.rect(surface, FORBIDDEN_SHADE, pygame.Rect(left, 0, width - left, height))
    pygame.draw.line(surface, LIMIT_RED, (round(limit_px), 0), (round(limit_px), height), 3)

    # Track.
    pygame.draw.line(surface, BLACK, (0, track_y), (width, track_y), 2)

    # Target marker: a tick across the track and a triangle pointing at it from below.
    target_px = layout.x_to_px(layout.x3_target)
    pygame.draw.line(surface, TARGET_GREEN, (target_px, track_y - 8), (target_px, track_y + 8), 3)
    tri_top = track_y + 10
    gfxdraw.filled_polygon(
        surface, [(target_px, tri_top), (target_px - 8, tri_top + 14), (target_px + 8, tri_top + 14)], TARGET_GREEN
    )

    centres = [layout.x_to_px(layout.drawn_position(state, i)) for i in range(layout.n_carts)]

    # Springs between neighbouring carts' facing sides.
    for i in range(layout.n_carts - 1):
        start, end = (centres[i] + cart_w / 2, mid_y), (centres[i + 1] - cart_w / 2, mid_y)
        if end[0] - start[0] > 4:
            pygame.draw.lines(surface, SPRING_GREY, False, _zigzag(start, end, 6, 0.22 * cart_h), 2)
        else:  # the carts overlap in the picture: just join them
            pygame.draw.line(surface, SPRING_GREY, start, end, 2)

    # Carts (the last one, the constrained one, darker; outlined red when it is beyond the limit).
    for i, centre in enumerate(centres):
        last = i == layout.n_carts - 1
        rect = pygame.Rect(0, 0, max(2, round(cart_w)), round(cart_h))
        rect.midbottom = (round(centre), round(cart_bottom))
        pygame.draw.rect(surface, LAST_CART_FILL if last else CART_FILL, rect, border_radius=3)
        violating = last and state[i] > layout.x3_max
        pygame.draw.rect(surface, LIMIT_RED if violating else BLACK, rect, 3 if violating else 1, border_radius=3)
        for dx in (-0.3 * cart_w, 0.3 * cart_w):
            centre_wheel = (int(round(centre + dx)), int(round(track_y - wheel_r)))
            gfxdraw.aacircle(surface, *centre_wheel, wheel_r, BLACK)
            gfxdraw.filled_circle(surface, *centre_wheel, wheel_r, BLACK)

    # Force on cart 1, above it: full bound = 2 cart widths.
    if max_force > 0 and abs(force) > 1e-9:
        length = float(np.clip(force / max_force, -1.0, 1.0)) * max(2 * cart_w, 40)
        y = cart_top - 12
        _arrow(pygame, surface, (centres[0], y), (centres[0] + length, y), FORCE_ORANGE)


# ------------------------------------------------------------------------------------------------ ElasticTwoLink


@dataclass(frozen=True)
class ElasticTwoLinkLayout:
    """World-to-pixel map of the two-link picture: the pivot at the centre, the reach plus a margin in view."""

    link_length_1: float
    link_length_2: float
    p2y_min: float
    size: int = 500

    @property
    def scale(self) -> float:
        """Pixels per metre."""
        return self.size / (2 * (self.link_length_1 + self.link_length_2 + 0.2))

    def to_px(self, x: float, y: float) -> tuple[float, float]:
        """Pixel (column, row) of the world point (x, y) [m], y up, the pivot at the origin."""
        return self.size / 2 + x * self.scale, self.size / 2 - y * self.scale

    @property
    def limit_row(self) -> float:
        """Pixel row of the line y = p2y_min."""
        return self.to_px(0.0, self.p2y_min)[1]


def _direction(angle_from_down: float) -> np.ndarray:
    """Unit vector (world, y up) at ``angle_from_down`` [rad] from the downward vertical, counter-clockwise."""
    return np.array([np.sin(angle_from_down), -np.cos(angle_from_down)])


def _link_polygon(layout: ElasticTwoLinkLayout, start: np.ndarray, angle: float, length: float) -> list:
    """Corners [px] of a link of half-width 0.1 m from ``start`` [m] along ``angle`` (from the downward vertical)."""
    along, across = _direction(angle), _direction(angle + np.pi / 2) * 0.1
    corners = [start + across, start + along * length + across, start + along * length - across, start - across]
    return [layout.to_px(*c) for c in corners]


def _motor_dial(pygame, surface, layout, joint: np.ndarray, link_angle: float, motor_angle: float) -> None:
    """The motor angle at a joint: a ring with a needle at ``motor_angle``, and an arc on the ring from the link's
    direction to the needle (the twist of the series spring, link minus motor angle)."""
    ring, needle_length = 0.2, 0.3  # [m]
    centre = layout.to_px(*joint)
    pygame.draw.circle(surface, MOTOR_MAGENTA, centre, ring * layout.scale, 2)
    twist = motor_angle - link_angle
    if abs(twist) > 1e-3:
        angles = link_angle + np.linspace(0.0, twist, max(2, int(abs(twist) / 0.05) + 2))
        points = [layout.to_px(*(joint + _direction(a) * ring)) for a in angles]
        pygame.draw.lines(surface, MOTOR_MAGENTA, False, points, 5)
    needle = layout.to_px(*(joint + _direction(motor_angle) * needle_length))
    pygame.draw.line(surface, MOTOR_MAGENTA, centre, needle, 3)


def draw_elastic_two_link(surface, layout: ElasticTwoLinkLayout, state: np.ndarray) -> None:
    """One frame of ElasticTwoLink-v0: forbidden region y < p2y_min, links, joints, motor dials, end effector."""
    pygame, gfxdraw = import_pygame()
    size = layout.size
    th1, th2, tm1, tm2 = (float(s) for s in state[:4])
    l1, l2 = layout.link_length_1, layout.link_length_2

    # Forbidden region below p2y_min (light red) and its boundary.
    row = layout.limit_row
    if row < size:
        top = max(0, int(round(row)))
        pygame.draw.rect(surface, FORBIDDEN_SHADE, pygame.Rect(0, top, size, size - top))
        pygame.draw.line(surface, LIMIT_RED, (0, round(row)), (size, round(row)), 2)

    pivot = np.zeros(2)
    elbow = pivot + l1 * _direction(th1)
    end_effector = elbow + l2 * _direction(th1 + th2)
    joint_r = max(2, int(round(0.1 * layout.scale)))
    for start, angle, length in ((pivot, th1, l1), (elbow, th1 + th2, l2)):
        corners = _link_polygon(layout, start, angle, length)
        gfxdraw.aapolygon(surface, corners, LINK_TEAL)
        gfxdraw.filled_polygon(surface, corners, LINK_TEAL)
        x, y = (int(round(c)) for c in layout.to_px(*start))
        gfxdraw.aacircle(surface, x, y, joint_r, JOINT_YELLOW)
        gfxdraw.filled_circle(surface, x, y, joint_r, JOINT_YELLOW)

    # Motor angles: theta_m1 from the downward vertical at the pivot, theta_m2 relative to link 1 at the elbow.
    _motor_dial(pygame, surface, layout, pivot, th1, tm1)
    _motor_dial(pygame, surface, layout, elbow, th1 + th2, th1 + tm2)
    x, y = (int(round(c)) for c in layout.to_px(*pivot))  # the fixed pivot: a black hub
    gfxdraw.filled_circle(surface, x, y, max(2, joint_r // 3), BLACK)

    x, y = (int(round(c)) for c in layout.to_px(*end_effector))
    colour = LIMIT_RED if end_effector[1] < layout.p2y_min else END_EFFECTOR_BLUE
    r = max(3, int(round(0.07 * layout.scale)))
    gfxdraw.aacircle(surface, x, y, r, colour)
    gfxdraw.filled_circle(surface, x, y, r, colour)
