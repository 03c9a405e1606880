"""Planar geometry shared by both simulator backends: robot footprint, LIDAR origin, box tables, distances, clearance.

Every obstacle of the six stages is a vertical prism spanning the scan plane, so clearance and contact are planar
questions. The constants come from :func:`tb3nav.envs.stages.robot_facts` (the Burger's URDF / model.sdf via
``stages.json``); nothing here types a dimension of the robot or a stage.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from tb3nav.envs.stages import Box, Cylinder, RobotFacts, robot_facts

__all__ = [
    "box_edges",
    "box_rows",
    "clearance",
    "cylinder_rows",
    "footprint_radius",
    "footprint_rectangles",
    "lidar_origins",
    "point_box_signed_distance",
    "point_segment_distance",
    "rest_z_range",
    "spans_height",
    "unicycle_step",
    "yaw_from_quaternions",
]


def footprint_rectangles(facts: RobotFacts | None = None) -> torch.Tensor:
    """``[3, 4]`` float64 rectangles (centre x, centre y, half x, half y) of the Burger's collision footprint in the
    base_footprint frame: the base box and the two wheels (each the cylinder's shadow, 2 r along x by its width)."""
    f = facts or robot_facts()
    parts = [(f.base_box_center[0], f.base_box_center[1], f.base_box_size[0] / 2, f.base_box_size[1] / 2)]
    half_sep = f.wheel_separation / 2
    for side in (1.0, -1.0):
        parts.append((0.0, side * half_sep, f.wheel_radius, f.wheel_width / 2))
    return torch.tensor(parts, dtype=torch.float64)


def footprint_radius(facts: RobotFacts | None = None) -> float:
    """Farthest point of the footprint from the LIDAR axis (the wheels' outer corners, 0.110 m): farther than this
    from every obstacle, no contact is possible. The URDF's other collision shapes (LIDAR housing, rear caster)
    lie well inside it."""
    f = facts or robot_facts()
    rect = footprint_rectangles(f)
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=torch.float64)
    corners_x = rect[:, 0:1] + rect[:, 2:3] * sx
    corners_y = rect[:, 1:2] + rect[:, 3:4] * sy
    return float(torch.hypot(corners_x - f.lidar_mount[0], corners_y - f.lidar_mount[1]).max())


def lidar_origins(poses: torch.Tensor, facts: RobotFacts | None = None):
    """``(ox, oy, cos yaw, sin yaw)`` ``[n]`` each: the LIDAR axis of robots at ``poses`` ``[n, 3]``."""
    f = facts or robot_facts()
    x, y, yaw = poses.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    mx, my = f.lidar_mount[0], f.lidar_mount[1]
    return x + c * mx - s * my, y + s * mx + c * my, c, s


def yaw_from_quaternions(quaternions: torch.Tensor) -> torch.Tensor:
    """Yaw (rotation about +z) of ``[..., 4]`` quaternions (x, y, z, w), as PyBullet reports orientations."""
    qx, qy, qz, qw = quaternions.unbind(-1)
    return torch.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def rest_z_range(box: Box) -> tuple[float, float]:
    """A box's height range at rest. Stage 6's ``inner_wall_big2`` is listed floating (z 0.35–0.65 m, non-static,
    1 kg): Gazebo drops it under gravity in the first ~0.25 s after every reset, so its rest pose is on the floor,
    where it spans the scan plane."""
    lo, hi = box.z_range
    if not box.static and lo > 0:
        return 0.0, hi - lo
    return lo, hi


def spans_height(obstacle: Box | Cylinder, z: float) -> bool:
    """Whether ``obstacle`` (a free box at rest, see :func:`rest_z_range`) meets height ``z``."""
    lo, hi = rest_z_range(obstacle) if isinstance(obstacle, Box) else obstacle.z_range
    return lo <= z <= hi


def box_rows(boxes: Sequence[Box]) -> torch.Tensor:
    """``[M, 6]`` float64 (cx, cy, cos yaw, sin yaw, half x, half y)."""
    rows = [(b.center[0], b.center[1], math.cos(b.yaw), math.sin(b.yaw), b.size[0] / 2, b.size[1] / 2) for b in boxes]
    return torch.tensor(rows, dtype=torch.float64).reshape(-1, 6)


