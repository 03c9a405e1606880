"""A ROS 2 ``sensor_msgs/LaserScan`` mapped onto the beams a policy was trained on.

The trained beams are Gazebo's LDS-01 rays, ``i * 6.28 / 359`` rad counter-clockwise from the heading
(:func:`tb3nav.envs.simulator.beam_angles`), 10 or 360 of them. Real lidars differ:

- the TurtleBot3's own LDS-01 driver (``hls_lfcd_lds_driver``) publishes angle_min 0, an increment of 2π/360 (not
  6.28/359), range 0.12-3.5 m and 360 ranges;
- other lidars publish −π..π, clockwise scans (a negative increment), or fewer or more samples.

Each trained beam takes the reading whose angle is nearest to it on the circle. Readings follow REP 117
(https://www.ros.org/reps/rep-0117.html): ``+inf`` is no return, ``-inf`` an object closer than the sensor can
measure, NaN an invalid reading; the LDS-01 driver writes 0 where it got no distance. The simulator reports a ray
that met nothing as ``range_max`` (the study replaced Gazebo's inf by 3.5), so no return, and every reading the
message itself calls invalid (NaN, 0, outside its ``[range_min, range_max]``), becomes our ``range_max``; ``-inf``
becomes our ``range_min``; a valid reading is clipped to our sensor's range, as the env clips its scans.

Example::

    >>> import math
    >>> scan = [1.0] * 360
    >>> ranges = laserscan_to_ranges(scan, 0.0, 2 * math.pi / 360, 0.12, 3.5, beams=10)
    >>> ranges.shape
    (10,)
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import numpy as np

from tb3nav.envs.simulator import beam_angles
from tb3nav.envs.stages import robot_facts

__all__ = ["laserscan_to_ranges", "scan_indices"]


@lru_cache(maxsize=16)
def scan_indices(angle_min: float, angle_increment: float, count: int, beams: int = 10,
                 beam_layout: str = "uniform") -> np.ndarray:
    """``[beams]`` indices into a scan of ``count`` readings at ``angle_min + i * angle_increment``: for each trained
    beam, the reading nearest to it on the circle. Raises ``ValueError`` for an empty scan, a zero or non-finite
    increment, or a beam with no reading within one increment (a scan that does not cover it)."""
    if int(count) != count or count < 1:
        raise ValueError(f"laserscan.ranges: the scan holds no readings (count {count!r})")
    if not (math.isfinite(angle_increment) and angle_increment != 0.0 and math.isfinite(angle_min)):
        raise ValueError(f"laserscan.angle_increment: must be finite and non-zero with a finite angle_min, got "
                         f"angle_increment={angle_increment!r}, angle_min={angle_min!r}")
    targets = beam_angles(beams, beam_layout)[0].numpy()
    readings = angle_min + np.arange(count, dtype=np.float64) * angle_increment
    gap = np.abs(np.remainder(readings[None, :] - targets[:, None] + math.pi, 2 * math.pi) - math.pi)
    indices = gap.argmin(1)
    nearest = gap[np.arange(beams), indices]
    uncovered = nearest > abs(angle_increment)
    if uncovered.any():
        angle = float(targets[uncovered.argmax()])
        raise ValueError(f"laserscan: no reading within one increment ({abs(angle_increment):.4g} rad) of the trained "
                         f"beam at {angle:.4f} rad; the scan (angle_min {angle_min:.4f}, {count} readings) must cover "
                         f"all {beams} beams")
    indices.setflags(write=False)  # cached: shared by every call with this layout
    return indices


def laserscan_to_ranges(ranges: Sequence[float] | np.ndarray, angle_min: float, angle_increment: float,
                        range_min: float, range_max: float, beams: int = 10,
                        beam_layout: str = "uniform") -> np.ndarray:
    """The ``[beams]`` float32 ranges in metres, at the trained beam angles, from a LaserScan's fields (see the
    module docstring for the conventions). ``beams`` and ``beam_layout`` are the trained env's ``env.beams`` and
    ``env.beam_layout`` (the export manifest records both)."""
    readings = np.asarray(ranges, dtype=np.float64)
    if readings.ndim != 1:
        raise ValueError(f"laserscan.ranges: expected a flat sequence of readings, got shape {readings.shape}")
    picked = readings[scan_indices(float(angle_min), float(angle_increment), readings.size, beams, beam_layout)]
    facts = robot_facts()
    valid = np.isfinite(picked) & (picked >= range_min) & (picked <= range_max) & (picked > 0)
    out = np.where(valid, picked, facts.lidar_range_max)
    out = np.where(picked == -np.inf, facts.lidar_range_min, out)
    return np.clip(out, facts.lidar_range_min, facts.lidar_range_max).astype(np.float32)
