"""Exact-geometry tests of the batched tensor backend (tb3nav.envs.tensor_sim)."""

from __future__ import annotations

import math

import pytest
import torch

from tb3nav.envs.geometry import unicycle_step
from tb3nav.envs.simulator import beam_angles, gazebo_beam_angles
from tb3nav.envs.stages import Box, Cylinder, GoalRule, Stage, known_stages, load_stage, robot_facts
from tb3nav.envs.tensor_sim import TensorSimulator
from exact_geometry import exact_clearance, exact_ranges

F64 = torch.float64
FACTS = robot_facts()
RMIN, RMAX = FACTS.lidar_range_min, FACTS.lidar_range_max
MOUNT = FACTS.lidar_mount[0]  # -0.032: the LIDAR sits behind base_footprint


def _square_walls(half: float = 2.35, thickness: float = 0.15) -> tuple[Box, ...]:
    c = half + thickness / 2
    length = 2 * half + 2 * thickness
    return (
        Box("w", (0.0, c), (length, thickness, 0.5), 0.0, 0.25),
        Box("s", (0.0, -c), (length, thickness, 0.5), 0.0, 0.25),
        Box("e", (c, 0.0), (length, thickness, 0.5), math.pi / 2, 0.25),
        Box("o", (-c, 0.0), (length, thickness, 0.5), math.pi / 2, 0.25),
    )


def _stage(*obstacles) -> Stage:
    return Stage(
        key="test",
        description="test arena",
        walls=_square_walls(),
        obstacles=tuple(obstacles),
        interior=(-2.35, 2.35, -2.35, 2.35),
        start_pose=(0.0, 0.0, 0.0),
        goals=GoalRule("list", points=((0.0, 0.0),)),
    )


def _sim(stage, poses, angles=None, **kw) -> TensorSimulator:
    poses = torch.as_tensor(poses, dtype=F64).reshape(-1, 3)
    angles = gazebo_beam_angles() if angles is None else torch.as_tensor(angles, dtype=F64)
    sim = TensorSimulator(stage, poses.shape[0], angles, **kw)
    sim.set_poses(torch.arange(poses.shape[0]), poses)
    return sim


def _pose_with_lidar_at(x: float, y: float, yaw: float) -> tuple[float, float, float]:
    """The base pose whose LIDAR origin is at (x, y)."""
    return (x - MOUNT * math.cos(yaw), y - MOUNT * math.sin(yaw), yaw)


@pytest.mark.parametrize("ray_dtype", [torch.float32, torch.float64])
def test_beams_hit_arena_walls_at_analytic_range(ray_dtype):
    sim = _sim(load_stage("1"), [(0.0, 0.0, 0.0), (0.5, -1.0, 0.3)], [0.0, math.pi / 2, math.pi, -math.pi / 2],
               ray_dtype=ray_dtype)
    ranges = sim.scan().double()
    assert ranges.dtype == F64 and sim.scan().dtype == ray_dtype
    # robot 0: LIDAR at (-0.032, 0), inner faces at +/-2.35
    assert torch.allclose(ranges[0], torch.tensor([2.382, 2.35, 2.318, 2.35], dtype=F64), atol=1e-5)
    # robot 1 at yaw 0.3: the forward beam meets x = 2.35 at (2.35 - lx) / cos(0.3), unless y leaves first
    lx, ly = 0.5 + MOUNT * math.cos(0.3), -1.0 + MOUNT * math.sin(0.3)
    expected = [
        (2.35 - lx) / math.cos(0.3),
        (2.35 - ly) / math.cos(0.3),  # beam at 0.3 + pi/2 meets y = 2.35 (checked: x stays inside)
        (2.35 + lx) / math.cos(0.3),
        (2.35 + ly) / math.cos(0.3),
    ]
    assert ranges[1].tolist() == pytest.approx([min(e, RMAX) for e in expected], abs=1e-5)
    assert float(ranges[1, 1]) == RMAX  # 3.517 m: beyond range_max


