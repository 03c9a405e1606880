"""The tensor backend against PyBullet (kinematic, noise off): LIDAR ranges, motion, contact, and the whole env.

The criteria, on every stage: rays meeting a surface within 60 degrees of head-on agree within 1 mm, misses
are identical, the 99.9th percentile of all differences is within 5 mm. Two measured exceptions are asserted
apart, with their own bounds, instead of being hidden (benchmarks/backend_agreement.py reports them in full):
- *edge rays* (passing within 1 mm of a box corner or a cylinder's silhouette) can differ by metres: Bullet's
  ray-triangle test accepts hits ~1e-4 of a triangle's size outside its edges, and cylinders are 64-gons there;
- stage 6's free walls are ``GEOM_BOX`` bodies in the PyBullet backend, whose collision margin shortens head-on
  ranges by up to ~1.6 mm (the static geometry is one exact mesh and agrees within a micron).
"""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("pybullet")

from tb3nav.envs.pybullet_sim import PyBulletSimulator  # noqa: E402
from tb3nav.envs.simulator import gazebo_beam_angles  # noqa: E402
from tb3nav.envs.stages import known_stages, load_stage, robot_facts, task_facts  # noqa: E402
from tb3nav.envs.tensor_sim import TensorSimulator  # noqa: E402
from benchmarks.backend_agreement import HEAD_ON_DEG, TAIL_M, compare_stage  # noqa: E402
from exact_geometry import exact_clearance, exact_ranges  # noqa: E402

POSES_PER_STAGE = 500
RMAX = robot_facts().lidar_range_max


@pytest.fixture(scope="module", params=known_stages())
def stage_report(request):
    torch.set_num_threads(1)
    return compare_stage(request.param, POSES_PER_STAGE, seed=11)


def test_ranges_agree_with_pybullet(stage_report):
    raw = stage_report["_raw"]
    pb, ts, incidence = raw["pybullet"], raw["tensor"], raw["incidence_deg"]
    clean, free = raw["clean"], raw["free"]
    assert pb.shape == ts.shape == (POSES_PER_STAGE, 360)
    err = (pb - ts).abs()
    head_on = ~torch.isnan(incidence) & (incidence <= HEAD_ON_DEG) & clean
    assert int(head_on.sum()) > 0.5 * err.numel()  # the criterion covers most rays
    assert float(err[head_on & ~free].max()) <= 1e-3
    if bool((head_on & free).any()):  # stage 6's free walls: Bullet's box margin
        assert float(err[head_on & free].max()) <= 2.5e-3  # measured: 1.73 mm over 3000 poses
    # misses identical, away from corners and silhouettes and from hits within 1 mm of range_max (measured: a
    # cylinder 15 microns short of 3.5 m, which the 64-gon puts beyond it)
    decided = clean & ((raw["exact"] - RMAX).abs() > 1e-3)
    assert int(((pb >= RMAX) != (ts >= RMAX))[decided].sum()) == 0
    assert float(torch.quantile(err.flatten(), 0.999)) <= TAIL_M
    # the edge rays are a small tail, not a systematic difference
    assert float((~clean).float().mean()) < 0.01
    assert float((err > TAIL_M).float().mean()) < 1e-3


def test_tensor_ranges_agree_with_exact_geometry(stage_report):
    raw = stage_report["_raw"]
    err = (raw["tensor"].double() - raw["exact"]).abs()
    steep = raw["clean"] & ~(raw["incidence_deg"] > 80)
    assert float(err[steep].max()) < 1e-5
    assert float(err[raw["clean"]].max()) < 1e-3


