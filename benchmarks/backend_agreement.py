"""How closely the ``tensor`` backend's LIDAR agrees with PyBullet's ``rayTestBatch``, and both with exact geometry.

    python -m benchmarks.backend_agreement [--poses 3000] [--seed 0] [--out results/backend_agreement.json]

For every stage, ``--poses`` random free poses (uniform in the interior and in yaw; rejected when the LIDAR origin is
within 0.2 m of an obstacle, the collision distance, or the footprint touches one) are scanned with all 360 beams,
noise off, by :class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator` (``kinematic``) and
:class:`~tb3nav.envs.tensor_sim.TensorSimulator`. The report per stage: max / p99 / p99.9 of the range differences;
the max over rays meeting a surface within 60 degrees of head-on; the grazing tail (differences above 5 mm: count,
max, incidence angles, round vs flat surfaces); miss mismatches (one backend reads ``range_max``, the other not);
and each backend against ``exact_ranges``, the independent float64 slab / ray-circle caster of the tests
(``tests/exact_geometry.py``).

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
import sys
import time
from pathlib import Path

import torch

from tb3nav.envs.simulator import gazebo_beam_angles
from tb3nav.envs.stages import known_stages, load_stage, robot_facts

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from exact_geometry import exact_ranges, sample_free_poses  # noqa: E402  (the oracle lives with the tests)

__all__ = ["compare_stage", "main"]

#: head-on rays: incidence at most this many degrees from the surface normal.
HEAD_ON_DEG = 60.0
#: rays passing within this of a corner or a cylinder's silhouette are "edge rays" (``exact_ranges``'s edge_gap).
EDGE_GAP_M = 1e-3
#: differences above this are the grazing tail (the 99.9th percentile must stay within it).
TAIL_M = 5e-3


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


def compare_stage(stage_name: str, num_poses: int, seed: int = 0, batch: int = 64) -> dict:
    """Scan ``num_poses`` random free poses of one stage with both backends and exact geometry; return the figures
    (and the raw tensors under ``"_raw"``, for tests)."""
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
    return report


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=3000, help="random free poses per stage")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stages", default=",".join(known_stages()), help="comma-separated stage names")
    parser.add_argument("--out", default="results/backend_agreement.json")
    args = parser.parse_args(argv)
    if args.poses < 1:
        raise ValueError(f"--poses: must be >= 1, got {args.poses}")
    torch.set_num_threads(1)
    started = time.time()
    stages = []
    for name in args.stages.split(","):
        rep = compare_stage(name.strip(), args.poses, seed=args.seed)
        rep.pop("_raw")
        stages.append(rep)
    result = {
        "command": f"python -m benchmarks.backend_agreement --poses {args.poses} --seed {args.seed}",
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