def test_rotated_box_face_at_analytic_range():
    yaw = 0.7
    box = Box("rot", (1.0, 0.5), (0.6, 0.3, 0.5), yaw, 0.25)
    # a beam from the LIDAR at (0, 0) towards the centre of the box's -x face, and one 25 degrees off it
    normal = (-math.cos(yaw), -math.sin(yaw))  # outward normal of the -x face
    face_point = (1.0 + 0.3 * normal[0], 0.5 + 0.3 * normal[1])
    heading = math.atan2(face_point[1], face_point[0])
    angles = [0.0, math.radians(7.0)]
    sim = _sim(_stage(box), [_pose_with_lidar_at(0.0, 0.0, heading)], angles, ray_dtype=torch.float64)
    got = sim.scan()[0]
    for k, a in enumerate(angles):
        d = (math.cos(heading + a), math.sin(heading + a))
        # plane of the face: n . (p - face_point) = 0
        t = (normal[0] * face_point[0] + normal[1] * face_point[1]) / (normal[0] * d[0] + normal[1] * d[1])
        hit = (t * d[0] - 1.0, t * d[1] - 0.5)
        along_face = -math.sin(yaw) * hit[0] + math.cos(yaw) * hit[1]
        assert abs(along_face) < 0.15  # the hit lies on the face
        assert float(got[k]) == pytest.approx(t, abs=1e-9)


