"""The PyBullet backend of the navigation env: N TurtleBot3 Burgers in N copies of a stage, one ``DIRECT`` world.

Built for speed along the lines measured on this project's 2-core machines (shared/notes/performance.md):

- **One static triangle mesh per copy** holds the walls and static obstacles (round obstacles as 64-gon prisms).
  A ray against a mesh costs 0.7–1.1 µs, against a ``GEOM_CYLINDER`` about 5.3 µs, and Bullet's ray-triangle test
  is exact (no collision margin), so a mesh world reads within 0.12 mm of the true geometry.
- Stage 6's 13 free-standing walls are separate dynamic bodies (1 kg, inertia from the stage data), restored to their
  initial pose whenever :meth:`set_poses` touches their copy.
- **LIDAR** through ``rayTestBatch`` in calls of at most 16,383 rays (16,384 silently returns nothing), split by
  whole robots, with C-contiguous float64 arrays. By default (``ray_api="auto"``) each batch goes to Bullet as the
  very command ``rayTestBatch`` sends, through Bullet's C API, and the hit fractions are read as one array
  (:mod:`tb3nav.envs.bullet_capi`): ``rayTestBatch`` itself builds ten Python objects per ray, serially, which was
  about half of every ray's cost here; the results are bit-identical. With ``ray_api="python"`` (or where the C API is
  not reachable) ``rayTestBatch`` is called, ``gc`` disabled around it and ``np.fromiter`` reading the fractions. In
  ``dynamic`` mode the physics sub-steps go through the C API too (the same command as ``stepSimulation``, without the
  GIL: :mod:`tb3nav.envs.threaded_sim` runs several worlds side by side). Robots are in a collision group the rays do
  not test: a ray starts 0.12 m out, beyond the robot's own shape (at most 0.110 m from the LIDAR axis), and each
  copy holds one robot, so the rays could never hit one anyway; the filter only spares the narrow phase.
- ``kinematic`` motion integrates :func:`~tb3nav.envs.simulator.unicycle_step` exactly and does **not** move robot
  bodies every step (it does not even load them until :meth:`in_contact` is first called): :meth:`clearance` is
  analytic (below), and :meth:`in_contact` first rules out every robot whose LIDAR axis is farther from all obstacles
  than the robot's planar footprint radius (0.110 m); only the remaining ones get their body teleported and a
  PyBullet closest-points query (contact = distance <= 1 mm). Exact, and free in open space. Nothing is stepped, so
  stage 6's free walls stay put (the robot cannot push them in this mode).
- ``dynamic`` motion drives the URDF's wheel velocity motors (``v, ω`` → wheel speeds through the wheel radius and
  separation) and steps the physics ``round(duration / physics_dt)`` times per control period (0.15 s = 9 sub-steps
  at 1/60 s, which tracked the ideal unicycle as well as 1/240 s), with 10 solver iterations. Once up to speed a
  period covers v·0.15 within ~3 %; from rest the first period covers about 70 % of it (the motors need ~0.2 s
  with 10 iterations; 50 iterations give ~88 % at twice the physics cost). Wheels grip with μ = 1, the caster is
  frictionless, the free walls slide with μ = 0.3 so the 1 kg robot can push them.
- Static bodies are in collision groups that never pair with each other (a mesh/floor pair every sub-step made the
  physics 4x slower), and the floor is one ``GEOM_PLANE`` outside the rays' mask.

:meth:`clearance` is computed in closed form in the stage frame from the stage's exact geometry (box edges, true
circles; stage 6's free walls at their current PyBullet poses in ``dynamic`` mode). A PyBullet closest-point query per
robot with a thin vertical probe gives the same distance within Bullet's tolerances but costs a Python call per robot;
the closed form costs one numpy expression for all N robots. It agrees with the mesh the rays see to within the
64-gon's ±0.09 mm (stage 2's 0.15 m cylinders).

Example:
    >>> import torch
    >>> from tb3nav.envs.stages import load_stage
    >>> from tb3nav.envs.simulator import beam_angles
    >>> sim = PyBulletSimulator(load_stage("4"), 8, beam_angles(360)[0])
    >>> sim.set_poses(torch.arange(8), torch.zeros(8, 3, dtype=torch.float64))
    >>> sim.advance(torch.full((8,), 0.2), torch.zeros(8), 0.15)
    >>> sim.scan().shape
    torch.Size([8, 360])
    >>> sim.close()
"""

from __future__ import annotations

import functools
import gc
import json
import math
import numbers
import operator
import warnings
from importlib import resources

import numpy as np
import pybullet as p
import torch

from tb3nav.envs.bullet_capi import bullet_c_client
from tb3nav.envs.simulator import NavSimulator, unicycle_step
from tb3nav.envs.stages import Box, Stage

__all__ = ["PyBulletSimulator", "MAX_RAYS_PER_CALL", "CYLINDER_SIDES", "RAY_APIS"]