def box_edges(boxes: Sequence[Box]) -> torch.Tensor:
    """``[4M, 4]`` float64 edges (x0, y0, x1, y1), counter-clockwise around each box (outward normal on the right)."""
    edges = []
    for b in boxes:
        c = b.corners()
        edges += [(*c[i], *c[(i + 1) % 4]) for i in range(4)]
    return torch.tensor(edges, dtype=torch.float64).reshape(-1, 4)


def cylinder_rows(cylinders: Sequence[Cylinder]) -> torch.Tensor:
    """``[C, 3]`` float64 (cx, cy, radius)."""
    return torch.tensor([(c.center[0], c.center[1], c.radius) for c in cylinders], dtype=torch.float64).reshape(-1, 3)


def point_segment_distance(points: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """``[P, E]`` distance from points ``[P, 2]`` to segments ``[E, 4]``."""
    a = edges[None, :, 0:2]
    e = edges[None, :, 2:4] - a
    rel = points[:, None, :] - a
    u = ((rel * e).sum(-1) / (e * e).sum(-1).clamp_min(1e-300)).clamp(0.0, 1.0)
    return (rel - u[..., None] * e).norm(dim=-1)


def point_box_signed_distance(px, py, boxes) -> torch.Tensor:
    """Signed distance from points to boxes (``boxes`` as :func:`box_rows` ``[..., 6]``, or its six columns as a
    sequence, broadcast against px, py): the distance to the boundary outside, minus the depth below the nearest
    face inside."""
    cx, cy, c, s, hx, hy = boxes.unbind(-1) if isinstance(boxes, torch.Tensor) else boxes
    dx, dy = px - cx, py - cy
    qx = (c * dx + s * dy).abs() - hx  # > 0: outside the slab along the box's x axis
    qy = (-s * dx + c * dy).abs() - hy
    outside = torch.hypot(qx.clamp_min(0.0), qy.clamp_min(0.0))
    return torch.where((qx > 0) | (qy > 0), outside, torch.maximum(qx, qy))


def clearance(ox: torch.Tensor, oy: torch.Tensor, box_groups, cylinders: torch.Tensor, cap: float) -> torch.Tensor:
    """Planar distance ``[n]`` from the points ``(ox, oy)`` to the nearest box or cylinder surface, 0 inside one,
    capped at ``cap``.

    ``box_groups``: box tables as accepted by :func:`point_box_signed_distance` whose columns broadcast against
    ``[n, 1]`` (shared ``[M]`` columns, or per-point ``[n, K]`` ones); ``cylinders`` ``[C, 3]``."""
    dist = torch.full_like(ox, cap)
    for boxes in box_groups:
        # signed: negative inside a box (its depth), so inside anything the clamp below gives 0
        dist = torch.minimum(dist, point_box_signed_distance(ox[:, None], oy[:, None], boxes).amin(1))
    if cylinders.shape[0]:
        to_centre = torch.hypot(ox[:, None] - cylinders[:, 0], oy[:, None] - cylinders[:, 1])
        dist = torch.minimum(dist, (to_centre - cylinders[:, 2]).amin(1))
    return dist.clamp(min=0.0, max=cap)


def unicycle_step(poses: torch.Tensor, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> torch.Tensor:
    """Exact integration of the unicycle ``x' = v cos θ, y' = v sin θ, θ' = ω`` over ``duration`` with constant
    (v, ω): new ``[N, 3]`` poses, yaw wrapped to (−π, π]. Every kinematic backend calls it, so they agree to
    rounding."""
    x, y, th = poses.unbind(-1)
    dth = angular * duration
    th1 = th + dth
    small = dth.abs() < 1e-9
    safe_w = torch.where(small, 1.0, angular)
    dx_arc = linear / safe_w * (torch.sin(th1) - torch.sin(th))
    dy_arc = -linear / safe_w * (torch.cos(th1) - torch.cos(th))
    mid = th + 0.5 * dth
    dx_line = linear * duration * torch.cos(mid)
    dy_line = linear * duration * torch.sin(mid)
    x1 = x + torch.where(small, dx_line, dx_arc)
    y1 = y + torch.where(small, dy_line, dy_arc)
    return torch.stack([x1, y1, torch.atan2(torch.sin(th1), torch.cos(th1))], -1)
