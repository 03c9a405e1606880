"""The PyBullet backend against closed-form geometry and the unicycle (tb3nav.envs.pybullet_sim)."""

from __future__ import annotations

import math

import pybullet as p
import pytest
import torch

from conftest import random_body_velocities
from tb3nav.envs.pybullet_sim import MAX_RAYS_PER_CALL, PyBulletSimulator
from tb3nav.envs.simulator import beam_angles, gazebo_beam_angles
from tb3nav.envs.stages import load_stage, robot_facts

FACTS = robot_facts()
MOUNT_X = FACTS.lidar_mount[0]
PERIOD = 0.15


def make(stage="1", n=1, beams=360, **kw) -> PyBulletSimulator:
    return PyBulletSimulator(load_stage(stage), n, beam_angles(beams)[0], **kw)


def pose(*rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


def lidar_origin(x, y, yaw):
    return x + MOUNT_X * math.cos(yaw), y + MOUNT_X * math.sin(yaw)


def square_range(ox, oy, angle, half):
    """Distance from (ox, oy) along ``angle`` to the boundary of the square [-half, half]²."""
    c, s = math.cos(angle), math.sin(angle)
    hits = []
    if abs(c) > 1e-12:
        hits += [((half if c > 0 else -half) - ox) / c]
    if abs(s) > 1e-12:
        hits += [((half if s > 0 else -half) - oy) / s]
    return min(t for t in hits if t > 0)


@pytest.fixture
def sim_stage1():
    sim = make("1", 1)
    yield sim
    sim.close()


@pytest.mark.parametrize("heading", [0.0, 0.4, 1.3, 2.6, -2.0, math.pi])
def test_beams_hit_arena_walls_at_analytic_range(sim_stage1, heading):
    x, y = 0.7, -0.4
    sim_stage1.set_poses(torch.tensor([0]), pose([x, y, heading]))
    ranges = sim_stage1.scan()[0].double()
    ox, oy = lidar_origin(x, y, heading)
    half = load_stage("1").interior[1]  # inner faces at +/- 2.35 m
    expected = torch.tensor([square_range(ox, oy, heading + a, half) for a in gazebo_beam_angles().tolist()])
    expected = expected.clamp(FACTS.lidar_range_min, FACTS.lidar_range_max)
    assert (ranges - expected).abs().max().item() < 2e-3


def test_beam_through_cylinder_in_stage2():
    stage = load_stage("2")
    cyl = stage.cylinders[0]
    sim = PyBulletSimulator(stage, 1, beam_angles(360)[0])
    try:
        for offset, bearing in [(0.9, 0.0), (1.2, 2.0), (0.6, -1.0)]:
            # Put the LIDAR ``offset`` m from the cylinder's axis and point beam 0 (the heading) at the axis.
            ox = cyl.center[0] - offset * math.cos(bearing)
            oy = cyl.center[1] - offset * math.sin(bearing)
            x, y = ox - MOUNT_X * math.cos(bearing), oy - MOUNT_X * math.sin(bearing)
            sim.set_poses(torch.tensor([0]), pose([x, y, bearing]))
            got = sim.scan()[0, 0].item()
            # 64-gon prism straddling the circle: head-on error <= 0.09 mm by construction; 1 mm asked.
            assert abs(got - (offset - cyl.radius)) < 1e-3, (offset, bearing, got)
            # Clearance: the nearest of the four walls and the true circles.
            half = stage.interior[1]
            nearest = min(
                [half - abs(ox), half - abs(oy)]
                + [math.hypot(ox - c.center[0], oy - c.center[1]) - c.radius for c in stage.cylinders]
            )
            # (1e-4: the data turns walls by 1.5708 or 3.14159 rad, so their faces sit microns off +/- 2.35.)
            assert abs(sim.clearance()[0].item() - min(nearest, sim.clearance_cap)) < 1e-4
    finally:
        sim.close()


def test_clearance_equals_distance_to_nearest_wall(sim_stage1):
    half = 2.35
    for x, y, yaw in [(1.9, 0.3, 0.2), (-0.5, -2.0, 2.0), (0.0, 0.0, -1.0), (2.1, 2.0, 0.7)]:
        sim_stage1.set_poses(torch.tensor([0]), pose([x, y, yaw]))
        ox, oy = lidar_origin(x, y, yaw)
        expected = min(half - abs(ox), half - abs(oy))
        expected_capped = min(expected, sim_stage1.clearance_cap)
        assert sim_stage1.clearance_cap >= 0.5
        assert abs(sim_stage1.clearance()[0].item() - expected_capped) < 1e-4  # walls turned by 1.5708 rad, not π/2
        # ...and agrees with the minimum of a full 360-beam scan up to the 1-degree spacing.
        assert sim_stage1.scan()[0].min().item() == pytest.approx(expected, abs=2e-3)


def test_kinematic_straight_and_turn_in_place_are_exact():
    sim = make("1", 2)
    try:
        sim.set_poses(torch.arange(2), pose([0.0, 0.0, 0.5], [-1.0, 1.0, 2.0]))
        sim.advance(torch.tensor([0.2, 0.0]), torch.tensor([0.0, 1.5]), PERIOD)
        got = sim.poses()
        assert got[0, 0].item() == pytest.approx(0.2 * PERIOD * math.cos(0.5), abs=1e-9)
        assert got[0, 1].item() == pytest.approx(0.2 * PERIOD * math.sin(0.5), abs=1e-9)
        assert got[0, 2].item() == pytest.approx(0.5, abs=1e-12)
        assert got[1, :2].tolist() == pytest.approx([-1.0, 1.0], abs=1e-12)
        assert got[1, 2].item() == pytest.approx(2.0 + 1.5 * PERIOD, abs=1e-9)
    finally:
        sim.close()


def test_dynamic_tracks_unicycle_within_5_percent():
    v, w = 0.2, 1.5
    sim = make("1", 2, motion="dynamic")
    try:
        sim.set_poses(torch.arange(2), pose([-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]))
        linear, angular = torch.tensor([v, 0.0]), torch.tensor([0.0, w])
        # Two periods to get up to speed from rest (the unicycle jumps to v at once; with 10 solver iterations the
        # motors need about 0.2 s), then one measured.
        sim.advance(linear, angular, PERIOD)
        sim.advance(linear, angular, PERIOD)
        before = sim.poses()
        sim.advance(linear, angular, PERIOD)
        after = sim.poses()
        moved = torch.linalg.vector_norm(after[0, :2] - before[0, :2]).item()
        assert moved == pytest.approx(v * PERIOD, rel=0.05)
        turned = math.remainder(after[1, 2].item() - before[1, 2].item(), 2 * math.pi)
        assert turned == pytest.approx(w * PERIOD, rel=0.05)
        # Straight stays straight and turning in place stays in place (within a few millimetres).
        assert abs(after[0, 1].item()) < 5e-3
        assert torch.linalg.vector_norm(after[1, :2] - torch.tensor([1.0, 0.0], dtype=torch.float64)) < 5e-3
        # From rest the first period covers most of the distance (measured: about 70 %).
        sim.set_poses(torch.tensor([0]), pose([-1.0, 0.0, 0.0]))
        sim.advance(linear, angular, PERIOD)
        assert 0.5 * v * PERIOD < sim.poses()[0, 0].item() + 1.0 < 1.05 * v * PERIOD
    finally:
        sim.close()


@pytest.mark.parametrize("motion", ["kinematic", "dynamic"])
def test_set_poses_for_a_subset_leaves_the_others(motion):
    sim = make("4", 4, beams=10, motion=motion)
    try:
        sim.set_poses(torch.arange(4), pose([0.0, 0.0, 0.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 2.0], [0.5, -0.5, -1.0]))
        sim.advance(torch.full((4,), 0.15), torch.full((4,), 0.5), PERIOD)
        before, scans_before = sim.poses(), sim.scan()
        new = pose([1.0, -1.0, 0.3], [-1.0, 1.0, -0.3])
        sim.set_poses(torch.tensor([1, 3]), new)
        after = sim.poses()
        assert torch.equal(after[[0, 2]], before[[0, 2]])
        assert torch.allclose(after[[1, 3]], new, atol=1e-6)
        assert torch.equal(sim.scan()[[0, 2]], scans_before[[0, 2]])
    finally:
        sim.close()


@pytest.mark.parametrize("motion", ["kinematic", "dynamic"])
def test_in_contact_touching_wall_and_free_space(motion):
    sim = make("1", 3, beams=10, motion=motion)
    front = FACTS.base_box_center[0] + FACTS.base_box_size[0] / 2  # base box front face, 0.038 m ahead
    try:
        sim.set_poses(
            torch.arange(3),
            pose([2.35 - front, 0.0, 0.0], [2.35 - front + 0.01, 0.5, 0.0], [0.0, 0.0, 0.0]),
        )
        assert sim.in_contact().tolist() == [True, True, False]
        sim.set_poses(torch.tensor([0]), pose([2.35 - front - 0.01, 0.0, 0.0]))  # 1 cm short of the wall
        assert not sim.in_contact()[0]
    finally:
        sim.close()


def test_many_robots_scan_like_each_alone():
    n = 50
    assert n * 360 > MAX_RAYS_PER_CALL  # needs more than one rayTestBatch call
    gen = torch.Generator().manual_seed(0)
    poses = torch.empty(n, 3, dtype=torch.float64)
    poses[:, :2] = (torch.rand(n, 2, generator=gen, dtype=torch.float64) - 0.5) * 3.6
    poses[:, 2] = (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5) * 2 * math.pi
    many, alone = make("4", n), make("4", 1)
    try:
        many.set_poses(torch.arange(n), poses)
        scans = many.scan()
        assert scans.shape == (n, 360)
        for i in range(n):
            alone.set_poses(torch.tensor([0]), poses[i : i + 1])
            assert torch.allclose(scans[i], alone.scan()[0], atol=1e-4), i
    finally:
        many.close()
        alone.close()


def test_dynamic_robots_move_as_if_alone_in_their_world():
    """Each copy's physics is independent of the others' (sorted contact pairs: deterministicOverlappingPairs), so a
    robot's dynamic trajectory does not depend on N or on its copy's place."""
    ang = beam_angles(10)[0]
    four = PyBulletSimulator(load_stage("1"), 4, ang, motion="dynamic")
    two = PyBulletSimulator(load_stage("1"), 2, ang, motion="dynamic")
    try:
        gen = torch.Generator().manual_seed(0)
        for _ in range(8):
            linear, angular = random_body_velocities(4, gen)
            four.advance(linear, angular, 0.15)
            two.advance(linear[2:], angular[2:], 0.15)
        assert float((four.poses()[2:] - two.poses()).abs().max()) < 1e-8
        start = torch.tensor(load_stage("1").start_pose[:2], dtype=torch.float64)
        assert float((four.poses()[2:, :2] - start).norm(dim=-1).min()) > 0.05  # they did move
    finally:
        four.close()
        two.close()


def test_stage6_free_walls_restored_after_push():
    stage = load_stage("6")
    wall = next(b for b in stage.dynamic_boxes if b.name == "inner_wall_1")  # 1.0 x 0.15 at (-1.5, 1.0), yaw 0
    sim = PyBulletSimulator(stage, 1, beam_angles(10)[0], motion="dynamic")
    try:
        k = sim._free_walls.index(wall)
        body = sim._free_bodies[0][k]
        rest = p.getBasePositionAndOrientation(body, physicsClientId=sim._client)
        # Face the wall from below (+y heading), base box front 2 cm from its face, and drive into it.
        start_y = wall.center[1] - wall.size[1] / 2 - 0.038 - 0.02
        sim.set_poses(torch.tensor([0]), pose([wall.center[0], start_y, math.pi / 2]))
        for _ in range(8):
            sim.advance(torch.tensor([0.22]), torch.tensor([0.0]), PERIOD)
        pushed = p.getBasePositionAndOrientation(body, physicsClientId=sim._client)
        assert pushed[0][1] - rest[0][1] > 0.02  # the wall moved
        assert sim.clearance()[0].item() < 0.2
        sim.set_poses(torch.tensor([0]), pose([0.0, 0.0, 0.0]))
        back = p.getBasePositionAndOrientation(body, physicsClientId=sim._client)
        assert back[0] == pytest.approx(rest[0], abs=1e-9)
        assert back[1] == pytest.approx(rest[1], abs=1e-9)
    finally:
        sim.close()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"motion": "teleport"}, "env.motion"),
        ({"physics_dt": 0.0}, "env.physics_dt"),
        ({"physics_dt": 0.15}, "env.physics_dt"),
        ({"ray_threads": -1}, "env.ray_threads"),
        ({"device": "meta"}, "env.device"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        make("1", 1, beams=10, **kwargs)


def test_bad_robot_count_and_close_is_idempotent():
    with pytest.raises(ValueError, match="env.num_robots"):
        PyBulletSimulator(load_stage("1"), 0, beam_angles(10)[0])
    sim = make("1", 1, beams=10)
    sim.close()
    sim.close()


@pytest.mark.parametrize("motion", ["kinematic", "dynamic"])
def test_lidar_inside_an_obstacle_reads_zero_clearance_and_contact(motion):
    # Stage 4's inner_wall_1: 1.0 x 0.15 m centred at (-2.0, -1.5). Put the LIDAR axis inside it (only a teleport can),
    # where every ray starts inside the shape and sees nothing of it.
    sim = make("4", 2, beams=10, motion=motion)
    try:
        sim.set_poses(torch.arange(2), pose([-2.0 - MOUNT_X, -1.5, 0.0], [0.0, -0.5, 0.0]))
        assert sim.clearance()[0].item() == 0.0
        assert sim.clearance()[1].item() > 0.3
        assert sim.in_contact().tolist() == [True, False]
    finally:
        sim.close()


@pytest.mark.parametrize("motion", ["kinematic", "dynamic"])
def test_scan_and_clearance_follow_every_pose_change(motion):
    # scan() and clearance() share LIDAR origins cached per pose state: a set_poses() or an advance() must drop them
    moved = pose([0.5, 0.2, 1.0], [-0.4, 0.3, -2.0])
    sim, fresh = make("4", 2, beams=10, motion=motion), make("4", 2, beams=10, motion=motion)
    try:
        sim.scan(), sim.clearance()
        sim.set_poses(torch.arange(2), moved)
        fresh.set_poses(torch.arange(2), moved)
        assert torch.equal(sim.scan(), fresh.scan())
        assert torch.equal(sim.clearance(), fresh.clearance())
        for s in (sim, fresh):
            s.advance(torch.full((2,), 0.2, dtype=torch.float64), torch.full((2,), 1.0, dtype=torch.float64), 0.15)
        assert not torch.allclose(sim.poses(), moved)
        assert torch.equal(sim.scan(), fresh.scan()) and torch.equal(sim.clearance(), fresh.clearance())
    finally:
        sim.close(), fresh.close()