#: How the LIDAR's ray batches reach Bullet: ``c`` sends rayTestBatch's command through Bullet's C API and reads the
#: fractions as an array (:mod:`tb3nav.envs.bullet_capi`: identical results, 1.5-2x faster rays measured at N = 32,
#: 360 beams); ``python`` calls ``p.rayTestBatch``; ``auto`` takes ``c`` where it is reachable.
RAY_APIS = ("auto", "c", "python")

#: ``p.MAX_RAY_INTERSECTION_BATCH_SIZE`` says 16,384, but a batch of exactly 16,384 rays returns an empty tuple
#: without an error (measured, performance.md): stay one below.
MAX_RAYS_PER_CALL = 16_383
#: Round obstacles become prisms of this many sides. With the vertices pushed out so the polygon straddles the circle
#: (see :func:`_polygon_radius`), the largest radial error is r (1 - cos(π/n)) / (1 + cos(π/n)) ≈ 0.09 mm for the
#: 0.15 m cylinders of stage 2, far inside the 1 mm asked of a head-on ray.
CYLINDER_SIDES = 64
#: ``rayTestBatch`` wakes a worker thread per call (60–80 µs on 2 cores, performance.md): below this many rays in a
#: call, ``ray_threads=0`` casts serially because the worker costs more than it saves. Measured on stage 4's world of
#: 32 arena meshes (C API, 2 cores, serial vs ``numThreads=0``): 40 rays 82 vs 85-118 µs, 80 rays a wash (89-127 vs
#: 106-127 µs), 160 rays 287 vs 219-233 µs, 320 rays 431-557 vs 278-390 µs, 640 rays 1,133-1,162 vs 554-627 µs.
SERIAL_RAY_BATCH = 128
#: Solver iterations of the dynamic mode, as in the wheel-motor design measured in performance.md. Once up to speed a
#: period tracks v·0.15 within ~3 %; the from-rest lag (first period ~70 % of v·0.15) shrinks to ~88 % with 50
#: iterations at about twice the physics cost (measured here, N=32).
SOLVER_ITERATIONS = 10
#: A closest-point distance at or below this counts as touching (Bullet's contact distances carry ~1e-4 m of
#: numerical slack; its default collision margin is about 1 mm).
CONTACT_TOLERANCE = 1e-3

_MOTIONS = ("kinematic", "dynamic")
_HIT_FRACTION = operator.itemgetter(2)  # (objectUniqueId, linkIndex, hitFraction, hitPosition, hitNormal)
# Collision groups. Two bodies pair iff (group_a & mask_b) and (group_b & mask_a). Static bodies must not pair with
# each other: with all-ones masks Bullet's broad phase paired the wall meshes with the floor and ran the mesh-vs-box
# narrow phase every sub-step (measured: 4x slower physics). A ray is tested like a body of group 1 with the mask
# given to rayTestBatch, so whatever the LIDAR sees keeps bit 1 in its mask; the meshes are group 1 themselves, which
# would pair mesh with mesh, but the copies never overlap.
_STATIC_GROUP = 1  # wall/obstacle meshes
_ROBOT_GROUP = 2
_FREE_WALL_GROUP = 4  # stage 6's movable walls
_GROUND_GROUP = 8
_RAY_GROUP = 1  # Bullet's default filter group of a ray query
_MASKS = {
    _STATIC_GROUP: _RAY_GROUP | _ROBOT_GROUP | _FREE_WALL_GROUP,
    _GROUND_GROUP: _ROBOT_GROUP | _FREE_WALL_GROUP,
    _FREE_WALL_GROUP: _RAY_GROUP | _STATIC_GROUP | _GROUND_GROUP | _ROBOT_GROUP | _FREE_WALL_GROUP,
    _ROBOT_GROUP: _STATIC_GROUP | _GROUND_GROUP | _FREE_WALL_GROUP,
}
_RAY_MASK = _STATIC_GROUP | _FREE_WALL_GROUP  # what the LIDAR sees
# Friction of the dynamic mode: rubber wheels on the floor grip (Bullet multiplies the two bodies' coefficients);
# the caster is a free-rolling ball, modelled frictionless so it does not brake turns.
_WHEEL_FRICTION = 1.0
_GROUND_FRICTION = 1.0
_CASTER_FRICTION = 0.0
# Stage 6's free walls slide on the floor (painted wood on a smooth floor, μ ≈ 0.3): the 1 kg Burger, about 60 % of
# whose weight rests on the wheels, can push them (stages.json gives no friction for them).
_FREE_WALL_FRICTION = 0.3
# Wheel motors: the Burger's Gazebo diff-drive plugin allows 20 N m (stages.json robot.drive.max_wheel_torque), far
# more than the 1 kg robot needs; what limits its acceleration here is the solver's iteration count (above).
_WHEEL_TORQUE = 20.0


@functools.lru_cache(maxsize=1)
def _stage_json() -> dict:
    # The same package data tb3nav.envs.stages reads; needed here for the free walls' inertia, which Box omits.
    return json.loads(resources.files("tb3nav.envs").joinpath("assets", "stages.json").read_text())