@pytest.mark.parametrize("ray_dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-9)])
def test_cylinder_head_on_and_near_tangent(ray_dtype, tol):
    r = 0.15
    stage = _stage(Cylinder("c", (1.0, 1.0), r, 0.5, 0.25))  # exact square walls (the data's yaw is 1.5708)
    offsets = [0.0, 0.1499, r * (1 - 1e-6), r * (1 + 1e-4)]  # head-on, near tangent, tangent, just past
    angles = [math.asin(h / 1.0) for h in offsets]
    sim = _sim(stage, [_pose_with_lidar_at(0.0, 1.0, 0.0)], angles, ray_dtype=ray_dtype)
    got = sim.scan()[0].double()
    for k, h in enumerate(offsets):
        if h <= r:
            expected = math.sqrt(1.0 - h * h) - math.sqrt(r * r - h * h)
            # near tangency the range is ill-conditioned: d range / d h = h / sqrt(r^2 - h^2)
            slack = tol * (1 + h / max(math.sqrt(r * r - h * h), 1e-3))
            assert float(got[k]) == pytest.approx(expected, abs=slack)
        else:  # passes the cylinder: the ray meets the east wall
            assert float(got[k]) == pytest.approx(2.35 / math.cos(angles[k]), abs=tol)
    assert float(got[0]) == pytest.approx(0.85, abs=tol)


def test_misses_read_range_max():
    # from near the south-west corner along the diagonal the nearest wall is about 6 m away
    sim = _sim(load_stage("1"), [_pose_with_lidar_at(-2.0, -2.0, math.pi / 4)], [0.0, 0.01, -0.01])
    assert sim.scan()[0].tolist() == [RMAX, RMAX, RMAX]
    # outside every arena copy (far from everything): all misses, no contact, clearance at the cap
    far = _sim(load_stage("6"), [(100.0, -50.0, 1.0)])
    assert bool((far.scan() == RMAX).all())
    assert not bool(far.in_contact().any())
    assert float(far.clearance()[0]) == far.clearance_cap


def test_rays_starting_inside_an_obstacle_do_not_see_it():
    # LIDAR 0.05 m in front of the east wall's inner face: the ray starts at 0.12 m, inside the wall, and the
    # wall is not seen (nothing lies beyond it): range_max. Backwards, the west wall is 4.65 m away: a miss too.
    sim = _sim(load_stage("1"), [_pose_with_lidar_at(2.30, 0.0, 0.0)], [0.0, 0.4, math.pi / 2])
    got = sim.scan()[0]
    assert float(got[0]) == RMAX and float(got[1]) == RMAX
    assert float(got[2]) == pytest.approx(2.35, abs=1e-5)  # sideways the north wall is seen normally
    # LIDAR 0.05 m from a cylinder's surface: the ray starts inside the cylinder, so it reads the east wall
    sim = _sim(load_stage("2"), [_pose_with_lidar_at(0.80, 1.0, 0.0)], [0.0])
    assert float(sim.scan()[0, 0]) == pytest.approx(2.35 - 0.80, abs=1e-5)
    # a wall between 0.12 m and the origin... a surface nearer than range_min but the start point beyond the
    # whole obstacle: a 0.05 m thin box 0.03 m ahead is skipped, the wall behind is seen
    thin = Box("thin", (0.055, 0.0), (0.05, 1.0, 0.5), 0.0, 0.25)
    sim = _sim(_stage(thin), [_pose_with_lidar_at(0.0, 0.0, 0.0)], [0.0])
    assert float(sim.scan()[0, 0]) == pytest.approx(2.35, abs=1e-5)
    # and the clearance still sees what the rays cannot
    assert float(sim.clearance()[0]) == pytest.approx(0.03, abs=1e-12)


def test_scan_matches_float64_slab_reference_on_random_poses():
    gen = torch.Generator().manual_seed(3)
    angles = gazebo_beam_angles()
    for name in known_stages():
        stage = load_stage(name)
        x0, x1, y0, y1 = stage.extent
        u = torch.rand(96, 3, generator=gen, dtype=F64)
        # anywhere in and around the arena, in contact or not: culling and the inside rules must hold everywhere
        poses = torch.stack([x0 - 1 + u[:, 0] * (x1 - x0 + 2), y0 - 1 + u[:, 1] * (y1 - y0 + 2), 6.3 * u[:, 2] - 3.15],
                            -1)
        sim = _sim(stage, poses, angles, ray_dtype=torch.float64)
        ref = exact_ranges(stage, sim.poses(), angles)
        clean = ref["edge_gap"] > 1e-7  # rays that graze a corner within 0.1 micron are a coin toss
        err = (sim.scan() - ref["range"]).abs()[clean]
        assert float(err.max()) < 1e-9, f"stage {name}"
        # float32: a few 1e-7 m of rounding, amplified by 1 / cos(incidence) for grazing rays
        sim32 = _sim(stage, poses, angles)
        err32 = (sim32.scan().double() - ref["range"]).abs()
        steep = (ref["edge_gap"] > 1e-5) & ~(ref["incidence_deg"] > 80)  # NaN (a miss) counts as steep
        assert float(err32[steep].max()) < 1e-5, f"stage {name} float32"
        assert float(err32[ref["edge_gap"] > 1e-5].max()) < 1e-3, f"stage {name} float32 grazing"


def test_clearance_matches_analytic_distance():
    gen = torch.Generator().manual_seed(1)
    rot = Box("rot", (0.8, -0.6), (0.7, 0.2, 0.5), 0.9, 0.25)
    cyl = Cylinder("c", (-0.9, 0.7), 0.2, 0.5, 0.25)
    for stage in (_stage(rot, cyl), load_stage("3"), load_stage("6")):
        x0, x1, y0, y1 = stage.interior
        u = torch.rand(400, 3, generator=gen, dtype=F64)
        poses = torch.stack([x0 + u[:, 0] * (x1 - x0), y0 + u[:, 1] * (y1 - y0), 6.28 * u[:, 2] - 3.14], -1)
        sim = _sim(stage, poses)
        expected = exact_clearance(stage, poses).clamp(max=sim.clearance_cap)
        assert torch.allclose(sim.clearance(), expected, atol=1e-12, rtol=0)
    # hand-made: LIDAR 0.1 m from the rotated box's long face, 0.05 m from the cylinder's surface, inside the box
    n = (-math.sin(0.9), math.cos(0.9))  # the +y face's outward normal
    sim = _sim(_stage(rot, cyl), [
        _pose_with_lidar_at(0.8 + 0.2 * n[0], -0.6 + 0.2 * n[1], 0.3),
        _pose_with_lidar_at(-0.9 + 0.25, 0.7, 2.0),
        _pose_with_lidar_at(0.8, -0.6, 0.0),
    ])
    assert sim.clearance().tolist() == pytest.approx([0.1, 0.05, 0.0], abs=1e-12)


def test_in_contact_with_wall_box_and_cylinder_only_when_touching():
    rot = Box("rot", (1.0, -1.0), (0.6, 0.3, 0.5), 0.5, 0.25)
    stage = _stage(rot, Cylinder("c", (-1.0, 1.0), 0.15, 0.5, 0.25))
    front = FACTS.base_box_center[0] + FACTS.base_box_size[0] / 2  # 0.038: the base box's front face
    wheel_side = FACTS.wheel_separation / 2 + FACTS.wheel_width / 2  # 0.089: the wheels' outer faces
    poses = [
        (2.35 - front + 1e-4, 0.0, 0.0),  # base box 0.1 mm into the east wall
        (2.35 - front - 1e-4, 0.0, 0.0),  # 0.1 mm short of it
        (0.0, 2.35 - wheel_side + 1e-4, 0.0),  # a wheel 0.1 mm into the north wall
        (0.0, 2.35 - wheel_side - 1e-4, 0.0),
        (-1.0, 1.0 - 0.15 - wheel_side + 1e-4, 0.0),  # a wheel into the cylinder from below
        (-1.0, 1.0 - 0.15 - wheel_side - 1e-4, 0.0),
        (1.0, -1.0, 1.0),  # inside the rotated box
        (1.0 + 0.35 * math.cos(0.5), -1.0 + 0.35 * math.sin(0.5), 0.5),  # base centre 0.05 m past the box end
        (0.0, 0.0, 0.3),  # free space
    ]
    contact = _sim(stage, poses).in_contact().tolist()
    assert contact == [True, False, True, False, True, False, True, True, False]
    # along a stage-4 wall: the stage data and the footprint facts, no hand-made geometry
    sim = _sim(load_stage("4"), [(1.0 - 0.075 - front + 1e-4, -1.0, 0.0), (1.0 - 0.075 - front - 1e-4, -1.0, 0.0)])
    assert sim.in_contact().tolist() == [True, False]


def test_set_poses_subset_leaves_the_others_and_wraps_yaw():
    sim = _sim(load_stage("4"), [(0.0, 0.0, 0.0)] * 5, beam_angles(10)[0])
    sim.advance(torch.full((5,), 0.2), torch.full((5,), 1.0), 0.15)
    before = sim.poses()
    scan_before = sim.scan()
    sim.set_poses(torch.tensor([1, 3]), torch.tensor([[0.5, -0.5, 4.0], [-1.0, 1.0, -4.0]], dtype=F64))
    after = sim.poses()
    keep = torch.tensor([0, 2, 4])
    assert torch.equal(after[keep], before[keep])
    assert torch.equal(sim.scan()[keep], scan_before[keep])
    assert after[1, 2].item() == pytest.approx(4.0 - 2 * math.pi)
    assert after[3, 2].item() == pytest.approx(-4.0 + 2 * math.pi)
    # a bool mask works too
    mask = torch.tensor([True, False, False, False, True])
    sim.set_poses(mask, torch.zeros(2, 3, dtype=F64))
    assert torch.equal(sim.poses()[mask], torch.zeros(2, 3, dtype=F64))


def test_unicycle_step_wraps_yaw_and_takes_the_straight_branch_for_tiny_turns():
    gen = torch.Generator().manual_seed(3)
    poses = (torch.rand(256, 3, generator=gen, dtype=F64) - 0.5) * torch.tensor([4.0, 4.0, 2 * math.pi], dtype=F64)
    v = torch.rand(256, generator=gen, dtype=F64) * 0.22
    w = (torch.rand(256, generator=gen, dtype=F64) * 2 - 1) * 2.84
    w[:32] = 0.0  # the straight-line branch
    w[32:40] = 1e-12
    got = unicycle_step(poses, v, w, 0.15)
    assert got.dtype == F64 and got.shape == (256, 3)
    assert bool((got[:, 2].abs() <= math.pi).all())
    straight = poses[:32, :2] + 0.15 * v[:32, None] * torch.stack([poses[:32, 2].cos(), poses[:32, 2].sin()], -1)
    assert float((got[:32, :2] - straight).abs().max()) < 1e-15
    assert float((got[32:40, :2] - poses[32:40, :2]).norm(dim=-1).sub(0.15 * v[32:40]).abs().max()) < 1e-12


def test_unicycle_motion_is_exact():
    sim = _sim(load_stage("1"), [(0.0, 0.0, 0.0), (0.1, 0.2, 1.0), (0.0, 0.0, 3.0)], [0.0])
    start = sim.poses()
    v = torch.tensor([0.22, 0.1, 0.0], dtype=F64)
    w = torch.tensor([0.0, 2.84, -1.0], dtype=F64)
    sim.advance(v.float(), w.float(), 0.15)  # float32 inputs, as the env passes them, become float64
    assert torch.equal(sim.poses(), unicycle_step(start, v.float().double(), w.float().double(), 0.15))
    p = sim.poses()
    assert p[0].tolist() == [float(torch.tensor(0.22).double()) * 0.15, 0.0, 0.0]
    assert p[2, 2].item() == pytest.approx(3.0 - 0.15, abs=1e-15)
    assert sim.poses().dtype == F64
    radius = 0.1 / 2.84  # a circle: 300 steps of arc come back to the closed form
    sim = _sim(load_stage("1"), [(0.1, 0.2, 1.0)], [0.0])
    for _ in range(300):
        sim.advance(v[1:2], w[1:2], 0.15)
    th = 1.0 + 2.84 * 0.15 * 300
    expected = (0.1 + radius * (math.sin(th) - math.sin(1.0)), 0.2 - radius * (math.cos(th) - math.cos(1.0)))
    assert sim.poses()[0, :2].tolist() == pytest.approx(expected, abs=1e-12)


def test_step_path_batched_like_single_robots():
    gen = torch.Generator().manual_seed(5)
    stage = load_stage("6")
    u = torch.rand(40, 3, generator=gen, dtype=F64)
    x0, x1, y0, y1 = stage.interior
    poses = torch.stack([x0 + u[:, 0] * (x1 - x0), y0 + u[:, 1] * (y1 - y0), 6.28 * u[:, 2]], -1)
    many = _sim(stage, poses, chunk_elements=5000)  # several chunks
    for i in (0, 17, 39):
        one = _sim(stage, poses[i : i + 1])
        assert torch.equal(many.scan()[i], one.scan()[0])
        assert torch.equal(many.clearance()[i], one.clearance()[0])
        assert torch.equal(many.in_contact()[i], one.in_contact()[0])
    # the GPU's fixed-width path (no sort, no trimmed lists) gives the same ranges, bit for bit
    fixed = _sim(stage, poses, chunk_elements=5000)
    fixed.trim_candidate_lists = False
    assert torch.equal(fixed.scan(), many.scan())


def test_range_min_test_is_skipped_only_where_no_surface_is_that_near(monkeypatch):
    # A thin box 0.03 m ahead of one robot: only the range_min test rejects its face (the ray starts beyond the
    # box). Chunks without such a robot skip that test; the ranges must not change, chunk by chunk.
    import tb3nav.envs.tensor_sim as tensor_sim

    thin = Box("thin", (0.055, 0.0), (0.05, 1.0, 0.5), 0.0, 0.25)
    gen = torch.Generator().manual_seed(3)
    far = torch.stack([torch.zeros(30, dtype=F64) - 1.5, torch.rand(30, generator=gen, dtype=F64) - 0.5,
                       6.28 * torch.rand(30, generator=gen, dtype=F64)], -1)
    poses = torch.cat([far[:15], torch.tensor([_pose_with_lidar_at(0.0, 0.0, 0.0)], dtype=F64), far[15:]])
    calls = []
    real = tensor_sim._nearest_hits
    monkeypatch.setattr(tensor_sim, "_nearest_hits",
                        lambda *a: calls.append(a[2] is not None) or real(*a))
    trimmed = _sim(_stage(thin), poses, chunk_elements=2000)
    got = trimmed.scan()
    assert True in calls and False in calls  # both kinds of chunk ran
    fixed = _sim(_stage(thin), poses, chunk_elements=2000)
    fixed.trim_candidate_lists = False  # tests range_min in every chunk
    assert torch.equal(got, fixed.scan())
    assert float(got[15, 0]) == pytest.approx(2.35, abs=1e-5)  # the thin box's face is not seen


@pytest.mark.parametrize(
    "device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))]
)
def test_device_handling(device):
    sim = _sim(load_stage("2"), [(0.0, 0.0, 0.0), (1.5, 1.5, 2.0)], device=device)
    assert sim.device.type == device
    for out in (sim.poses(), sim.scan(), sim.clearance(), sim.in_contact()):
        assert out.device.type == device
    sim.advance(torch.ones(2, device=device) * 0.1, torch.zeros(2, device=device), 0.15)
    if device != "cpu":  # the same numbers as on the CPU
        cpu = _sim(load_stage("2"), sim.poses().cpu())
        assert torch.allclose(sim.scan().cpu(), cpu.scan(), atol=1e-5)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"num_robots": 0}, "num_robots"),
        ({"num_robots": 2.5}, "num_robots"),
        ({"beam_angles": torch.zeros(2, 2)}, "beam_angles"),
        ({"beam_angles": torch.tensor([0.0, math.nan])}, "beam_angles"),
        ({"ray_dtype": torch.float16}, "ray_dtype"),
        ({"device": "tpu9"}, "device"),
        ({"chunk_elements": 0}, "chunk_elements"),
        ({"stage": "4"}, "stage"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, field):
    args = {"stage": load_stage("4"), "num_robots": 2, "beam_angles": beam_angles(10)[0], **kwargs}
    extra = {k: args.pop(k) for k in ("ray_dtype", "device", "chunk_elements") if k in args}
    with pytest.raises(ValueError, match=field):
        TensorSimulator(args["stage"], args["num_robots"], args["beam_angles"], **extra)


def test_bad_call_arguments_raise():
    sim = _sim(load_stage("1"), [(0.0, 0.0, 0.0)] * 3, [0.0])
    with pytest.raises(ValueError, match="poses"):
        sim.set_poses(torch.tensor([0, 1]), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="ids"):
        sim.set_poses(torch.tensor([3]), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="linear/angular"):
        sim.advance(torch.zeros(2), torch.zeros(3), 0.15)
    with pytest.raises(ValueError, match="duration"):
        sim.advance(torch.zeros(3), torch.zeros(3), 0.0)
