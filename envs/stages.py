"""The six TurtleBot3 navigation stages as typed data, loaded by name.

The geometry comes from ``assets/stages.json``, a copy of the project's stage data (itself read off the Gazebo
worlds of raulsteinmetz/turtlebot-dreamerv3 @ c45707b; every number there carries its source file). It is shipped
as package data and read through :mod:`importlib.resources`, never from the working directory.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from importlib import resources
from typing import Literal

import torch

__all__ = [
    "Box",
    "Cylinder",
    "GoalRule",
    "Stage",
    "RobotFacts",
    "TaskFacts",
    "known_stages",
    "load_stage",
    "robot_facts",
    "task_facts",
    "sample_goals",
]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in its own frame, turned by ``yaw`` about +z. ``size`` is (along local x, local y, height)."""

    name: str
    center: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float
    z_center: float
    static: bool = True
    mass: float = 0.0

    @property
    def z_range(self) -> tuple[float, float]:
        return (self.z_center - self.size[2] / 2, self.z_center + self.size[2] / 2)

    def corners(self) -> list[tuple[float, float]]:
        """The four corners in the plane, counter-clockwise."""
        cx, cy = self.center
        hx, hy = self.size[0] / 2, self.size[1] / 2
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        out = []
        for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)):
            out.append((cx + c * lx - s * ly, cy + s * lx + c * ly))
        return out


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder."""

    name: str
    center: tuple[float, float]
    radius: float
    height: float
    z_center: float
    static: bool = True

    @property
    def z_range(self) -> tuple[float, float]:
        return (self.z_center - self.height / 2, self.z_center + self.height / 2)


@dataclass(frozen=True)
class GoalRule:
    """How a stage draws goals.

    ``uniform_box``: ``boxes`` holds one ``(xmin, xmax, ymin, ymax)``; ``regions``: one of ``boxes`` uniformly, then a
    uniform point in it (the study's stage 2 rule); ``list``: one of ``points`` uniformly (``random.choice`` in the
    study's code, duplicates kept, so a repeated goal is drawn twice as often).
    """

    kind: Literal["uniform_box", "regions", "list"]
    boxes: tuple[tuple[float, float, float, float], ...] = ()
    points: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Stage:
    """One navigation stage in world coordinates (m, rad, z up, yaw counter-clockwise)."""

    key: str
    description: str
    walls: tuple[Box, ...]
    obstacles: tuple[Box | Cylinder, ...]
    interior: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax between the walls' inner faces
    start_pose: tuple[float, float, float]
    goals: GoalRule
    max_steps: int = 300  # the study's test-time limit (stages.json: max_steps.test)

    @property
    def boxes(self) -> tuple[Box, ...]:
        """Walls and box obstacles together."""
        return self.walls + tuple(o for o in self.obstacles if isinstance(o, Box))

    @property
    def cylinders(self) -> tuple[Cylinder, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Cylinder))

    @property
    def dynamic_boxes(self) -> tuple[Box, ...]:
        """Free-standing bodies the robot can push (stage 6's 13 walls); restored at every reset."""
        return tuple(o for o in self.obstacles if isinstance(o, Box) and not o.static)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Bounding rectangle of the whole arena including the outer walls' thickness."""
        xs, ys = [], []
        for b in self.walls:
            for x, y in b.corners():
                xs.append(x)
                ys.append(y)
        return (min(xs), max(xs), min(ys), max(ys))

    @property
    def diagonal(self) -> float:
        """Length of the interior's diagonal: the largest possible goal distance (used to scale it to [0, 1])."""
        x0, x1, y0, y1 = self.interior
        return math.hypot(x1 - x0, y1 - y0)


@dataclass(frozen=True)
class RobotFacts:
    """TurtleBot3 Burger facts (ROBOTIS turtlebot3_burger model.sdf, via stages.json ``robot``)."""

    wheel_radius: float
    wheel_width: float
    wheel_separation: float
    base_box_size: tuple[float, float, float]
    base_box_center: tuple[float, float, float]
    lidar_mount: tuple[float, float, float]  # x, y, z of the scan origin in the base frame
    lidar_beams: int
    lidar_range_min: float
    lidar_range_max: float
    lidar_noise_std: float
    paper_indices_10: tuple[int, ...]
    max_linear_velocity: float = 0.22  # Burger spec sheet (ROBOTIS e-Manual): 0.22 m/s
    max_angular_velocity: float = 2.84  # Burger spec sheet (ROBOTIS e-Manual): 2.84 rad/s


@dataclass(frozen=True)
class TaskFacts:
    """Reward and termination constants of the study (turtle_env/turtle.py via stages.json ``task``)."""

    goal_radius: float
    collision_distance: float
    reward_goal: float
    reward_collision: float
    reward_timeout: float
    control_period: float = 0.15  # one env step is 0.15 s of simulated time (the study's control loop)


@functools.lru_cache(maxsize=1)
def _raw() -> dict:
    text = resources.files("tb3nav.envs").joinpath("assets", "stages.json").read_text()
    return json.loads(text)


def known_stages() -> list[str]:
    """Stage names accepted by :func:`load_stage`: ``"1"`` … ``"6"`` (also ``stage1`` … ``stage6``, or ints)."""
    return sorted(_raw()["stages"].keys())


def _normalise_name(name: str | int) -> str:
    key = str(name).strip().lower()
    if key.startswith("stage"):
        key = key[len("stage") :]
    return key


def _box(d: dict) -> Box:
    return Box(
        name=d["name"],
        center=(float(d["center"][0]), float(d["center"][1])),
        size=tuple(float(v) for v in d["size"]),
        yaw=float(d.get("yaw_rad", 0.0)),
        z_center=float(d.get("z_center", d["size"][2] / 2)),
        static=bool(d.get("static", True)),
        mass=float(d.get("mass_kg", 0.0)),
    )


def _cylinder(d: dict) -> Cylinder:
    return Cylinder(
        name=d["name"],
        center=(float(d["center"][0]), float(d["center"][1])),
        radius=float(d["radius"]),
        height=float(d["height"]),
        z_center=float(d.get("z_center", d["height"] / 2)),
        static=bool(d.get("static", True)),
    )


_OBSTACLE_BUILDERS = {"box": _box, "cylinder": _cylinder}


def _obstacle(key: str, d: dict) -> Box | Cylinder:
    if d["type"] not in _OBSTACLE_BUILDERS:  # pragma: no cover - data error
        raise ValueError(f"stages.json stage {key}: unknown obstacle type {d['type']!r}")
    return _OBSTACLE_BUILDERS[d["type"]](d)


def _goal_rule(key: str, g: dict) -> GoalRule:
    """The stage's goal rule from its stages.json ``goals`` entry (regions' corners sorted into (x0, x1, y0, y1))."""
    if g["type"] == "uniform_box":
        return GoalRule("uniform_box", boxes=((g["x"][0], g["x"][1], g["y"][0], g["y"][1]),))
    if g["type"] == "regions":
        return GoalRule("regions", boxes=tuple((*sorted(r["x"]), *sorted(r["y"])) for r in g["regions"]))
    if g["type"] == "list":
        return GoalRule("list", points=tuple((float(p[0]), float(p[1])) for p in g["points"]))
    raise ValueError(f"stages.json stage {key}: unknown goal rule {g['type']!r}")  # pragma: no cover - data error


@functools.lru_cache(maxsize=None)
def load_stage(name: str | int) -> Stage:
    """Load a stage by name (``"1"``, ``1`` or ``"stage1"``).

    Raises:
        ValueError: for an unknown stage, naming the known ones.
    """
    key = _normalise_name(name)
    stages = _raw()["stages"]
    if key not in stages:
        raise ValueError(
            f"env.stage: unknown stage {name!r}; known stages are {', '.join(known_stages())} (or 'stage1'...'stage6')"
        )
    s = stages[key]
    interior = s["interior"]
    return Stage(
        key=key,
        description=s["name"],
        walls=tuple(_box(w) for w in s["arena"]),
        obstacles=tuple(_obstacle(key, o) for o in s["obstacles"]),
        interior=(interior["x"][0], interior["x"][1], interior["y"][0], interior["y"][1]),
        start_pose=tuple(float(v) for v in s["start_pose"]),
        goals=_goal_rule(key, s["goals"]),
        max_steps=int(s["max_steps"]["test"]),
    )


@functools.lru_cache(maxsize=1)
def robot_facts() -> RobotFacts:
    r = _raw()["robot"]
    lidar = r["lidar"]
    return RobotFacts(
        wheel_radius=r["wheel_radius"],
        wheel_width=r["wheel_width"],
        wheel_separation=r["wheel_separation"],
        base_box_size=tuple(r["base_collision_box"]["size"]),
        base_box_center=tuple(r["base_collision_box"]["center"]),
        lidar_mount=(lidar["mount_offset"][0], lidar["mount_offset"][1], lidar["scan_height_above_ground"]),
        lidar_beams=lidar["beams"],
        lidar_range_min=lidar["range_min"],
        lidar_range_max=lidar["range_max"],
        lidar_noise_std=lidar["noise"]["stddev"],
        paper_indices_10=tuple(lidar["indices_10"]),
    )


@functools.lru_cache(maxsize=1)
def task_facts() -> TaskFacts:
    t = _raw()["task"]
    return TaskFacts(
        goal_radius=t["goal_radius"],
        collision_distance=t["collision_distance"],
        reward_goal=float(t["rewards"]["goal"]),
        reward_collision=float(t["rewards"]["collision"]),
        reward_timeout=float(t["rewards"]["timeout"]),
    )


@functools.lru_cache(maxsize=64)
def _goal_table(rule: GoalRule, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``rule``'s points ``[P, 2]`` (``list``) or (xmin, ymin, x span, y span) per box ``[R, 4]``, built once: making a
    tensor from the 45 points of stage 4 costs more than the rest of a draw."""
    if rule.kind == "list":
        return torch.tensor(rule.points, dtype=dtype, device=device)
    return torch.tensor([(x0, y0, x1 - x0, y1 - y0) for x0, x1, y0, y1 in rule.boxes], dtype=dtype, device=device)


def sample_goals(stage: Stage, count: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """Draw ``count`` goals ``[count, 2]`` by the stage's rule, from ``generator`` only (seeded, reproducible)."""
    rule = stage.goals
    device = generator.device
    table = _goal_table(rule, dtype, device)
    if rule.kind == "list":
        return table[torch.randint(len(rule.points), (count,), generator=generator, device=device)]
    if len(rule.boxes) == 1:
        boxes = table.expand(count, 4)
    else:
        boxes = table[torch.randint(len(rule.boxes), (count,), generator=generator, device=device)]
    u = torch.rand((count, 2), generator=generator, dtype=dtype, device=device)
    return torch.addcmul(boxes[:, :2], u, boxes[:, 2:])
