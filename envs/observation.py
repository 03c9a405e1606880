"""The observation pipeline: raw LIDAR ranges, goal distance and angle, and the previous action in; the normalised
observation vector out, exactly as :class:`tb3nav.envs.nav_env.TurtleBot3NavEnv` builds it.

It is one pure torch module (plain tensor ops, no numpy, no branching on tensor values), so the env computes every
observation through it and a deployed policy can carry the very same code: it scripts with ``torch.jit.script`` and
exports with ``torch.export`` / ``torch.onnx``.

Example::

    >>> import math, torch
    >>> from tb3nav.envs.observation import ObservationPipeline
    >>> pipeline = ObservationPipeline.for_stage("4", normalization="scaled")
    >>> ranges = torch.full((1, 10), float("inf"))  # a real scan: inf where nothing was hit
    >>> goal = torch.tensor([[2.0, math.pi / 2]])  # 2 m away, to the left
    >>> obs = pipeline(ranges, goal, torch.zeros(1, 2))
    >>> obs.shape, obs[0, :2].tolist()
    (torch.Size([1, 14]), [1.0, 1.0])
    >>> scripted = torch.jit.script(pipeline)
"""

from __future__ import annotations

import math

import torch
from torch import nn

from tb3nav.envs.stages import Stage, load_stage, robot_facts

__all__ = ["NORMALIZATIONS", "ObservationPipeline", "goal_polar"]

#: ``scaled``: ranges / range_max, distance / the stage's diagonal, angle / π (each in its observation box);
#: ``tanh``: the study's ``F.tanh(T.tensor(state))`` over the raw ranges, distance, angle and action
#: (turtle_env/turtle.py).
NORMALIZATIONS = ("scaled", "tanh")


def goal_polar(poses: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """``[N, 2]`` (distance, bearing) of ``goals`` ``[N, 2]`` from robots at ``poses`` ``[N, 3]`` (x, y, yaw of the
    base_footprint), the bearing wrapped to [−π, π), in the inputs' dtype (the env uses float64)."""
    dx, dy = goals[:, 0] - poses[:, 0], goals[:, 1] - poses[:, 1]
    bearing = torch.remainder(torch.atan2(dy, dx) - poses[:, 2] + math.pi, 2 * math.pi) - math.pi
    return torch.stack([torch.hypot(dx, dy), bearing], -1)


class ObservationPipeline(nn.Module):
    """The env's observation from raw quantities, ``[..., B + 4]`` float32 = (lidar ``B``, goal 2, prev_action 2).

    Args:
        normalization: one of :data:`NORMALIZATIONS`.
        range_min, range_max: the LIDAR's range in metres (the Burger's LDS-01: 0.12 and 3.5, ``stages.json``).
        goal_distance_scale: the largest goal distance, the stage's interior diagonal (``scaled`` divides by it).

    Inputs of :meth:`forward`: ``ranges`` ``[..., B]`` in metres at the trained beams (a non-finite reading, the
    ``inf`` of a ray that met nothing, counts as ``range_max``, as the study replaced Gazebo's ``inf`` by 3.5);
    ``goal`` ``[..., 2]`` distance (m) and angle (rad, in [−π, π), see :func:`goal_polar`); ``prev_action``
    ``[..., 2]`` the last action in its box ``[0, 1] x [-1, 1]``.
    """

    def __init__(self, normalization: str, range_min: float, range_max: float, goal_distance_scale: float):
        super().__init__()
        if normalization not in NORMALIZATIONS:
            raise ValueError(f"env.normalization: {normalization!r} is not one of "
                             f"{', '.join(map(repr, NORMALIZATIONS))}")
        self.tanh = normalization == "tanh"
        self.range_min = float(range_min)
        self.range_max = float(range_max)
        self.register_buffer("goal_scale", torch.tensor([1.0 / goal_distance_scale, 1.0 / math.pi]))
        # the goal's normalised box, the same as the action's: [0, 1] x [-1, 1]
        self.register_buffer("goal_low", torch.tensor([0.0, -1.0]))
        self.register_buffer("goal_high", torch.tensor([1.0, 1.0]))

    @classmethod
    def for_stage(cls, stage: Stage | str, normalization: str = "scaled") -> "ObservationPipeline":
        """The pipeline of ``stage`` (a :class:`~tb3nav.envs.stages.Stage` or its name), constants from the robot
        and stage data."""
        stage = load_stage(stage) if isinstance(stage, str) else stage
        facts = robot_facts()
        return cls(normalization, facts.lidar_range_min, facts.lidar_range_max, stage.diagonal)

    def clip_ranges(self, ranges: torch.Tensor) -> torch.Tensor:
        """Ranges as the sensor reports them: float32, a non-finite reading read as ``range_max``, clipped to
        ``[range_min, range_max]``."""
        ranges = torch.nan_to_num(ranges.to(torch.float32), nan=self.range_max, posinf=self.range_max,
                                  neginf=self.range_max)
        return ranges.clamp(self.range_min, self.range_max)

    def parts(
        self, ranges: torch.Tensor, goal: torch.Tensor, prev_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The three normalised parts (lidar, goal, prev_action) of :meth:`forward`, before concatenation."""
        return self.normalise(self.clip_ranges(ranges), goal, prev_action)

    def normalise(
        self, ranges: torch.Tensor, goal: torch.Tensor, prev_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`parts` of ranges that :meth:`clip_ranges` has already read (the env clips them once a step)."""
        goal = goal.to(torch.float32)
        prev_action = prev_action.to(torch.float32)
        if self.tanh:
            return torch.tanh(ranges), torch.tanh(goal), torch.tanh(prev_action)
        goal = torch.clamp(goal * self.goal_scale, self.goal_low, self.goal_high)
        return ranges * (1.0 / self.range_max), goal, prev_action

    def forward(self, ranges: torch.Tensor, goal: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        lidar, goal, prev = self.parts(ranges, goal, prev_action)
        return torch.cat([lidar, goal, prev], -1)