@pytest.mark.parametrize("stage_name", ["2", "4", "6"])
def test_same_actions_same_poses_contacts_and_clearance(stage_name):
    torch.set_num_threads(1)
    stage = load_stage(stage_name)
    n, steps = 8, 300
    angles = gazebo_beam_angles()[::36]
    gen = torch.Generator().manual_seed(7)
    x0, x1, y0, y1 = stage.interior
    u = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    start = torch.stack(
        [x0 + 0.3 + u[:, 0] * (x1 - x0 - 0.6), y0 + 0.3 + u[:, 1] * (y1 - y0 - 0.6), 6.28 * u[:, 2]], -1
    )
    actions = torch.rand(steps, n, 2, generator=gen)
    linear = (actions[..., 0] * 0.22).double()
    angular = ((2 * actions[..., 1] - 1) * 2.84).double()
    pybullet = PyBulletSimulator(stage, n, angles, motion="kinematic")
    tensor = TensorSimulator(stage, n, angles)
    contacts = 0
    try:
        for sim in (pybullet, tensor):
            sim.set_poses(torch.arange(n), start)
        for t in range(steps):
            for sim in (pybullet, tensor):
                sim.advance(linear[t], angular[t], task_facts().control_period)
            p_pb, p_ts = pybullet.poses(), tensor.poses()
            assert float((p_pb[:, :2] - p_ts[:, :2]).abs().max()) <= 1e-5
            dyaw = p_pb[:, 2] - p_ts[:, 2]
            assert float(torch.atan2(torch.sin(dyaw), torch.cos(dyaw)).abs().max()) <= 1e-5
            cap = min(pybullet.clearance_cap, tensor.clearance_cap)
            c_pb, c_ts = pybullet.clearance().clamp(max=cap), tensor.clearance().clamp(max=cap)
            # PyBullet's clearance is closed-form on the true circles too: same numbers up to rounding
            assert torch.allclose(c_pb, c_ts, atol=1e-9, rtol=0)
            assert torch.equal(c_ts < 0.2, c_pb < 0.2)
            hit_pb, hit_ts = pybullet.in_contact(), tensor.in_contact()
            # PyBullet counts closest points within 1 mm as touching (CONTACT_TOLERANCE), and its wheels (URDF
            # cylinders loaded as convex hulls) read about 2 mm closer than the true cylinder (measured: 0.78 mm
            # where the exact gap is 2.8 mm). So: the tensor footprint touching implies PyBullet contact, and
            # PyBullet contact implies the exact footprint within 4 mm.
            assert bool((hit_pb | ~hit_ts).all())
            assert bool((~hit_pb | tensor._contact(4e-3)).all())
            contacts += int(hit_ts.sum())
            # keep the robots inside: back to the start pose when they drift into an obstacle or out
            lost = (c_ts <= 0.0) | (p_ts[:, 0] < x0) | (p_ts[:, 0] > x1) | (p_ts[:, 1] < y0) | (p_ts[:, 1] > y1)
            if bool(lost.any()):
                ids = lost.nonzero().flatten()
                for sim in (pybullet, tensor):
                    sim.set_poses(ids, start[ids])
    finally:
        pybullet.close()
    assert contacts > 0  # the drive reached obstacles, so the contact comparison meant something


def test_exact_clearance_reference_is_independent():
    """The float64 reference used above, checked by hand on stage 1: 0.1 m from the east wall's inner face."""
    poses = torch.tensor([[2.35 - 0.1 + 0.032, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    # 1e-9, not rounding: the data's walls have yaw 1.5708, not pi / 2
    assert exact_clearance(load_stage("1"), poses).tolist() == pytest.approx([0.1, 2.35 - 0.032], abs=1e-9)


@pytest.mark.parametrize("beams", [10, 360])
def test_env_level_rollouts_agree(beams):
    from tb3nav.envs.nav_env import TurtleBot3NavEnv

    torch.set_num_threads(1)
    n, steps = 8, 250
    common = dict(stage="4", num_robots=n, beams=beams, lidar_noise=False, motion="kinematic")
    envs = [TurtleBot3NavEnv(backend=b, seed=3, **common) for b in ("pybullet", "tensor")]
    gen = torch.Generator().manual_seed(5)
    actions = torch.rand(steps, n, 2, generator=gen)
    actions[..., 1] = 2 * actions[..., 1] - 1
    try:
        tds = [env.reset() for env in envs]
        assert torch.allclose(tds[0]["observation"], tds[1]["observation"], atol=1e-6)
        lidar_diffs, ends = [], 0
        for t in range(steps):
            outs = []
            for k, env in enumerate(envs):
                tds[k]["action"] = actions[t].clone()
                stepped, tds[k] = env.step_and_maybe_reset(tds[k])
                outs.append(stepped["next"])
            a, b = outs
            for key in ("reward", "done", "terminated", "truncated", "success", "collision", "timeout"):
                assert torch.equal(a[key], b[key]), f"step {t}: {key}"
            for key in ("goal", "prev_action"):
                assert torch.allclose(a[key], b[key], atol=1e-5), f"step {t}: {key}"
            lidar_diffs.append((a["lidar"] - b["lidar"]).abs().flatten())
            ends += int(a["done"].sum())
        diffs = torch.cat(lidar_diffs) * RMAX  # scaled observations back to metres
        assert float(torch.quantile(diffs, 0.999)) <= TAIL_M
        assert float((diffs > 1e-3).float().mean()) < 2e-3  # edge rays only
        assert ends > 0  # episodes did end (collisions at least), so the outcome comparison meant something
    finally:
        for env in envs:
            env.close()


def test_head_on_criterion_uses_the_hit_normal():
    """Incidence from the analytic normal: a wall seen at 0, 45 and 80 degrees (stage 1, LIDAR at the origin)."""
    angles = torch.tensor([0.0, math.pi / 4, math.radians(80)], dtype=torch.float64)
    pose = torch.tensor([[0.032, 0.0, 0.0]], dtype=torch.float64)
    out = exact_ranges(load_stage("1"), pose, angles)
    # the 45-degree ray meets the east wall (x = 2.35) first; the 80-degree one the north wall at 10 degrees
    assert out["incidence_deg"][0].tolist() == pytest.approx([0.0, 45.0, 10.0], abs=1e-3)
    assert out["range"][0, 1].item() == pytest.approx(2.35 * math.sqrt(2), abs=1e-4)
