"""The PyBullet backend of the navigation env: N TurtleBot3 Burgers in N copies of a stage, one ``DIRECT`` world.

- **One static triangle mesh per copy** holds the walls and static obstacles (round obstacles as 64-gon prisms).
  A ray against a mesh is several times cheaper than against a ``GEOM_CYLINDER``, and Bullet's ray-triangle test is
  exact (no collision margin), so a mesh world reads within 0.12 mm of the true geometry.
- Stage 6's 13 free-standing walls are separate dynamic bodies (1 kg, inertia from the stage data), restored to their
  initial pose whenever :meth:`set_poses` touches their copy.
- **LIDAR** through ``rayTestBatch`` in calls of at most 16,383 rays (a batch of 16,384 silently returns nothing),
  split by whole robots, with C-contiguous float64 arrays. Robots are in a collision group the rays do not test:
  a ray starts 0.12 m out, beyond the robot's own shape, and each copy holds one robot, so the rays could never hit
  one anyway; the filter only spares the narrow phase.
- ``kinematic`` motion integrates :func:`~tb3nav.envs.geometry.unicycle_step` exactly and does **not** move robot
  bodies every step (it does not even load them until :meth:`in_contact` is first called): :meth:`clearance` is
  analytic, and :meth:`in_contact` first rules out every robot whose LIDAR axis is farther from all obstacles
  than the robot's planar footprint radius; only the remaining ones get their body teleported and a PyBullet
  closest-points query (contact = distance <= 1 mm). Nothing is stepped, so stage 6's free walls stay put.
- ``dynamic`` motion drives the URDF's wheel velocity motors (``v, ω`` → wheel speeds through the wheel radius and
  separation) and steps the physics ``round(duration / physics_dt)`` times per control period, with 10 solver
  iterations. Once up to speed a period covers v·0.15 within ~3 %; from rest the first period covers about 70 % of
  it (the motors need ~0.2 s to spin up with 10 iterations). Wheels grip with μ = 1, the caster is frictionless, the
  free walls slide with μ = 0.3 so the 1 kg robot can push them.
- Static bodies are in collision groups that never pair with each other, and the floor is one ``GEOM_PLANE``
  outside the rays' mask.

:meth:`clearance` is computed in closed form in the stage frame (:func:`tb3nav.envs.geometry.clearance`: box edges,
true circles; stage 6's free walls at their current PyBullet poses in ``dynamic`` mode); it agrees with the mesh the
rays see to within the 64-gon's ±0.09 mm.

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
import os
import tempfile
from importlib import resources

import numpy as np
import pybullet as p
import torch

from tb3nav.envs import geometry
from tb3nav.envs.simulator import NavSimulator
from tb3nav.envs.stages import Box, Stage

__all__ = ["PyBulletSimulator", "MAX_RAYS_PER_CALL", "CYLINDER_SIDES"]

#: ``p.MAX_RAY_INTERSECTION_BATCH_SIZE`` says 16,384, but a batch of exactly 16,384 rays returns an empty tuple
#: without an error: stay one below.
MAX_RAYS_PER_CALL = 16_383
#: Round obstacles become prisms of this many sides. With the vertices pushed out so the polygon straddles the circle
#: (see :func:`_polygon_radius`), the largest radial error is r (1 - cos(π/n)) / (1 + cos(π/n)) ≈ 0.09 mm for the
#: 0.15 m cylinders of stage 2, far inside the 1 mm asked of a head-on ray.
CYLINDER_SIDES = 64
#: ``rayTestBatch`` wakes a worker thread per call: below this many rays in a call, ``ray_threads=0`` casts serially
#: because waking the worker costs more than it saves.
SERIAL_RAY_BATCH = 128
#: Solver iterations of the dynamic mode: enough for the wheel motors to track the commanded speed within ~3 % once
#: up to speed; more iterations shorten the spin-up from rest at a proportional physics cost.
SOLVER_ITERATIONS = 10
#: A closest-point distance at or below this counts as touching (Bullet's contact distances carry ~1e-4 m of
#: numerical slack; its default collision margin is about 1 mm).
CONTACT_TOLERANCE = 1e-3

_MOTIONS = ("kinematic", "dynamic")
_HIT_FRACTION = operator.itemgetter(2)  # (objectUniqueId, linkIndex, hitFraction, hitPosition, hitNormal)
# Collision groups. Two bodies pair iff (group_a & mask_b) and (group_b & mask_a). Static bodies must not pair with
# each other: with all-ones masks Bullet's broad phase pairs the wall meshes with the floor and runs the mesh-vs-box
# narrow phase every sub-step. A ray is tested like a body of group 1 with the mask given to rayTestBatch, so
# whatever the LIDAR sees keeps bit 1 in its mask; the meshes are group 1 themselves, which would pair mesh with mesh,
# but the copies never overlap.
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


def _cylinder_outline(center: tuple[float, float], radius: float) -> list[tuple[float, float]]:
    rv = _polygon_radius(radius, CYLINDER_SIDES)
    step = 2 * math.pi / CYLINDER_SIDES
    return [(center[0] + rv * math.cos(step * k), center[1] + rv * math.sin(step * k)) for k in range(CYLINDER_SIDES)]


def _check_arguments(motion, physics_dt, ray_threads, device, num_robots, beam_angles) -> None:
    """``ValueError`` naming the field for a bad constructor argument."""
    if motion not in _MOTIONS:
        raise ValueError(f"env.motion: {motion!r} is not one of {', '.join(map(repr, _MOTIONS))}")
    if not (isinstance(physics_dt, (int, float)) and math.isfinite(physics_dt) and 0.0 < physics_dt <= 0.05):
        raise ValueError(f"env.physics_dt: must be a number in (0, 0.05] seconds, got {physics_dt!r}")
    if isinstance(ray_threads, bool) or not isinstance(ray_threads, int) or ray_threads < 0:
        raise ValueError(f"env.ray_threads: must be an int >= 0 (0: all cores), got {ray_threads!r}")
    if torch.device(device).type != "cpu":
        raise ValueError(f"env.device: the pybullet backend runs on 'cpu' only, got {device!r}")
    if not isinstance(num_robots, numbers.Integral) or isinstance(num_robots, bool) or num_robots < 1:
        raise ValueError(f"env.num_robots: must be an int >= 1, got {num_robots!r}")
    if beam_angles.ndim != 1 or beam_angles.numel() == 0 or beam_angles.numel() > MAX_RAYS_PER_CALL:
        raise ValueError(f"env.beams: beam_angles must be a 1-D tensor of 1..{MAX_RAYS_PER_CALL} angles, got shape "
                         f"{tuple(beam_angles.shape)}")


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
            period is fixed.
        ray_threads: ``numThreads`` of ``rayTestBatch``: 0 lets Bullet use all cores (calls under
            :data:`SERIAL_RAY_BATCH` rays are cast serially), 1 serial, k > 1 that many.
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
        device: str | torch.device = "cpu",
    ):
        self._client = None  # set first: close() (from __del__) must work even if validation fails below
        beam_angles = torch.as_tensor(beam_angles)
        _check_arguments(motion, physics_dt, ray_threads, device, num_robots, beam_angles)
        super().__init__(stage, int(num_robots), beam_angles, device="cpu")
        self.motion = motion
        self.physics_dt = float(physics_dt)
        self.ray_threads = ray_threads
        f = self.facts
        self._range_min = float(f.lidar_range_min)
        self._range_max = float(f.lidar_range_max)
        self._scan_z = float(f.lidar_mount[2])
        self.clearance_cap = self._range_max  # the closed form is exact at every distance
        self._footprint_radius = geometry.footprint_radius(f)
        self._robots_per_call = MAX_RAYS_PER_CALL // self.beam_angles.numel()

        self._client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self._client)
        # deterministicOverlappingPairs: Bullet otherwise orders contact pairs as its broad phase happens to hold them,
        # which depends on every body in the world, and the solver's result depends on that order: a robot's dynamic
        # trajectory then changed with N and with its copy's place. Sorted pairs make each copy evolve alone.
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt, numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1,
            physicsClientId=self._client,
        )
        self._build_world()
        self._poses = torch.zeros(self.num_robots, 3, dtype=torch.float64)
        self._init_ray_tables()
        self._body_synced = torch.zeros(self.num_robots, dtype=torch.bool)  # kinematic: robot body at the pose?
        self._clearance_cache: torch.Tensor | None = None
        self._origins: tuple[torch.Tensor, ...] | None = None
        self.set_poses(torch.arange(self.num_robots), torch.tensor(stage.start_pose, dtype=torch.float64).expand(self.num_robots, 3))

    # ------------------------------------------------------------------ world
    def _build_world(self) -> None:
        """Lay the copies out on a grid and add the static meshes, the floor, stage 6's free walls and the robots."""
        extent = self.stage.extent
        width, height = extent[1] - extent[0], extent[3] - extent[2]
        # Copies on a square grid, the gap between neighbouring arenas longer than a whole ray, so no ray (at most
        # range_max from a LIDAR inside its arena) and no contact can reach another copy.
        spacing = max(width, height) + self._range_max + 1.0
        cols = math.ceil(math.sqrt(self.num_robots))
        self._offsets = torch.tensor(
            [((i % cols) * spacing, (i // cols) * spacing) for i in range(self.num_robots)], dtype=torch.float64
        )
        self._add_static_meshes()
        self._grounds = [self._add_ground()] if self.motion == "dynamic" else []
        self._add_free_walls()
        # The dynamic mode needs the robots' bodies from the start; the kinematic one only for in_contact(), so they
        # are loaded on its first call (an env checking collisions by clearance never pays for them in the broad
        # phase).
        self._robots: list[int] = []
        if self.motion == "dynamic":
            self._load_robots()

    def _add_static_meshes(self) -> None:
        """One triangle mesh of every static wall and obstacle (and, in kinematic mode, stage 6's free walls, which
        nothing moves there), placed at each copy's offset; and the same geometry as planar tables for
        :meth:`clearance`."""
        cid = self._client
        # kinematic: the free walls join the static mesh at rest (exact faces, no Bullet box margin)
        free_walls_movable = self.motion == "dynamic"
        boxes = [b for b in self.stage.boxes if b.static or not free_walls_movable]
        verts, tris = [], []
        for b in boxes:
            v, t = _prism_triangles(b.corners(), *geometry.rest_z_range(b), first=len(verts))
            verts += v
            tris += t
        for c in self.stage.cylinders:
            v, t = _prism_triangles(_cylinder_outline(c.center, c.radius), *c.z_range, first=len(verts))
            verts += v
            tris += t
        self._static_boxes = geometry.box_rows([b for b in boxes if geometry.spans_height(b, self._scan_z)])
        self._circles = geometry.cylinder_rows(
            [c for c in self.stage.cylinders if geometry.spans_height(c, self._scan_z)]
        )
        mesh_shape = p.createCollisionShape(
            p.GEOM_MESH, vertices=verts, indices=tris, flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid
        )
        self._meshes = []
        for ox, oy in self._offsets.tolist():
            body = p.createMultiBody(0.0, mesh_shape, basePosition=(ox, oy, 0.0), physicsClientId=cid)
            p.setCollisionFilterGroupMask(body, -1, _STATIC_GROUP, _MASKS[_STATIC_GROUP], physicsClientId=cid)
            self._meshes.append(body)

    def _add_ground(self) -> int:
        """One ``GEOM_PLANE`` for the whole world (plane-vs-convex contacts are cheaper than a box floor per copy).
        Its unbounded box enters every ray's broad phase, but its collision group is outside the rays' mask."""
        cid = self._client
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        body = p.createMultiBody(0.0, plane, physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=_GROUND_FRICTION, physicsClientId=cid)
        p.setCollisionFilterGroupMask(body, -1, _GROUND_GROUP, _MASKS[_GROUND_GROUP], physicsClientId=cid)
        return body

    def _add_free_walls(self) -> None:
        """Stage 6's free walls as one dynamic body each per copy (dynamic mode only)."""
        cid = self._client
        self._free_walls = list(self.stage.dynamic_boxes) if self.motion == "dynamic" else []
        self._free_rest = [
            (b.center[0], b.center[1], sum(geometry.rest_z_range(b)) / 2, _yaw_quaternion(b.yaw))
            for b in self._free_walls
        ]
        self._free_half_sizes = torch.tensor([(b.size[0] / 2, b.size[1] / 2) for b in self._free_walls],
                                             dtype=torch.float64).reshape(-1, 2)
        self._free_bodies = [[] for _ in range(self.num_robots)]
        shapes = [
            p.createCollisionShape(p.GEOM_BOX, halfExtents=[s / 2 for s in b.size], physicsClientId=cid)
            for b in self._free_walls
        ]
        for i, (ox, oy) in enumerate(self._offsets.tolist()):
            for (x, y, z, q), b, shape in zip(self._free_rest, self._free_walls, shapes):
                body = p.createMultiBody(b.mass, shape, basePosition=(ox + x, oy + y, z), baseOrientation=q,
                                         physicsClientId=cid)
                p.changeDynamics(body, -1, localInertiaDiagonal=_inertia_diag(self.stage.key, b),
                                 lateralFriction=_FREE_WALL_FRICTION, physicsClientId=cid)
                p.setCollisionFilterGroupMask(body, -1, _FREE_WALL_GROUP, _MASKS[_FREE_WALL_GROUP],
                                              physicsClientId=cid)
                self._free_bodies[i].append(body)

    def _load_robots(self) -> None:
        cid = self._client
        with resources.as_file(resources.files("tb3nav.envs").joinpath("assets", "turtlebot3_burger.urdf")) as urdf:
            for ox, oy in self._offsets.tolist():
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
        yaw = torch.atan2(torch.sin(poses[:, 2]), torch.cos(poses[:, 2]))
        self._poses[ids] = torch.stack([poses[:, 0], poses[:, 1], yaw], -1)
        self._poses_changed()
        if self.motion == "kinematic":  # nothing is ever stepped in kinematic mode, so the free walls cannot have moved
            self._body_synced[ids] = False
            return
        cid = self._client
        for i, (x, y, th) in zip(ids.tolist(), self._poses[ids].tolist()):
            body = self._robots[i]
            ox, oy = self._offsets[i].tolist()
            p.resetBasePositionAndOrientation(body, (ox + x, oy + y, 0.0), _yaw_quaternion(th), physicsClientId=cid)
            p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=cid)
            for j in self._wheel_joints:
                p.resetJointState(body, j, 0.0, 0.0, physicsClientId=cid)
            self._restore_free_walls(i)

    def _restore_free_walls(self, copy: int) -> None:
        cid = self._client
        ox, oy = self._offsets[copy].tolist()
        for body, (x, y, z, q) in zip(self._free_bodies[copy], self._free_rest):
            p.resetBasePositionAndOrientation(body, (ox + x, oy + y, z), q, physicsClientId=cid)
            p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=cid)

    def advance(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
        linear, angular = self._checked_velocities(linear, angular, duration)
        if self.motion == "kinematic":
            self._poses = geometry.unicycle_step(self._poses, linear, angular, float(duration))
            self._body_synced[:] = False
        else:
            self._advance_dynamic(linear, angular, float(duration))
        self._poses_changed()

    def _advance_dynamic(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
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
        for _ in range(substeps):
            p.stepSimulation(physicsClientId=cid)
        self._poses = self._planar_poses(self._robots, self._offsets)

    def _planar_poses(self, bodies: list[int], offsets: torch.Tensor) -> torch.Tensor:
        """``[len(bodies), 3]`` (x, y, yaw) of ``bodies`` in the stage frame of the copies at ``offsets``."""
        cid = self._client
        rows = [p.getBasePositionAndOrientation(body, physicsClientId=cid) for body in bodies]
        xy = torch.tensor([position[:2] for position, _ in rows], dtype=torch.float64).reshape(-1, 2)
        quaternions = torch.tensor([q for _, q in rows], dtype=torch.float64).reshape(-1, 4)
        return torch.cat([xy - offsets, geometry.yaw_from_quaternions(quaternions)[:, None]], -1)

    def poses(self) -> torch.Tensor:
        return self._poses.clone()

    def checkpoint_state(self) -> dict:
        """The poses; in dynamic mode also the whole physics world as Bullet serialises it (``saveBullet``: every
        body's pose and velocity, joint states, and the contact points the solver warm-starts from, which
        ``restoreState`` needs to continue deterministically). Kinematic mode moves no body between steps (a
        robot's body is placed from its pose whenever :meth:`in_contact` needs it), so its poses are its state."""
        state = {"poses": self._poses.clone(), "world": None}
        if self.motion == "dynamic":
            with tempfile.TemporaryDirectory(prefix="tb3nav_bullet_") as folder:
                path = os.path.join(folder, "world.bullet")
                p.saveBullet(path, physicsClientId=self._client)
                with open(path, "rb") as file:
                    state["world"] = file.read()
        return state

    def load_checkpoint_state(self, state: dict) -> None:
        """Restore :meth:`checkpoint_state` (``restoreState`` of the saved world into this one, built alike)."""
        poses = self._checked_state_poses(state)
        if (state["world"] is None) != (self.motion == "kinematic"):
            raise ValueError(f"env.motion: the checkpoint's simulator is "
                             f"{'kinematic' if state['world'] is None else 'dynamic'}, this one {self.motion}")
        if state["world"] is not None:
            with tempfile.TemporaryDirectory(prefix="tb3nav_bullet_") as folder:
                path = os.path.join(folder, "world.bullet")
                with open(path, "wb") as file:
                    file.write(state["world"])
                p.restoreState(fileName=path, physicsClientId=self._client)
        self._poses = poses
        self._body_synced[:] = False
        self._poses_changed()

    def _poses_changed(self) -> None:
        """Forget what was computed from the robots' poses (and, in dynamic mode, the free walls'): call after every
        write to ``_poses`` and every physics step."""
        self._clearance_cache = None
        self._origins = None

    def _lidar_origins(self) -> tuple[torch.Tensor, ...]:
        """LIDAR axis (x, y) in the stage frame and the headings' cosine and sine, ``[N]`` each; computed once per
        pose state (:meth:`scan` and :meth:`clearance` both need them on every step)."""
        if self._origins is None:
            self._origins = geometry.lidar_origins(self._poses, self.facts)
        return self._origins

    def _init_ray_tables(self) -> None:
        """The constant tables of :meth:`scan`, which writes every ray's two end points with one batched matrix
        product. The point r metres out along a beam at angle a of a robot at (x, y, θ) is (x, y) + R(θ) q with
        q = m + r (cos a, sin a) (m: the LIDAR's mount offset), i.e. cos θ (qx, qy) + sin θ (−qy, qx) + (x, y):
        linear in (cos θ, sin θ, x, y). ``_ray_matrix`` ``[2, 4, B*3]`` holds those four rows for r = range_min
        (the rays' starts) and r = range_max (their ends); ``_ray_constant`` ``[2, N, B*3]`` each copy's offset in
        the world and the scan height."""
        n, b = self.num_robots, self.beam_angles.numel()
        ca, sa = torch.cos(self.beam_angles), torch.sin(self.beam_angles)
        mx, my = self.facts.lidar_mount[0], self.facts.lidar_mount[1]
        tables = []
        for r in (self._range_min, self._range_max):
            ax, ay = mx + r * ca, my + r * sa  # [B]: the end point in the robot frame
            zero, one = torch.zeros(b, dtype=torch.float64), torch.ones(b, dtype=torch.float64)
            rows = [torch.stack([ax, ay, zero], -1), torch.stack([-ay, ax, zero], -1),  # times cos θ, sin θ
                    torch.stack([one, zero, zero], -1), torch.stack([zero, one, zero], -1)]  # times x, y
            tables.append(torch.stack(rows).reshape(4, b * 3))
        self._ray_matrix = torch.stack(tables)  # [2, 4, B*3]: start points, end points
        copy = torch.cat([self._offsets, torch.full((n, 1), self._scan_z, dtype=torch.float64)], -1)  # [N, 3]
        self._ray_constant = copy.repeat(1, b).expand(2, n, b * 3).contiguous()
        # rayTestBatch's C-contiguous float64 inputs, rewritten by every scan: [0] the rays' starts, [1] their ends
        self._rays = torch.empty(2, n, b * 3, dtype=torch.float64)

    def scan(self) -> torch.Tensor:
        _, _, c, s = self._lidar_origins()
        n, b = self.num_robots, self.beam_angles.numel()
        coefficients = torch.stack([c, s, self._poses[:, 0], self._poses[:, 1]], -1)  # [N, 4]
        torch.baddbmm(self._ray_constant, coefficients.expand(2, n, 4), self._ray_matrix, out=self._rays)
        rays = self._rays.numpy()
        fractions = torch.from_numpy(self._cast(rays[0].reshape(n * b, 3), rays[1].reshape(n * b, 3)))
        # A miss has fraction 1.0, i.e. range_max.
        return fractions.mul_(self._range_max - self._range_min).add_(self._range_min).view(n, b).to(torch.float32)

    def _cast(self, ray_from: np.ndarray, ray_to: np.ndarray) -> np.ndarray:
        """Hit fractions of every ray, in ``rayTestBatch`` calls of whole robots' scans."""
        total = ray_from.shape[0]
        fractions = np.empty(total, dtype=np.float64)
        step = self._robots_per_call * self.beam_angles.numel()
        gc_was_enabled = gc.isenabled()
        gc.disable()  # the result is one small tuple per ray: a gc pass in the middle of building them is wasted
        try:
            for start in range(0, total, step):
                stop = min(start + step, total)
                threads = 1 if self.ray_threads == 0 and stop - start < SERIAL_RAY_BATCH else self.ray_threads
                hits = p.rayTestBatch(ray_from[start:stop], ray_to[start:stop], numThreads=threads,
                                      collisionFilterMask=_RAY_MASK, physicsClientId=self._client)
                if len(hits) != stop - start:  # pragma: no cover - the silent failure the split avoids
                    raise RuntimeError(f"rayTestBatch returned {len(hits)} results for {stop - start} rays")
                fractions[start:stop] = np.fromiter(map(_HIT_FRACTION, hits), dtype=np.float64, count=stop - start)
        finally:
            if gc_was_enabled:
                gc.enable()
        return fractions

    def _free_wall_rows(self) -> torch.Tensor:
        """``[N, K, 6]`` box rows (:func:`tb3nav.envs.geometry.box_rows`) of each copy's free walls at their current
        PyBullet poses (dynamic mode). Their inertia from the stage data keeps them from tipping, so the planar pose
        suffices."""
        k = len(self._free_walls)
        bodies = [body for copy in self._free_bodies for body in copy]
        poses = self._planar_poses(bodies, self._offsets.repeat_interleave(k, 0)).reshape(self.num_robots, k, 3)
        yaw = poses[..., 2]
        half = self._free_half_sizes.expand(self.num_robots, k, 2)
        return torch.cat([poses[..., :2], torch.cos(yaw)[..., None], torch.sin(yaw)[..., None], half], -1)

    def clearance(self) -> torch.Tensor:
        if self._clearance_cache is None:
            ox, oy, _, _ = self._lidar_origins()
            groups = [self._static_boxes]
            if self._free_walls:
                groups.append(self._free_wall_rows().unbind(-1))
            self._clearance_cache = geometry.clearance(ox, oy, groups, self._circles, self.clearance_cap)
        return self._clearance_cache.clone()

    def in_contact(self) -> torch.Tensor:
        clearance = self.clearance()
        contact = clearance <= 0.0
        candidates = ((clearance < self._footprint_radius + CONTACT_TOLERANCE) & ~contact).nonzero().flatten()
        if len(candidates) and not self._robots:
            self._load_robots()
        cid = self._client
        for i in candidates.tolist():
            body = self._robots[i]
            if self.motion == "kinematic" and not self._body_synced[i]:
                x, y, th = self._poses[i].tolist()
                ox, oy = self._offsets[i].tolist()
                p.resetBasePositionAndOrientation(body, (ox + x, oy + y, 0.0), _yaw_quaternion(th),
                                                  physicsClientId=cid)
                self._body_synced[i] = True
            others = [self._meshes[i], *self._free_bodies[i]]
            contact[i] = any(
                pt[8] <= CONTACT_TOLERANCE
                for other in others
                for pt in p.getClosestPoints(body, other, CONTACT_TOLERANCE, physicsClientId=cid)
            )
        return contact

    def close(self) -> None:
        if getattr(self, "_client", None) is not None:
            try:
                p.disconnect(physicsClientId=self._client)
            finally:
                self._client = None