def _inertia_diag(stage_key: str, box: Box) -> tuple[float, float, float]:
    """The free wall's inertia diagonal from the stage data (stages.json ``inertia_diag``), else a solid box's."""
    for o in _stage_json()["stages"][stage_key]["obstacles"]:
        if o.get("name") == box.name and "inertia_diag" in o:
            return tuple(float(v) for v in o["inertia_diag"])
    lx, ly, h = box.size
    m = box.mass
    return (m / 12 * (ly**2 + h**2), m / 12 * (lx**2 + h**2), m / 12 * (lx**2 + ly**2))


def _polygon_radius(radius: float, sides: int) -> float:
    """Vertex radius of a regular polygon whose vertices lie as far outside the circle as its edge midpoints lie
    inside it, halving the worst radial error of an inscribed polygon."""
    return radius * 2.0 / (1.0 + math.cos(math.pi / sides))


def _yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def _rest_z_center(box: Box) -> float:
    """A free wall's height at rest. Stage 6's ``inner_wall_big2`` is listed floating (z 0.35–0.65 m, non-static,
    1 kg): Gazebo drops it under gravity in the first ~0.25 s after every reset, so its rest pose is on the floor;
    placing it there keeps the kinematic and dynamic modes (and the scan plane) in agreement."""
    lo = box.z_center - box.size[2] / 2
    return box.size[2] / 2 if lo > 0 else box.z_center


def _prism_triangles(outline: list[tuple[float, float]], z0: float, z1: float, first: int):
    """Vertices and triangle indices of a vertical prism over a convex counter-clockwise ``outline``: the side faces
    (which the rays and contacts meet) and the top cap (so nothing can be dropped into an obstacle)."""
    k = len(outline)
    verts = [(x, y, z0) for x, y in outline] + [(x, y, z1) for x, y in outline]
    tris = []
    for i in range(k):
        j = (i + 1) % k
        a, b, c, d = first + i, first + j, first + k + j, first + k + i
        tris += [a, b, c, a, c, d]
    for i in range(1, k - 1):  # top cap as a fan
        tris += [first + k, first + k + i, first + k + i + 1]
    return verts, tris


def _segments_of(boxes: np.ndarray) -> np.ndarray:
    """Edges (x0, y0, x1, y1) of planar boxes ``[..., K, 5]`` given as (cx, cy, hx, hy, yaw): ``[..., 4 K, 4]``."""
    boxes = np.asarray(boxes, dtype=np.float64)
    cx, cy, hx, hy, yaw = (boxes[..., i, None] for i in range(5))
    c, s = np.cos(yaw), np.sin(yaw)
    lx = hx * np.array([1.0, -1.0, -1.0, 1.0])  # corners counter-clockwise, as Box.corners()
    ly = hy * np.array([1.0, 1.0, -1.0, -1.0])
    x, y = cx + c * lx - s * ly, cy + s * lx + c * ly  # [..., K, 4]
    seg = np.stack([x, y, np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)], axis=-1)  # [..., K, 4, 4]
    return seg.reshape(*boxes.shape[:-2], -1, 4)


def _segment_terms(seg: np.ndarray) -> tuple[np.ndarray, ...]:
    """What :func:`_distance_to_segments` needs of segments ``[..., S, 4]`` (x0, y0, x1, y1): start, edge vector and
    inverse squared length. The static walls' terms are computed once per world, not once per step."""
    x0, y0 = seg[..., 0], seg[..., 1]
    ex, ey = seg[..., 2] - x0, seg[..., 3] - y0
    return x0, y0, ex, ey, 1.0 / (ex * ex + ey * ey)


def _distance_to_segments(px: np.ndarray, py: np.ndarray, terms: tuple[np.ndarray, ...]) -> np.ndarray:
    """Smallest planar distance from each point ``[N]`` to segments given by :func:`_segment_terms` of ``[S, 4]``
    (shared) or ``[N, S, 4]`` (per point), as ``[N]``."""
    x0, y0, ex, ey, inv_len2 = terms
    dx, dy = px[:, None] - x0, py[:, None] - y0
    t = (dx * ex + dy * ey) * inv_len2
    # np.maximum/np.minimum in place: np.clip's Python wrapper costs ~5 µs a call on these small arrays (measured)
    np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)
    dx -= t * ex
    dy -= t * ey
    return np.sqrt((dx * dx + dy * dy).min(axis=1))


