"""How closely the ``tensor`` backend's LIDAR agrees with PyBullet's ``rayTestBatch``, and both with exact geometry.

    python -m tb3nav.recipes.backend_agreement [--poses 3000] [--seed 0] [--out results/backend_agreement.json]

For every stage, ``--poses`` random free poses (uniform in the interior and in yaw; rejected when the LIDAR origin is
within 0.2 m of an obstacle, the collision distance, or the footprint touches one) are scanned with all 360 beams,
noise off, by :class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator` (``kinematic``) and
:class:`~tb3nav.envs.tensor_sim.TensorSimulator`. The report per stage: max / p99 / p99.9 of the range differences;
the max over rays meeting a surface within 60 degrees of head-on; the grazing tail (differences above 5 mm: count,
max, incidence angles, round vs flat surfaces); miss mismatches (one backend reads ``range_max``, the other not);
and each backend against :func:`exact_ranges`, an independent float64 slab / ray-circle caster written here; the
tensor backend's compiled kernel (``scan_kernel="fused"``) too, against exact geometry and the default kernel, unless
``--no-fused``.

*Edge rays* pass within 1 mm of a box corner or of a cylinder's silhouette (tangent). There the backends may
disagree by metres, not millimetres: Bullet's ray-triangle test accepts hits up to ~1e-4 of a triangle's size
outside its edges (``btTriangleRaycastCallback``'s edge tolerance), free walls are ``GEOM_BOX`` primitives with
rounded margins, and cylinders are 64-gons. The head-on and miss criteria are stated for the other rays; the edge
rays are counted and their worst difference reported. Stage 6's free walls are ``GEOM_BOX`` bodies in the PyBullet
backend (its static geometry is one exact mesh), so their figures are reported apart as well.

Incidence is measured from the surface normal at the exact hit (0 = head-on, 90 = grazing).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from tb3nav.envs.simulator import gazebo_beam_angles
from tb3nav.envs.stages import Stage, known_stages, load_stage, robot_facts, task_facts

__all__ = ["exact_ranges", "exact_clearance", "sample_free_poses", "compare_stage", "main"]

#: head-on rays: incidence at most this many degrees from the surface normal (issue 5).
HEAD_ON_DEG = 60.0
#: rays passing within this of a corner or a cylinder's silhouette are "edge rays" (see :func:`exact_ranges`).
EDGE_GAP_M = 1e-3
#: differences above this are the grazing tail (issue 5: the 99.9th percentile must stay within it).
TAIL_M = 5e-3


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
    from tb3nav.envs.tensor_sim import TensorSimulator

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


def _scan_in_batches(sim, poses: torch.Tensor, batch: int) -> torch.Tensor:
    rows = []
    for i in range(0, poses.shape[0], batch):
        part = poses[i : i + batch]
        padded = torch.cat([part, part[-1:].expand(batch - part.shape[0], 3)]) if part.shape[0] < batch else part
        sim.set_poses(torch.arange(batch), padded)
        rows.append(sim.scan().to("cpu", torch.float64)[: part.shape[0]])
    return torch.cat(rows)


def _quantiles(x: torch.Tensor) -> dict[str, float]:
    if x.numel() == 0:
        return {"max": 0.0, "p99": 0.0, "p99_9": 0.0}
    q = torch.quantile(x.float(), torch.tensor([0.99, 0.999]))
    return {"max": float(x.max()), "p99": float(q[0]), "p99_9": float(q[1])}


def compare_stage(stage_name: str, num_poses: int, seed: int = 0, batch: int = 64, fused: bool = False) -> dict:
    """Scan ``num_poses`` random free poses of one stage with both backends and exact geometry; return the figures
    (and the raw tensors under ``"_raw"``, for tests). ``fused``: also scan them with the tensor backend's compiled
    kernel (``scan_kernel="fused"``, one compile per stage) and report it against exact geometry and the default
    ``matmul`` kernel (``"fused_vs_exact"``, ``"fused_vs_matmul"``)."""
    from tb3nav.envs.pybullet_sim import PyBulletSimulator
    from tb3nav.envs.tensor_sim import TensorSimulator

    stage = load_stage(stage_name)
    angles = gazebo_beam_angles()
    generator = torch.Generator().manual_seed(seed)
    poses = sample_free_poses(stage, num_poses, generator)
    rmax = float(robot_facts().lidar_range_max)
    batch = min(batch, num_poses)
    pybullet = PyBulletSimulator(stage, batch, angles, motion="kinematic")
    try:
        pb = _scan_in_batches(pybullet, poses, batch)
    finally:
        pybullet.close()
    ts = _scan_in_batches(TensorSimulator(stage, batch, angles), poses, batch)
    fused_ranges = _scan_in_batches(TensorSimulator(stage, batch, angles, scan_kernel="fused"), poses, batch) \
        if fused else None
    exact = exact_ranges(stage, poses, angles)
    ref, incidence, is_round = exact["range"], exact["incidence_deg"], exact["round"]
    clean = exact["edge_gap"] > EDGE_GAP_M
    free = exact["free"]

    err = (pb - ts).abs()
    hit = ~torch.isnan(incidence)
    head_on = hit & (incidence <= HEAD_ON_DEG) & clean
    tail = err > TAIL_M
    pb_miss, ts_miss = pb >= rmax, ts >= rmax
    mismatch = pb_miss != ts_miss
    flat = hit & ~is_round

    def tail_summary(mask: torch.Tensor) -> dict:
        sel = tail & mask
        inc = incidence[sel]
        return {
            "count": int(sel.sum()),
            "max_m": float(err[sel].max()) if sel.any() else 0.0,
            "min_incidence_deg": float(inc.min()) if inc.numel() else None,
            "median_incidence_deg": float(inc.median()) if inc.numel() else None,
        }

    report = {
        "stage": stage.key,
        "poses": int(poses.shape[0]),
        "rays": int(err.numel()),
        "pybullet_vs_tensor": {
            **{f"{k}_m": v for k, v in _quantiles(err).items()},
            "head_on_max_m": float(err[head_on].max()) if head_on.any() else 0.0,
            "head_on_rays": int(head_on.sum()),
            # stage 6's free walls are GEOM_BOX bodies in PyBullet (Bullet's collision margin), the rest one mesh
            "head_on_static_max_m": float(err[head_on & ~free].max()) if (head_on & ~free).any() else 0.0,
            "head_on_free_wall_max_m": float(err[head_on & free].max()) if (head_on & free).any() else None,
            "head_on_free_wall_over_1mm": int((err[head_on & free] > 1e-3).sum()),
            "free_wall_max_m": float(err[free & clean].max()) if (free & clean).any() else None,
            "head_on_with_edge_rays_max_m": float(err[hit & (incidence <= HEAD_ON_DEG)].max()) if hit.any() else 0.0,
            "head_on_over_1mm": int((err[head_on] > 1e-3).sum()),
            "tail_over_5mm": {
                "count": int(tail.sum()),
                "fraction": float(tail.float().mean()),
                "max_m": float(err[tail].max()) if tail.any() else 0.0,
                "round": tail_summary(is_round),
                "flat": tail_summary(flat),
                "miss": tail_summary(~hit),
                "edge_rays": int((tail & ~clean).sum()),
            },
            "edge_rays": int((~clean).sum()),
            "edge_rays_max_m": float(err[~clean].max()) if (~clean).any() else 0.0,
            # away from corners and silhouettes, and from hits within 1 mm of range_max (one side of the line)
            "miss_mismatches_clean": int((mismatch & clean & ((ref - rmax).abs() > EDGE_GAP_M)).sum()),
            "round_max_m": float(err[is_round].max()) if is_round.any() else None,
            "flat_max_m": float(err[flat].max()) if flat.any() else None,
            "miss_mismatches": int(mismatch.sum()),
            "misses": int(pb_miss.sum()),
        },
        "tensor_vs_exact": {
            **{f"{k}_m": v for k, v in _quantiles((ts - ref).abs()).items()},
            "miss_mismatches": int((ts_miss != (ref >= rmax)).sum()),
        },
        "pybullet_vs_exact": {
            **{f"{k}_m": v for k, v in _quantiles((pb - ref).abs()).items()},
            "head_on_max_m": float((pb - ref).abs()[head_on].max()) if head_on.any() else 0.0,
            "miss_mismatches": int((pb_miss != (ref >= rmax)).sum()),
        },
        "_raw": {"poses": poses, "pybullet": pb, "tensor": ts, "exact": ref, "incidence_deg": incidence,
                 "round": is_round, "clean": clean, "free": free},
    }
    if fused_ranges is not None:
        steep = clean & ~(incidence > 80)  # NaN (a miss) counts as steep
        to_exact = (fused_ranges - ref).abs()
        report["fused_vs_exact"] = {
            **{f"{k}_m": v for k, v in _quantiles(to_exact).items()},
            "steep_max_m": float(to_exact[steep].max()) if steep.any() else 0.0,
            "miss_mismatches": int(((fused_ranges >= rmax) != (ref >= rmax)).sum()),
        }
        to_matmul = (fused_ranges - ts).abs()
        report["fused_vs_matmul"] = {
            **{f"{k}_m": v for k, v in _quantiles(to_matmul).items()},
            "clean_max_m": float(to_matmul[clean].max()) if clean.any() else 0.0,
        }
        report["_raw"]["fused"] = fused_ranges
    return report


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=3000, help="random free poses per stage")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stages", default=",".join(known_stages()), help="comma-separated stage names")
    parser.add_argument("--out", default="results/backend_agreement.json")
    parser.add_argument("--no-fused", action="store_true",
                        help="skip the tensor backend's compiled kernel (scan_kernel=fused: one compile per stage)")
    args = parser.parse_args(argv)
    if args.poses < 1:
        raise ValueError(f"--poses: must be >= 1, got {args.poses}")
    torch.set_num_threads(1)
    started = time.time()
    stages = []
    for name in args.stages.split(","):
        rep = compare_stage(name.strip(), args.poses, seed=args.seed, fused=not args.no_fused)
        rep.pop("_raw")
        stages.append(rep)
    result = {
        "command": "python -m tb3nav.recipes.backend_agreement " + f"--poses {args.poses} --seed {args.seed}"
                   + (" --no-fused" if args.no_fused else ""),
        "beams": 360,
        "head_on_deg": HEAD_ON_DEG,
        "edge_gap_m": EDGE_GAP_M,
        "tail_m": TAIL_M,
        "seconds": round(time.time() - started, 1),
        "stages": stages,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
