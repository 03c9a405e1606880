"""Top-down pictures of a stage: walls, obstacles, robot with heading, goal and LIDAR rays (PIL, no display)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from tb3nav.envs.stages import Box, Cylinder, Stage

__all__ = ["render_topdown", "save_gif"]

_BACKGROUND = (245, 245, 240)
_WALL = (60, 60, 70)
_STATIC = (120, 110, 100)
_MOVABLE = (200, 140, 60)
_ROBOT = (40, 90, 200)
_GOAL = (40, 170, 60)
_RAY = (230, 60, 60)


def _frame(stage: Stage, size: int):
    """The map from stage coordinates (metres, y up) to pixels (y down) that fits ``stage`` with a 2 % margin."""
    x0, x1, y0, y1 = stage.extent
    span = max(x1 - x0, y1 - y0) * 1.04
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    scale = size / span

    def px(x: float, y: float) -> tuple[float, float]:
        return ((x - cx) * scale + size / 2, size / 2 - (y - cy) * scale)

    return px


def _disc(px, x: float, y: float, radius: float) -> list[float]:
    """The pixel bounding box of a disc, as ``ImageDraw.ellipse`` takes it."""
    (ax, ay), (bx, by) = px(x - radius, y + radius), px(x + radius, y - radius)
    return [ax, ay, bx, by]


def _draw_stage(draw: ImageDraw.ImageDraw, px, stage: Stage) -> None:
    for box in stage.walls:
        draw.polygon([px(*c) for c in box.corners()], fill=_WALL)
    for obstacle in stage.obstacles:
        if isinstance(obstacle, Box):
            colour = _STATIC if obstacle.static else _MOVABLE
            draw.polygon([px(*c) for c in obstacle.corners()], fill=colour)
        elif isinstance(obstacle, Cylinder):
            draw.ellipse(_disc(px, *obstacle.center, obstacle.radius), fill=_STATIC)


def _draw_goal(draw: ImageDraw.ImageDraw, px, goal: np.ndarray, goal_radius: float) -> None:
    """The goal's circle and a cross at its centre."""
    gx, gy = float(goal[0]), float(goal[1])
    draw.ellipse(_disc(px, gx, gy, goal_radius), outline=_GOAL, width=2)
    draw.line([px(gx - 0.08, gy), px(gx + 0.08, gy)], fill=_GOAL, width=2)
    draw.line([px(gx, gy - 0.08), px(gx, gy + 0.08)], fill=_GOAL, width=2)


def _draw_robot(draw: ImageDraw.ImageDraw, px, pose, ranges, angles, lidar_offset: float, range_max: float,
                robot_radius: float) -> None:
    """The LIDAR rays (pale where they missed), then the robot's disc and a heading line."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = x + c * lidar_offset, y + s * lidar_offset
    if ranges is not None and angles is not None:
        for r, a in zip(np.asarray(ranges, dtype=float), np.asarray(angles, dtype=float)):
            colour = _RAY if r < range_max else (240, 170, 170)
            draw.line([px(lx, ly), px(lx + r * math.cos(yaw + a), ly + r * math.sin(yaw + a))], fill=colour, width=1)
    draw.ellipse(_disc(px, x, y, robot_radius), fill=_ROBOT)
    draw.line([px(x, y), px(x + 1.6 * robot_radius * c, y + 1.6 * robot_radius * s)], fill=(255, 255, 255), width=3)


def render_topdown(
    stage: Stage,
    pose: np.ndarray | None = None,
    goal: np.ndarray | None = None,
    ranges: np.ndarray | None = None,
    angles: np.ndarray | None = None,
    *,
    lidar_offset: float = -0.032,
    range_max: float = 3.5,
    goal_radius: float = 0.4,
    robot_radius: float = 0.105,
    size: int = 480,
) -> np.ndarray:
    """Draw ``stage`` seen from above as an ``[size, size, 3]`` uint8 RGB array (x right, y up).

    ``pose`` is (x, y, yaw) of base_footprint; ``ranges``/``angles`` are the LIDAR beams (metres, radians relative
    to the heading) drawn from the LIDAR origin ``lidar_offset`` metres ahead of the base (negative: behind).
    """
    px = _frame(stage, size)
    img = Image.new("RGB", (size, size), _BACKGROUND)
    draw = ImageDraw.Draw(img)
    _draw_stage(draw, px, stage)
    if goal is not None:
        _draw_goal(draw, px, goal, goal_radius)
    if pose is not None:
        _draw_robot(draw, px, pose, ranges, angles, lidar_offset, range_max, robot_radius)
    return np.asarray(img, dtype=np.uint8)


def save_gif(frames, path, fps: float = 1 / 0.15) -> Path:
    """Write RGB frames (``H x W x 3`` uint8) as a looping GIF, by default at the task's control rate (6.67 Hz)."""
    if not frames:
        raise ValueError("save_gif: no frames")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
