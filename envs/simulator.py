"""The simulator interface that every backend of the navigation env implements.

A simulator holds N TurtleBot3 Burgers, each in its own copy of one stage, and knows only physics and sensing:
where the robots are, how they move for one control period, what their LIDAR sees and whether they touch
anything. Goals, rewards, termination, noise, normalisation and seeding live one level up, in
:class:`tb3nav.envs.nav_env.TurtleBot3NavEnv`, so that every backend shares them exactly.

Conventions (all backends):
- Poses are in the **stage frame** (the world frame of ``stages.json``): ``[N, 3]`` = (x, y, yaw), float64 torch
  tensors on :attr:`device`. A backend that places copies side by side hides that offset.
- The robot's reference point is ``base_footprint`` (the Burger's wheel-axle centre on the ground, what /odom
  reports in the study); the LIDAR origin sits at ``lidar_mount`` (x −0.032 m, z 0.181 m) in that frame.
- Beam angles are relative to the heading, counter-clockwise, in radians.
- Ranges are noise-free, clipped to ``[range_min, range_max]``; a ray that meets nothing reads ``range_max``.
- Every obstacle of the six stages is a vertical prism spanning the scan plane, so "distance in the scan plane"
  and 3-D distance to the obstacle's side faces are the same thing.
"""

from __future__ import annotations

import abc
import math

import torch

from tb3nav.envs.stages import RobotFacts, Stage, robot_facts

__all__ = ["NavSimulator", "gazebo_beam_angles", "beam_angles"]


def gazebo_beam_angles(facts: RobotFacts | None = None) -> torch.Tensor:
    """The 360 beam angles of the Burger's LDS-01 in Gazebo: ``i * 6.28 / 359`` (angle_min 0, angle_max 6.28,
    360 samples; turtlebot3_burger model.sdf), float64."""
    facts = facts or robot_facts()
    increment = 6.28 / (facts.lidar_beams - 1)
    return torch.arange(facts.lidar_beams, dtype=torch.float64) * increment


def beam_angles(beams: int, layout: str = "uniform") -> tuple[torch.Tensor, torch.Tensor]:
    """Angles (float64) and indices into the 360-beam scan of the beams an agent observes.

    ``beams=360``: all of them. ``beams=10``:
    - ``uniform`` (default): the beam nearest each multiple of 36 degrees, "ten beams 36 degrees apart" as the study
      describes them: indices 0, 36, 72, 108, 144, 180, 216, 251, 287, 323.
    - ``paper``: the study code's index rule ``i * ((360 - 1) // (10 - 1))`` = 0, 39, …, 351
      (turtle_env/turtle.py ``Env.get_state``), which spans 351 degrees, not 360.

    Raises:
        ValueError: for an unsupported beam count or layout.
    """
    facts = robot_facts()
    all_angles = gazebo_beam_angles(facts)
    if beams == facts.lidar_beams:
        idx = torch.arange(facts.lidar_beams)
    elif beams == 10:
        if layout == "uniform":
            increment = 6.28 / (facts.lidar_beams - 1)
            idx = torch.tensor([round(k * (2 * math.pi / beams) / increment) for k in range(beams)])
        elif layout == "paper":
            idx = torch.tensor(facts.paper_indices_10)
        else:
            raise ValueError(f"env.beam_layout: {layout!r} is not one of 'uniform', 'paper'")
    else:
        raise ValueError(f"env.beams: {beams!r} is not one of 10, 360")
    return all_angles[idx], idx