def _inside_boxes(px: np.ndarray, py: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether each point ``[N]`` lies inside any planar box ``[K, 5]`` or ``[N, K, 5]`` (cx, cy, hx, hy, yaw)."""
    cx, cy, hx, hy, yaw = (boxes[..., i] for i in range(5))
    dx, dy = px[:, None] - cx, py[:, None] - cy
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return ((np.abs(lx) < hx) & (np.abs(ly) < hy)).any(axis=1)


class PyBulletSimulator(NavSimulator):
    """N TurtleBot3 Burgers, each in its own copy of ``stage``, in one PyBullet ``DIRECT`` world.

    Args:
        stage: the stage every copy holds (:func:`tb3nav.envs.stages.load_stage`).
        num_robots: N.
        beam_angles: ``[B]`` angles (rad, relative to the heading, counter-clockwise) of the rays :meth:`scan` casts.
        motion: ``"kinematic"`` (exact unicycle integration; PyBullet for rays and contacts) or ``"dynamic"``
            (wheel velocity motors on the URDF, physics sub-steps of ``physics_dt``).
        physics_dt: sub-step of the dynamic mode in seconds, in (0, 0.05]. Each :meth:`advance` runs
            ``round(duration / physics_dt)`` sub-steps of exactly ``duration / count`` so simulated time per control
            period is fixed. 1/60 s tracked the unicycle as well as 1/240 s; 1/30 s drifted in yaw (performance.md).
        ray_threads: ``numThreads`` of ``rayTestBatch``: 0 lets Bullet use all cores (calls under
            :data:`SERIAL_RAY_BATCH` = 128 rays are cast serially, as the worker's wake-up costs more than it saves
            there), 1 serial, k > 1 that many.
        ray_api: ``"auto"`` (default), ``"c"`` or ``"python"``: how the ray batches reach Bullet (:data:`RAY_APIS`);
            ``"c"`` raises where Bullet's C API cannot be reached, ``"auto"`` then warns and uses ``rayTestBatch``.
            :attr:`ray_api` tells which one is in use.
        device: must be cpu (PyBullet's tensors live there).

    Poses are float64 ``[N, 3]`` (x, y, yaw) in the stage frame; scans float32 ``[N, B]``; both on cpu.

    Example:
        >>> sim = PyBulletSimulator(load_stage("2"), 4, beam_angles(10)[0], motion="dynamic")
        >>> sim.set_poses(torch.arange(4), torch.zeros(4, 3, dtype=torch.float64))
        >>> sim.advance(torch.full((4,), 0.22), torch.zeros(4), 0.15)
        >>> sim.poses()[:, 0]  # about 0.023 m each: 70 % of v * 0.15, the motors start from rest
    """

    def __init__(
        self,
        stage: Stage,
        num_robots: int,
        beam_angles: torch.Tensor,
        *,
        motion: str = "kinematic",
        physics_dt: float = 1.0 / 60.0,
        ray_threads: int = 0,
        ray_api: str = "auto",
        device: str | torch.device = "cpu",
    ):
        self._client = None  # set first: close() (from __del__) must work even if validation fails below
        if motion not in _MOTIONS:
            raise ValueError(f"env.motion: {motion!r} is not one of {', '.join(map(repr, _MOTIONS))}")
        if not (isinstance(physics_dt, (int, float)) and math.isfinite(physics_dt) and 0.0 < physics_dt <= 0.05):
            raise ValueError(f"env.physics_dt: must be a number in (0, 0.05] seconds, got {physics_dt!r}")
        if isinstance(ray_threads, bool) or not isinstance(ray_threads, int) or ray_threads < 0:
            raise ValueError(f"env.ray_threads: must be an int >= 0 (0: all cores), got {ray_threads!r}")
        if ray_api not in RAY_APIS:
            raise ValueError(f"env.ray_api: {ray_api!r} is not one of {', '.join(map(repr, RAY_APIS))}")
        if torch.device(device).type != "cpu":
            raise ValueError(f"env.device: the pybullet backend runs on 'cpu' only, got {device!r}")
        if not isinstance(num_robots, numbers.Integral) or isinstance(num_robots, bool) or num_robots < 1:
            raise ValueError(f"env.num_robots: must be an int >= 1, got {num_robots!r}")
        beam_angles = torch.as_tensor(beam_angles)
        if beam_angles.ndim != 1 or beam_angles.numel() == 0 or beam_angles.numel() > MAX_RAYS_PER_CALL:
            raise ValueError(
                f"env.beams: beam_angles must be a 1-D tensor of 1..{MAX_RAYS_PER_CALL} angles, got shape "
                f"{tuple(beam_angles.shape)}"
            )
        super().__init__(stage, int(num_robots), beam_angles, device="cpu")
        self.motion = motion
        self.physics_dt = float(physics_dt)
        self.ray_threads = ray_threads
        f = self.facts
        self._range_min = float(f.lidar_range_min)
        self._range_max = float(f.lidar_range_max)
        self._mount_x, self._mount_y, self._scan_z = (float(v) for v in f.lidar_mount)
        # The closed form is exact at every distance; report up to the LIDAR's range.
        self.clearance_cap = self._range_max
        self._footprint_radius = self._planar_footprint_radius()
        self._beams = self.beam_angles.numpy().astype(np.float64)
        self._robots_per_call = MAX_RAYS_PER_CALL // len(self._beams)

        self._client = p.connect(p.DIRECT)
        cid = self._client
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        # deterministicOverlappingPairs: Bullet otherwise orders contact pairs as its broad phase happens to hold them,
        # which depends on every body in the world, and the solver's result depends on that order: a robot's dynamic
        # trajectory then changed with N and with its copy's place (8 cm apart after 5 steps between a world of 4
        # robots and one of 2, measured). Sorted pairs make each copy evolve alone (2e-11 m), at no measured cost.
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt, numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        self._build_world()
        self._capi, self.ray_api = None, "python"
        if ray_api != "python":
            self._capi, reason = bullet_c_client(cid, _RAY_MASK)
            if self._capi is None and ray_api == "c":
                raise ValueError(f"env.ray_api: 'c' cannot reach Bullet's C API here ({reason}); use 'auto' or 'python'")
            if self._capi is None:
                warnings.warn(f"env.ray_api='auto': casting through rayTestBatch, Bullet's C API is not reachable "
                              f"({reason}); the LIDAR is slower but identical", RuntimeWarning, stacklevel=2)
            else:
                self.ray_api = "c"
        # numpy storage (unicycle_step and the scan run on numpy here), ``_poses`` a torch view of the same memory
        self._poses_np = np.zeros((self.num_robots, 3), dtype=np.float64)
        self._poses = torch.from_numpy(self._poses_np)
        self._poses[:] = torch.tensor(stage.start_pose, dtype=torch.float64)
        self._poses[:, 2] = torch.atan2(torch.sin(self._poses[:, 2]), torch.cos(self._poses[:, 2]))
        self._body_synced = np.zeros(self.num_robots, dtype=bool)  # kinematic: robot body at the stored pose?
        self._clearance_cache: torch.Tensor | None = None
        self._origins: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # the LIDAR's ray endpoints, [N, B, 3], refilled by every scan; z is the scan plane's, written once
        self._ray_from = np.full((self.num_robots, len(self._beams), 3), self._scan_z, dtype=np.float64)
        self._ray_to = self._ray_from.copy()
        self._fractions = np.empty(self.num_robots * len(self._beams), dtype=np.float64)
        self.set_poses(torch.arange(self.num_robots), self._poses.clone())

    # ------------------------------------------------------------------ world
    def _planar_footprint_radius(self) -> float:
        """Farthest point of the robot's collision shapes from the LIDAR axis in the plane (URDF geometry): the wheels'
        outer corners at hypot(0.065, 0.089) = 0.110 m. Farther from every obstacle than this, no contact is
        possible (every obstacle is a vertical prism spanning the robot's height)."""
        f = self.facts
        mx, my = self._mount_x, self._mount_y
        pts = []
        bx, by = f.base_box_center[0], f.base_box_center[1]
        hx, hy = f.base_box_size[0] / 2, f.base_box_size[1] / 2
        pts += [(bx + sx * hx, by + sy * hy) for sx in (-1, 1) for sy in (-1, 1)]
        half_sep, r, w = f.wheel_separation / 2, f.wheel_radius, f.wheel_width / 2
        pts += [(sx * r, sy * (half_sep + w)) for sx in (-1, 1) for sy in (-1, 1)]
        radius = max(math.hypot(x - mx, y - my) for x, y in pts)
        # LIDAR housing r 0.0508 centred 0.012 m ahead of the scan origin; rear caster r 0.005 at x -0.081.
        return max(radius, 0.0508 + 0.012, math.hypot(-0.081 - mx, 0.0) + 0.005)

    def _build_world(self) -> None:
        cid, stage = self._client, self.stage
        extent = stage.extent
        width, height = extent[1] - extent[0], extent[3] - extent[2]
        # Copies on a square grid, the gap between neighbouring arenas longer than a whole ray, so no ray (at most
        # range_max from a LIDAR inside its arena) and no contact can reach another copy.
        spacing = max(width, height) + self._range_max + 1.0
        cols = math.ceil(math.sqrt(self.num_robots))
        self._offsets = np.array(
            [((i % cols) * spacing, (i // cols) * spacing) for i in range(self.num_robots)], dtype=np.float64
        )

        # --- static geometry: one triangle mesh shared by all copies (placed at each copy's offset)
        verts, tris = [], []
        planar_boxes, circles = [], []
        # Nothing is ever stepped in kinematic mode, so stage 6's free walls stay at rest there and join the static
        # mesh (exact faces, no Bullet box margin: ~1.7 mm head-on and ~3 cm grazing error on box primitives).
        free_walls_movable = self.motion == "dynamic"
        for b in stage.boxes:
            if not b.static and free_walls_movable:
                continue
            z_range = b.z_range if b.static else (_rest_z_center(b) - b.size[2] / 2, _rest_z_center(b) + b.size[2] / 2)
            v, t = _prism_triangles(b.corners(), *z_range, first=len(verts))
            verts += v
            tris += t
            if z_range[0] <= self._scan_z <= z_range[1]:
                planar_boxes.append((b.center[0], b.center[1], b.size[0] / 2, b.size[1] / 2, b.yaw))
        for c in stage.cylinders:
            rv = _polygon_radius(c.radius, CYLINDER_SIDES)
            outline = [
                (c.center[0] + rv * math.cos(2 * math.pi * k / CYLINDER_SIDES),
                 c.center[1] + rv * math.sin(2 * math.pi * k / CYLINDER_SIDES))
                for k in range(CYLINDER_SIDES)
            ]
            v, t = _prism_triangles(outline, *c.z_range, first=len(verts))
            verts += v
            tris += t
            if c.z_range[0] <= self._scan_z <= c.z_range[1]:
                circles.append((c.center[0], c.center[1], c.radius))
        self._static_boxes = np.asarray(planar_boxes, dtype=np.float64).reshape(-1, 5)
        self._static_segments = _segments_of(self._static_boxes)
        self._static_segment_terms = _segment_terms(self._static_segments)
        # clearance() tests insideness only nearer than this (a point inside a box is within min(hx, hy) of its edges)
        half_sizes = self._static_boxes[:, 2:4]
        self._inside_test_below = float(half_sizes.min(axis=1).max()) if len(half_sizes) else 0.0
        self._circles = np.asarray(circles, dtype=np.float64).reshape(-1, 3)

        mesh_shape = p.createCollisionShape(
            p.GEOM_MESH, vertices=verts, indices=tris, flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid
        )
        self._meshes = []
        for ox, oy in self._offsets:
            body = p.createMultiBody(0.0, mesh_shape, basePosition=(ox, oy, 0.0), physicsClientId=cid)
            p.setCollisionFilterGroupMask(body, -1, _STATIC_GROUP, _MASKS[_STATIC_GROUP], physicsClientId=cid)
            self._meshes.append(body)

        # --- ground: only the dynamic mode needs a floor. One GEOM_PLANE for the whole world: plane-vs-convex
        # contacts cost ~20 % less physics time than a box floor per copy (measured, N=32). Its unbounded box enters
        # every ray's broad phase, but the ground's collision group is outside the rays' mask, so it is skipped there.
        self._grounds = []
        if self.motion == "dynamic":
            plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
            body = p.createMultiBody(0.0, plane, physicsClientId=cid)
            p.changeDynamics(body, -1, lateralFriction=_GROUND_FRICTION, physicsClientId=cid)
            p.setCollisionFilterGroupMask(body, -1, _GROUND_GROUP, _MASKS[_GROUND_GROUP], physicsClientId=cid)
            self._grounds.append(body)

        # --- stage 6's free walls: one body each per copy
        self._free_walls = list(stage.dynamic_boxes) if free_walls_movable else []
        self._free_rest = [
            (b.center[0], b.center[1], _rest_z_center(b), _yaw_quaternion(b.yaw)) for b in self._free_walls
        ]
        self._free_planar = np.asarray(
            [(b.center[0], b.center[1], b.size[0] / 2, b.size[1] / 2, b.yaw) for b in self._free_walls],
            dtype=np.float64,
        ).reshape(-1, 5)
        self._free_bodies = np.zeros((self.num_robots, len(self._free_walls)), dtype=np.int64)
        shapes = [
            p.createCollisionShape(p.GEOM_BOX, halfExtents=[s / 2 for s in b.size], physicsClientId=cid)
            for b in self._free_walls
        ]
        for i, (ox, oy) in enumerate(self._offsets):
            for k, (b, shape) in enumerate(zip(self._free_walls, shapes)):
                x, y, z, q = self._free_rest[k]
                body = p.createMultiBody(b.mass, shape, basePosition=(ox + x, oy + y, z), baseOrientation=q,
                                         physicsClientId=cid)
                p.changeDynamics(body, -1, localInertiaDiagonal=_inertia_diag(stage.key, b),
                                 lateralFriction=_FREE_WALL_FRICTION, physicsClientId=cid)
                p.setCollisionFilterGroupMask(body, -1, _FREE_WALL_GROUP, _MASKS[_FREE_WALL_GROUP],
                                              physicsClientId=cid)
                self._free_bodies[i, k] = body

        # --- robots: the dynamic mode needs their bodies from the start; the kinematic one only for in_contact(), so
        # they are loaded on its first call (an env checking collisions by clearance never pays for them: 160
        # multibody links in the broad phase cost ~15 % of a 10-beam scan at N=32, measured).
        self._robots: list[int] = []
        if self.motion == "dynamic":
            self._load_robots()

    def _load_robots(self) -> None:
        cid = self._client
        with resources.as_file(resources.files("tb3nav.envs").joinpath("assets", "turtlebot3_burger.urdf")) as urdf:
            for ox, oy in self._offsets:
                body = p.loadURDF(str(urdf), basePosition=(ox, oy, 0.0), flags=p.URDF_USE_INERTIA_FROM_FILE,
                                  physicsClientId=cid)
                self._robots.append(body)
        joint_names = {
            p.getJointInfo(self._robots[0], j, physicsClientId=cid)[1].decode(): j
            for j in range(p.getNumJoints(self._robots[0], physicsClientId=cid))
        }
        self._wheel_joints = [joint_names["wheel_left_joint"], joint_names["wheel_right_joint"]]
        caster = joint_names["caster_back_joint"]
        for body in self._robots:
            for link in range(-1, p.getNumJoints(body, physicsClientId=cid)):
                p.setCollisionFilterGroupMask(body, link, _ROBOT_GROUP, _MASKS[_ROBOT_GROUP], physicsClientId=cid)
            # No air drag on the robot (Bullet's default damping of 0.04 would slow it against the unicycle).
            p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
            for j in self._wheel_joints:
                p.changeDynamics(body, j, lateralFriction=_WHEEL_FRICTION, rollingFriction=0.0,
                                 spinningFriction=0.0, physicsClientId=cid)
            p.changeDynamics(body, caster, lateralFriction=_CASTER_FRICTION, physicsClientId=cid)

    # ------------------------------------------------------------------ NavSimulator
    def set_poses(self, ids: torch.Tensor, poses: torch.Tensor) -> None:
        ids, poses = self._checked_poses(ids, poses)
        # numpy on the [k] rows: a partial reset runs on many steps, and each torch call costs several µs here
        ids_np, poses_np = ids.numpy(), poses.numpy()
        yaw = np.arctan2(np.sin(poses_np[:, 2]), np.cos(poses_np[:, 2]))
        self._poses_np[ids_np, :2] = poses_np[:, :2]
        self._poses_np[ids_np, 2] = yaw
        self._poses_changed()
        if self.motion == "kinematic":  # nothing is ever stepped in kinematic mode, so the free walls cannot have moved
            self._body_synced[ids_np] = False
            return
        cid = self._client
        for i, (x, y, th) in zip(ids_np.tolist(), self._poses_np[ids_np].tolist()):
            body = self._robots[i]
            ox, oy = self._offsets[i]
            p.resetBasePositionAndOrientation(body, (ox + x, oy + y, 0.0), _yaw_quaternion(th),
                                              physicsClientId=cid)
            p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=cid)
            for j in self._wheel_joints:
                p.resetJointState(body, j, 0.0, 0.0, physicsClientId=cid)
            self._restore_free_walls(i)

    def _restore_free_walls(self, copy: int) -> None:
        cid = self._client
        ox, oy = self._offsets[copy]
        for k, (x, y, z, q) in enumerate(self._free_rest):
            body = int(self._free_bodies[copy, k])
            p.resetBasePositionAndOrientation(body, (ox + x, oy + y, z), q, physicsClientId=cid)
            p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=cid)

    def advance(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
        linear, angular = self._checked_velocities(linear, angular, duration)
        if self.motion == "kinematic":
            self._poses_np[:] = unicycle_step(self._poses_np, linear.numpy(), angular.numpy(), float(duration))
            self._body_synced[:] = False
        else:
            self._advance_dynamic(linear.numpy(), angular.numpy(), float(duration))
        self._poses_changed()

    def _advance_dynamic(self, linear: np.ndarray, angular: np.ndarray, duration: float) -> None:
        cid, f = self._client, self.facts
        # Differential drive: the left wheel (at +y) runs at v - ω s/2, the right at v + ω s/2 (s = separation).
        half_sep, radius = f.wheel_separation / 2, f.wheel_radius
        left = (linear - angular * half_sep) / radius
        right = (linear + angular * half_sep) / radius
        forces = [_WHEEL_TORQUE, _WHEEL_TORQUE]
        for body, wl, wr in zip(self._robots, left.tolist(), right.tolist()):
            p.setJointMotorControlArray(body, self._wheel_joints, p.VELOCITY_CONTROL, targetVelocities=[wl, wr],
                                        forces=forces, physicsClientId=cid)
        substeps = max(1, round(duration / self.physics_dt))
        p.setPhysicsEngineParameter(fixedTimeStep=duration / substeps, physicsClientId=cid)
        if self._capi is not None:  # the same command; without the GIL, so another world's thread can run
            self._capi.step_simulation(substeps)
        else:
            for _ in range(substeps):
                p.stepSimulation(physicsClientId=cid)
        out = np.empty((self.num_robots, 3), dtype=np.float64)
        for i, body in enumerate(self._robots):
            (x, y, _), (qx, qy, qz, qw) = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            out[i] = (x, y, math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))
        out[:, :2] -= self._offsets
        self._poses_np[:] = out

    def poses(self) -> torch.Tensor:
        return self._poses.clone()

    def _poses_changed(self) -> None:
        """Forget what was computed from the robots' poses (and, in dynamic mode, the free walls'): call after every
        write to ``_poses_np`` and every physics step."""
        self._clearance_cache = None
        self._origins = None

    def _lidar_origins(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LIDAR axis (x, y) in the stage frame and the headings, as numpy ``[N]`` arrays; computed once per pose
        state (:meth:`scan` and :meth:`clearance` both need them on every step)."""
        if self._origins is None:
            x, y, th = self._poses_np.T
            c, s = np.cos(th), np.sin(th)
            self._origins = (x + c * self._mount_x - s * self._mount_y, y + s * self._mount_x + c * self._mount_y,
                             th.copy())
        return self._origins

    def scan(self) -> torch.Tensor:
        lx, ly, th = self._lidar_origins()
        n, b = self.num_robots, len(self._beams)
        ang = th[:, None] + self._beams[None, :]
        c, s = np.cos(ang), np.sin(ang)
        wx = (lx + self._offsets[:, 0])[:, None]
        wy = (ly + self._offsets[:, 1])[:, None]
        ray_from, ray_to, fractions = self._ray_from, self._ray_to, self._fractions
        ray_from[..., 0] = wx + self._range_min * c
        ray_from[..., 1] = wy + self._range_min * s
        ray_to[..., 0] = wx + self._range_max * c
        ray_to[..., 1] = wy + self._range_max * s
        ray_from = ray_from.reshape(n * b, 3)
        ray_to = ray_to.reshape(n * b, 3)
        step = self._robots_per_call * b
        gc_was_enabled = gc.isenabled()
        gc.disable()  # the result is n*b small tuples: a gc pass in the middle of building them costs ~0.1 µs/ray
        try:
            for start in range(0, n * b, step):
                stop = min(start + step, n * b)
                threads = self.ray_threads
                if threads == 0 and stop - start < SERIAL_RAY_BATCH:
                    threads = 1
                if self._capi is not None:  # the same command, results read without Python tuples
                    self._capi.cast(ray_from[start:stop], ray_to[start:stop], threads, out=fractions[start:stop])
                    continue
                hits = p.rayTestBatch(
                    ray_from[start:stop], ray_to[start:stop], numThreads=threads,
                    collisionFilterMask=_RAY_MASK, physicsClientId=self._client,
                )
                if len(hits) != stop - start:  # pragma: no cover - the silent failure this split avoids
                    raise RuntimeError(f"rayTestBatch returned {len(hits)} results for {stop - start} rays")
                fractions[start:stop] = np.fromiter(map(_HIT_FRACTION, hits), dtype=np.float64, count=stop - start)
        finally:
            if gc_was_enabled:
                gc.enable()
        # A miss has fraction 1.0, i.e. range_max.
        ranges = self._range_min + fractions * (self._range_max - self._range_min)
        return torch.from_numpy(ranges.reshape(n, b).astype(np.float32))

    def _free_wall_planar(self) -> np.ndarray:
        """``[N, K, 5]`` (cx, cy, hx, hy, yaw) of each copy's free walls in the stage frame, read from PyBullet
        (dynamic mode). Their inertia of 1 kg m² (stage data) keeps them from tipping, so the planar pose suffices."""
        k = len(self._free_walls)
        out = np.empty((self.num_robots, k, 5), dtype=np.float64)
        out[..., 2:4] = self._free_planar[:, 2:4]
        cid = self._client
        for i in range(self.num_robots):
            ox, oy = self._offsets[i]
            for j in range(k):
                (x, y, _), (qx, qy, qz, qw) = p.getBasePositionAndOrientation(int(self._free_bodies[i, j]),
                                                                              physicsClientId=cid)
                out[i, j, 0], out[i, j, 1] = x - ox, y - oy
                out[i, j, 4] = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return out

    def clearance(self) -> torch.Tensor:
        if self._clearance_cache is not None:
            return self._clearance_cache.clone()
        px, py, _ = self._lidar_origins()
        dist = np.full(self.num_robots, self.clearance_cap, dtype=np.float64)
        inside = np.zeros(self.num_robots, dtype=bool)
        # A point inside a box is at most min(hx, hy) from its edges, so only such near points need the inside test.
        if len(self._static_segments):
            dist = np.minimum(dist, _distance_to_segments(px, py, self._static_segment_terms))
            near = dist < self._inside_test_below
            if near.any():
                inside[near] |= _inside_boxes(px[near], py[near], self._static_boxes)
        if len(self._circles):
            centre = np.hypot(px[:, None] - self._circles[:, 0], py[:, None] - self._circles[:, 1])
            dist = np.minimum(dist, np.abs(centre - self._circles[:, 2]).min(axis=1))
            inside |= (centre < self._circles[:, 2]).any(axis=1)
        if self.motion == "dynamic" and len(self._free_walls):
            planar = self._free_wall_planar()
            dist = np.minimum(dist, _distance_to_segments(px, py, _segment_terms(_segments_of(planar))))
            inside |= _inside_boxes(px, py, planar)
        # The LIDAR axis inside an obstacle (only after a teleport or a deep push): nothing is farther from safe.
        dist[inside] = 0.0
        self._clearance_cache = torch.from_numpy(np.minimum(dist, self.clearance_cap))
        return self._clearance_cache.clone()

    def in_contact(self) -> torch.Tensor:
        clearance = self.clearance().numpy()
        contact = clearance <= 0.0
        candidates = np.flatnonzero((clearance < self._footprint_radius + CONTACT_TOLERANCE) & ~contact)
        cid = self._client
        if len(candidates) and not self._robots:
            self._load_robots()
        for i in candidates.tolist():
            body = self._robots[i]
            if self.motion == "kinematic" and not self._body_synced[i]:
                x, y, th = self._poses[i].tolist()
                ox, oy = self._offsets[i]
                p.resetBasePositionAndOrientation(body, (ox + x, oy + y, 0.0), _yaw_quaternion(th),
                                                  physicsClientId=cid)
                self._body_synced[i] = True
            others = [self._meshes[i], *self._free_bodies[i].tolist()]
            contact[i] = any(
                pt[8] <= CONTACT_TOLERANCE
                for other in others
                for pt in p.getClosestPoints(body, int(other), CONTACT_TOLERANCE, physicsClientId=cid)
            )
        return torch.from_numpy(contact)

    def close(self) -> None:
        if getattr(self, "_client", None) is not None:
            try:
                p.disconnect(physicsClientId=self._client)
            finally:
                self._client = None
