"""The exact-geometry oracle of the LIDAR and clearance tests: an independent float64 caster (slab test in each
box's frame, ray-circle roots), written apart from both backends, with the same LIDAR rules.

Also read by ``benchmarks/backend_agreement.py``.
"""

from __future__ import annotations

import math

import torch

from tb3nav.envs.stages import Stage, robot_facts, task_facts

__all__ = ["exact_ranges", "exact_clearance", "sample_free_poses"]


def _lidar_origins(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    f = robot_facts()
    x, y, yaw = poses.to(torch.float64).unbind(-1)
    mx, my = f.lidar_mount[0], f.lidar_mount[1]
    return x + torch.cos(yaw) * mx - torch.sin(yaw) * my, y + torch.sin(yaw) * mx + torch.cos(yaw) * my


def exact_ranges(stage: Stage, poses: torch.Tensor, angles: torch.Tensor) -> dict[str, torch.Tensor]:
    """Float64 ray casting by a different method than the backends (slab test in each box's frame, ray-circle
    roots), with the same LIDAR rules: rays from ``range_min`` to ``range_max``, an obstacle holding the ray's
    start point is not seen, a miss reads ``range_max``.

    Returns ``range`` ``[N, B]``, ``incidence_deg`` (angle between the ray and the hit surface's normal, NaN on a
    miss), ``round`` / ``free`` (bool: the nearest hit is a cylinder / a free-standing wall of stage 6) and
    ``edge_gap`` (m: how near the ray passes a box corner or a cylinder's silhouette between its start and its hit
    point; where it is tiny, the answer hinges on sub-millimetre details such as Bullet's triangle edge tolerance
    or the 64-gon standing in for a circle).
    """
    f = robot_facts()
    rmin, rmax = float(f.lidar_range_min), float(f.lidar_range_max)
    ox, oy = _lidar_origins(poses)
    phi = poses[:, 2:3].to(torch.float64) + angles.to(torch.float64)[None, :]
    dx, dy = torch.cos(phi), torch.sin(phi)
    sx, sy = ox[:, None] + rmin * dx, oy[:, None] + rmin * dy  # ray start points
    best = torch.full_like(dx, math.inf)
    cos_inc = torch.full_like(dx, math.nan)
    is_round = torch.zeros_like(dx, dtype=torch.bool)
    is_free = torch.zeros_like(dx, dtype=torch.bool)
    for b in stage.boxes:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        hx, hy = b.size[0] / 2, b.size[1] / 2
        # start point and direction in the box frame
        px, py = c * (sx - b.center[0]) + s * (sy - b.center[1]), -s * (sx - b.center[0]) + c * (sy - b.center[1])
        ux, uy = c * dx + s * dy, -s * dx + c * dy
        inv_x = torch.where(ux == 0, torch.full_like(ux, math.inf), 1.0 / ux)
        inv_y = torch.where(uy == 0, torch.full_like(uy, math.inf), 1.0 / uy)
        tx1, tx2 = (-hx - px) * inv_x, (hx - px) * inv_x
        ty1, ty2 = (-hy - py) * inv_y, (hy - py) * inv_y
        # a direction parallel to a slab: inside it forever (nan from 0 * inf) or never
        par_x, par_y = ux == 0, uy == 0
        in_x, in_y = px.abs() <= hx, py.abs() <= hy
        tx_lo = torch.where(par_x, torch.where(in_x, -math.inf, math.inf), torch.minimum(tx1, tx2))
        tx_hi = torch.where(par_x, torch.where(in_x, math.inf, -math.inf), torch.maximum(tx1, tx2))
        ty_lo = torch.where(par_y, torch.where(in_y, -math.inf, math.inf), torch.minimum(ty1, ty2))
        ty_hi = torch.where(par_y, torch.where(in_y, math.inf, -math.inf), torch.maximum(ty1, ty2))
        t_in, t_out = torch.maximum(tx_lo, ty_lo), torch.minimum(tx_hi, ty_hi)
        hit = (t_in <= t_out) & (t_in >= 0)  # t_in < 0 <= t_out: the start point is inside: not seen
        t = torch.where(hit, rmin + t_in, torch.full_like(t_in, math.inf))
        # the entry face: the slab whose entry came last
        cos_here = torch.where(tx_lo >= ty_lo, ux.abs(), uy.abs())
        nearer = t < best
        best = torch.where(nearer, t, best)
        cos_inc = torch.where(nearer, cos_here, cos_inc)
        is_round = is_round & ~nearer
        is_free = torch.where(nearer, torch.full_like(is_free, not b.static), is_free)
    for cyl in stage.cylinders:
        fx, fy = sx - cyl.center[0], sy - cyl.center[1]
        along = fx * dx + fy * dy
        cc = fx * fx + fy * fy - cyl.radius**2
        disc = along * along - cc
        root = torch.sqrt(disc.clamp_min(0))
        t_in = -along - root
        hit = (disc >= 0) & (cc > 0) & (t_in >= 0)  # cc <= 0: the start point is inside: not seen
        t = torch.where(hit, rmin + t_in, torch.full_like(t_in, math.inf))
        hx_, hy_ = fx + t_in * dx, fy + t_in * dy  # hit point relative to the centre: the outward normal
        cos_here = (-(hx_ * dx + hy_ * dy) / cyl.radius).clamp(-1, 1)
        nearer = t < best
        best = torch.where(nearer, t, best)
        cos_inc = torch.where(nearer, cos_here, cos_inc)
        is_round = is_round | nearer
        is_free = is_free & ~nearer
    miss = best > rmax
    rng = torch.where(miss, torch.full_like(best, rmax), best)
    # how near each ray passes an obstacle's corner or a cylinder's silhouette on its way (start to hit point)
    reach = rng - rmin
    edge_gap = torch.full_like(dx, math.inf)
    for b in stage.boxes:
        for cx, cy in b.corners():
            rx, ry = cx - sx, cy - sy
            along = (rx * dx + ry * dy).clamp(min=torch.zeros_like(reach), max=reach)
            edge_gap = torch.minimum(edge_gap, torch.hypot(rx - along * dx, ry - along * dy))
    for cyl in stage.cylinders:
        rx, ry = cyl.center[0] - sx, cyl.center[1] - sy
        along = rx * dx + ry * dy
        off = (rx * dy - ry * dx).abs()
        passes = (along > -cyl.radius) & (along < reach + cyl.radius)
        edge_gap = torch.where(passes, torch.minimum(edge_gap, (off - cyl.radius).abs()), edge_gap)
    incidence = torch.rad2deg(torch.arccos(cos_inc.clamp(0, 1)))
    incidence = torch.where(miss, torch.full_like(incidence, math.nan), incidence)
    return {"range": rng, "incidence_deg": incidence, "round": is_round & ~miss, "free": is_free & ~miss,
            "edge_gap": edge_gap}


def exact_clearance(stage: Stage, poses: torch.Tensor) -> torch.Tensor:
    """Float64 planar distance from each LIDAR origin to the nearest obstacle surface, 0 when inside one."""
    ox, oy = _lidar_origins(poses)
    best = torch.full_like(ox, math.inf)
    inside = torch.zeros_like(ox, dtype=torch.bool)
    for b in stage.boxes:
        corners = b.corners()
        for i in range(4):
            (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
            ex, ey = bx - ax, by - ay
            u = (((ox - ax) * ex + (oy - ay) * ey) / (ex * ex + ey * ey)).clamp(0, 1)
            best = torch.minimum(best, torch.hypot(ox - ax - u * ex, oy - ay - u * ey))
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        lx = c * (ox - b.center[0]) + s * (oy - b.center[1])
        ly = -s * (ox - b.center[0]) + c * (oy - b.center[1])
        inside |= (lx.abs() < b.size[0] / 2) & (ly.abs() < b.size[1] / 2)
    for cyl in stage.cylinders:
        d = torch.hypot(ox - cyl.center[0], oy - cyl.center[1])
        best = torch.minimum(best, (d - cyl.radius).abs())
        inside |= d < cyl.radius
    return torch.where(inside, torch.zeros_like(best), best)


def sample_free_poses(
    stage: Stage, count: int, generator: torch.Generator, min_clearance: float | None = None
) -> torch.Tensor:
    """``[count, 3]`` float64 poses uniform in the interior (and yaw in (-pi, pi]) whose LIDAR origin is at least
    ``min_clearance`` (default: the 0.2 m collision distance) from every obstacle and whose footprint touches
    nothing."""
    from tb3nav.envs.simulator import beam_angles
    from tb3nav.envs.tensor_sim import TensorSimulator  # only its contact test; the clearance is exact_clearance's

    min_clearance = task_facts().collision_distance if min_clearance is None else min_clearance
    x0, x1, y0, y1 = stage.interior
    out = []
    have = 0
    while have < count:
        u = torch.rand(4 * count, 3, generator=generator, dtype=torch.float64)
        poses = torch.stack([x0 + u[:, 0] * (x1 - x0), y0 + u[:, 1] * (y1 - y0), math.pi * (2 * u[:, 2] - 1)], -1)
        keep = exact_clearance(stage, poses) >= min_clearance
        probe = TensorSimulator(stage, poses.shape[0], beam_angles(10)[0])
        probe.set_poses(torch.arange(poses.shape[0]), poses)
        keep &= ~probe.in_contact()
        out.append(poses[keep])
        have += int(keep.sum())
    return torch.cat(out)[:count]
