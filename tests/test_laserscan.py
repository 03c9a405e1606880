"""The ROS 2 LaserScan adapter against our simulator's scans re-expressed as LaserScan fields.

For each layout the simulator casts rays at the layout's own angles from the same poses, the readings are written
as a lidar driver would (misses as +inf for Gazebo, 0 for the LDS-01 driver), and the adapter must give back the
simulator's scan at the trained beams: exactly where the layout holds the trained angles, and from a reading
within half an increment of each beam otherwise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tb3nav.envs.laserscan import laserscan_to_ranges, scan_indices
from tb3nav.envs.simulator import beam_angles
from tb3nav.envs.stages import load_stage, robot_facts
from tb3nav.envs.tensor_sim import TensorSimulator

FACTS = robot_facts()
GAZEBO_STEP = 6.28 / 359
#: name -> (angle_min, angle_increment, count, exact): exact layouts hold every trained angle (mod 2π).
LAYOUTS = {
    "gazebo": (0.0, GAZEBO_STEP, 360, True),
    "gazebo_clockwise": (6.28, -GAZEBO_STEP, 360, True),
    "lds01_driver": (0.0, 2 * math.pi / 360, 360, False),
    "minus_pi_to_pi": (-math.pi, 2 * math.pi / 360, 360, False),
    "half_degree": (-math.pi, 2 * math.pi / 720, 720, False),
    "sparse_200": (-math.pi, 2 * math.pi / 200, 200, False),
    "gazebo_rotated": (-90 * GAZEBO_STEP, GAZEBO_STEP, 360, False),
}


def _poses(stage, count: int, seed: int) -> torch.Tensor:
    """The start pose and random poses inside the stage's interior bounding box."""
    gen = torch.Generator().manual_seed(seed)
    start = torch.tensor([stage.start_pose], dtype=torch.float64)
    xy = (torch.rand(count - 1, 2, generator=gen, dtype=torch.float64) - 0.5) * 3.0
    yaw = (torch.rand(count - 1, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    return torch.cat([start, torch.cat([xy, yaw], 1)])


def _scan(stage, poses: torch.Tensor, angles: torch.Tensor) -> np.ndarray:
    sim = TensorSimulator(stage, poses.shape[0], angles)
    sim.set_poses(torch.arange(poses.shape[0]), poses)
    return sim.scan().double().numpy()


@pytest.mark.parametrize("beams", [10, 360])
@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("stage_name", ["1", "4"])
def test_simulator_scans_as_laserscan(stage_name: str, layout: str, beams: int):
    angle_min, increment, count, exact = LAYOUTS[layout]
    stage = load_stage(stage_name)
    poses = _poses(stage, 6, seed=int(stage_name))
    trained_angles = beam_angles(beams)[0]
    ours = _scan(stage, poses, trained_angles)
    layout_angles = angle_min + torch.arange(count, dtype=torch.float64) * increment
    scans = _scan(stage, poses, layout_angles)
    indices = scan_indices(angle_min, increment, count, beams)
    gap = np.abs(np.remainder(layout_angles.numpy()[indices] - trained_angles.numpy() + math.pi, 2 * math.pi) - math.pi)
    assert gap.max() <= abs(increment) / 2 + 1e-9  # the nearest reading, never a farther one
    for robot, clean in enumerate(scans):
        for no_return in (math.inf, 0.0):  # Gazebo's plugin, the LDS-01 driver
            message = np.where(clean >= FACTS.lidar_range_max, no_return, clean)
            got = laserscan_to_ranges(message.tolist(), angle_min, increment, 0.12, 3.5, beams=beams)
            assert got.dtype == np.float32 and got.shape == (beams,)
            np.testing.assert_allclose(got, clean[indices], atol=1e-6)
            if exact:
                np.testing.assert_allclose(got, ours[robot], atol=1e-5)


def test_lds01_driver_layout_is_close_to_the_trained_scan():
    """The real driver's 2π/360 spacing drifts up to 0.6° from Gazebo's 6.28/359: most readings still agree."""
    stage = load_stage("2")
    poses = _poses(stage, 8, seed=3)
    ours = _scan(stage, poses, beam_angles(360)[0])
    angle_min, increment, count, _ = LAYOUTS["lds01_driver"]
    scans = _scan(stage, poses, angle_min + torch.arange(count, dtype=torch.float64) * increment)
    got = np.stack([laserscan_to_ranges(s, angle_min, increment, 0.12, 3.5, beams=360) for s in scans])
    assert np.median(np.abs(got - ours)) < 0.01


def test_ros_reading_conventions():
    scan = np.full(360, 2.0)
    scan[0], scan[36], scan[72], scan[108] = math.inf, math.nan, 0.0, -math.inf
    scan[144], scan[180], scan[216] = 0.05, 9.0, 0.3  # below / above the message's range, and valid
    got = laserscan_to_ranges(scan, 0.0, GAZEBO_STEP, 0.1, 8.0, beams=10)
    r_min, r_max = FACTS.lidar_range_min, FACTS.lidar_range_max
    np.testing.assert_allclose(got[:8], [r_max, r_max, r_max, r_min, r_max, r_max, 0.3, 2.0], rtol=1e-6)
    # a valid reading outside our sensor's range is clipped to it, as the env clips its scans
    far = laserscan_to_ranges(np.full(360, 6.0), 0.0, GAZEBO_STEP, 0.1, 8.0, beams=10)
    near = laserscan_to_ranges(np.full(360, 0.11), 0.0, GAZEBO_STEP, 0.1, 8.0, beams=10)
    assert (far == np.float32(r_max)).all() and (near == np.float32(r_min)).all()


def test_paper_layout_picks_the_study_indices():
    indices = scan_indices(0.0, GAZEBO_STEP, 360, 10, "paper")
    assert indices.tolist() == list(FACTS.paper_indices_10)


@pytest.mark.parametrize(
    "args, field",
    [
        ((0.0, 0.0, 360), "angle_increment"),
        ((0.0, math.nan, 360), "angle_increment"),
        ((0.0, GAZEBO_STEP, 0), "ranges"),
        ((-math.pi / 2, 2 * math.pi / 360, 180), "cover"),  # a 180-degree lidar
    ],
)
def test_bad_layouts_are_one_line_errors(args, field):
    angle_min, increment, count = args
    with pytest.raises(ValueError, match=field) as error:
        laserscan_to_ranges(np.ones(count), angle_min, increment, 0.12, 3.5, beams=10)
    assert "\n" not in str(error.value)


def test_ranges_must_be_flat():
    with pytest.raises(ValueError, match="laserscan.ranges"):
        laserscan_to_ranges(np.ones((2, 180)), 0.0, GAZEBO_STEP, 0.12, 3.5)