class NavSimulator(abc.ABC):
    """N robots in N copies of one stage. See the module docstring for conventions.

    Args:
        stage: the stage every copy holds.
        num_robots: N.
        beam_angles: ``[B]`` float64 angles (relative to heading) of the rays :meth:`scan` casts.
        device: where the tensors live (PyBullet backends: cpu).
    """

    def __init__(self, stage: Stage, num_robots: int, beam_angles: torch.Tensor, device: str | torch.device = "cpu"):
        if num_robots < 1:
            raise ValueError(f"env.num_robots: must be >= 1, got {num_robots}")
        self.stage = stage
        self.num_robots = int(num_robots)
        self.device = torch.device(device)
        self.beam_angles = beam_angles.to(dtype=torch.float64, device=self.device)
        self.facts = robot_facts()
        #: distances at or beyond this may be reported as this value by :meth:`clearance`.
        self.clearance_cap = 0.5

    @abc.abstractmethod
    def set_poses(self, ids: torch.Tensor, poses: torch.Tensor) -> None:
        """Teleport robots ``ids`` (``[k]`` long) to ``poses`` (``[k, 3]``), at rest, and restore every movable
        obstacle of their copies (stage 6's free walls) to its initial pose."""

    @abc.abstractmethod
    def advance(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
        """Drive every robot with body velocities ``linear`` [N] (m/s) and ``angular`` [N] (rad/s) for
        ``duration`` seconds of simulated time."""

    @abc.abstractmethod
    def poses(self) -> torch.Tensor:
        """``[N, 3]`` float64 (x, y, yaw) in the stage frame, yaw wrapped to (−π, π]."""

    @abc.abstractmethod
    def scan(self) -> torch.Tensor:
        """``[N, B]`` noise-free ranges of the configured beams, in ``[range_min, range_max]``."""

    @abc.abstractmethod
    def clearance(self) -> torch.Tensor:
        """``[N]`` distance in the scan plane from each LIDAR origin to the nearest wall or obstacle surface.
        Exact below ``clearance_cap`` (a backend attribute, at least 0.5 m); farther distances may read as the cap. It equals the minimum of a full-resolution 360-beam scan (up to the beams'
        1-degree spacing) without its blind spot: a ray starting inside a shape, or nearer than ``range_min``,
        does not see it, this distance does."""

    @abc.abstractmethod
    def in_contact(self) -> torch.Tensor:
        """``[N]`` bool: the robot's collision shape touches or penetrates a wall or obstacle."""

    @abc.abstractmethod
    def checkpoint_state(self) -> dict:
        """Everything this simulator's future depends on, as tensors, Python scalars and bytes (``torch.save``-able);
        :meth:`load_checkpoint_state` of a simulator built alike restores it exactly."""

    @abc.abstractmethod
    def load_checkpoint_state(self, state: dict) -> None:
        """Restore a :meth:`checkpoint_state` of a simulator of the same stage, robot count, beams and motion."""

    def _checked_state_poses(self, state: dict) -> torch.Tensor:
        """The ``[N, 3]`` float64 poses of a checkpoint state on :attr:`device`, or ``ValueError``."""
        poses = torch.as_tensor(state["poses"])
        if poses.shape != (self.num_robots, 3):
            raise ValueError(f"env.num_robots: the checkpoint holds poses of shape {tuple(poses.shape)}, this simulator "
                             f"has {self.num_robots} robots")
        return poses.to(device=self.device, dtype=torch.float64).clone()

    def _checked_poses(self, ids, poses) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ids [k] long, poses [k, 3] float64)`` on cpu for :meth:`set_poses`, or ``ValueError`` naming what is
        wrong (count mismatch, an id outside ``[0, N)``)."""
        ids = torch.as_tensor(ids, dtype=torch.long).reshape(-1)
        poses = torch.as_tensor(poses, dtype=torch.float64).reshape(-1, 3)
        if ids.numel() != poses.shape[0]:
            raise ValueError(f"set_poses: {ids.numel()} ids but {poses.shape[0]} poses")
        if ids.numel() and not 0 <= int(ids.min()) <= int(ids.max()) < self.num_robots:
            raise ValueError(f"set_poses: ids must be in [0, {self.num_robots}), got {ids.tolist()}")
        return ids, poses

    def _checked_velocities(self, linear, angular, duration) -> tuple[torch.Tensor, torch.Tensor]:
        """``(linear [N], angular [N])`` float64 on cpu for :meth:`advance`, or ``ValueError`` for a wrong count or a
        non-positive ``duration``."""
        linear = torch.as_tensor(linear, dtype=torch.float64).reshape(-1)
        angular = torch.as_tensor(angular, dtype=torch.float64).reshape(-1)
        if linear.numel() != self.num_robots or angular.numel() != self.num_robots:
            raise ValueError(
                f"advance: linear and angular must hold {self.num_robots} values, got {linear.numel()} and "
                f"{angular.numel()}"
            )
        if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
            raise ValueError(f"advance: duration must be > 0 s, got {duration!r}")
        return linear, angular

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release simulator resources (PyBullet client, ...). Idempotent."""

    def __del__(self):
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass
