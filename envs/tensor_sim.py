"""A batched, analytic simulator backend: N TurtleBot3 Burgers as torch tensors, on CPU or GPU.

Every obstacle of the six stages is a vertical prism spanning the scan plane (walls and boxes of any yaw, and
cylinders), so the LIDAR, the clearance and the contact test have exact planar answers. This backend computes them
with tensor algebra instead of a physics engine:

- **Motion**: the exact unicycle integration :func:`tb3nav.envs.simulator.unicycle_step` on float64 poses, the
  same function PyBullet's ``kinematic`` mode calls, so the two backends agree to rounding.
- **LIDAR**: every box is packed at init into its four edges, oriented counter-clockwise, in one ``[S, 4]`` tensor;
  cylinders into one ``[C, 3]`` tensor. A beam ``d`` from the LIDAR origin hits edge ``A -> B`` (both relative to
  the origin) iff ``d x A >= 0`` and ``d x B <= 0``, at range ``t = (A x B) / (d x (B - A))``. With the beam
  directions fixed in the robot frame, every cross product of every (robot, edge, beam) comes out of one
  ``[3 n K, 2] @ [2, B]`` matrix product per chunk of robots (its operand built as contiguous coefficient-major
  blocks), and the hit test is folded into adds and clamps (see :func:`_nearest_hits_impl`); the test that a hit
  lies beyond ``range_min`` runs only for chunks holding a robot within ``range_min`` of a surface (from the exact
  clearance, computed once per pose update and shared with :meth:`TensorSimulator.clearance`). Only *front* faces
  are kept (``A x B < 0``: the origin lies outside the face's line), which halves the work and gives the issue's
  rule: a ray whose start point lies inside an obstacle does not see that obstacle. Rays start at ``range_min`` as
  in PyBullet (a surface nearer than that is invisible) and a ray that meets nothing reads ``range_max``. Cylinders
  use the entry root of the ray-circle equation, written as ``b - sqrt((r - h)(r + h))`` (``h`` the perpendicular
  offset) so that it stays accurate near tangency. (The PyBullet backend's triangle mesh differs in one case only:
  a ray starting inside an obstacle sees the inner side of its far face there. That needs the LIDAR within
  ``range_min`` of a surface, a collision state.)
- **Culling**: a grid of 0.25 m cells over the arena (plus a ``range_max`` margin) lists, per cell, the edges that
  can be a front face within ``range_max`` of some point of the cell, and the boxes within reach of the robot's
  footprint or of the clearance cap. Each robot gathers its cell's fixed-size candidate lists, so the shapes never
  depend on the data (no host synchronisation: the step runs unchanged on CUDA). The lists are conservative by
  construction, so culling changes no result.
- **Fused kernel** (``scan_kernel="fused"``): the same geometry written as plain broadcast expressions over
  ``[n, B, K]`` (:func:`_fused_scan_and_clearance`, the clearance included) and compiled by ``torch.compile`` into
  one loop nest per simulator, so no ``[n, B, K]`` temporary is ever stored. On 2 CPU cores at N = 4096 it casts
  10 beams 2.3-2.5x faster than the matrix product (whose cost at 10 beams is the per-edge passes over memory)
  and 360 beams 0.7x as fast (there the matrix product's BLAS wins); measured, see ``results/bench_env.json``.
- **Clearance**: exact planar distance from the LIDAR origin to the nearest box (in the box frame) or cylinder
  surface, 0 when the origin is inside an obstacle (as in the PyBullet backend), capped at
  :attr:`clearance_cap` = 0.5 m.
- **Contact**: the Burger's collision footprint from :func:`tb3nav.envs.stages.robot_facts` (base box
  0.14 x 0.14 m centred at x = -0.032 m, plus the two wheels, 0.066 x 0.018 m rectangles at y = +/-0.08 m) against
  every box by the separating-axis test and every cylinder by the rectangle-circle distance; touching counts.

**Stage 6's free-standing walls are static in this backend**: the robot cannot push them, they stay at their
initial poses (``inner_wall_big2`` in its resting pose, spanning the scan plane), and ``set_poses`` has nothing to
restore. Stage 3's rotating wall is also taken at its initial yaw (its rotation is off by default in the data).
"""

from __future__ import annotations

import math
import types

import torch

from tb3nav.envs.simulator import NavSimulator, unicycle_step
from tb3nav.envs.stages import Box, Cylinder, Stage

__all__ = ["TensorSimulator"]

#: side of the culling grid's square cells (m); 0.25 m keeps the candidate lists short without many cells.
CULL_CELL = 0.25
#: a box edge stands for a point far away: padding for the fixed-size candidate lists, never hit, never near.
_FAR = 1.0e6
#: the largest footprint growth ``_contact`` supports (the near-box lists are built for it).
MAX_CONTACT_MARGIN = 0.01
#: what ``TensorSimulator(scan_kernel=...)`` accepts (see the class docstring).
SCAN_KERNELS = ("matmul", "fused")
#: default ray-casting chunk (elements of one float32 temporary) on CPU and on a GPU.
CPU_CHUNK_ELEMENTS = 1 << 17  # per intra-op thread: best of 2^14..2^22 at 1 and 2 threads, 10 and 360 beams (measured)
GPU_CHUNK_ELEMENTS = 1 << 27
#: scale that turns a failed hit condition (a negative margin, metres or 1/metres) into a huge negative 1/range;
#: a miss passing within about 1e-10 m of an edge's end can read as a hit: far below float32 resolution.
HIT_PENALTY = 1.0e12
#: a robot whose clearance exceeds range_min by this much cannot see a surface nearer than range_min (float32
#: ranges round by ~1e-7 m), so its scan skips that test.
NEAR_TEST_SLACK = 1.0e-4


def _spans(obstacle: Box | Cylinder, z: float) -> bool:
    """Whether ``obstacle`` meets height ``z``; a free (non-static) box is taken at rest on the floor, as it lies
    after falling (stage 6's ``inner_wall_big2`` is listed floating at 0.35-0.65 m; at rest it spans 0-0.3 m)."""
    lo, hi = obstacle.z_range
    if isinstance(obstacle, Box) and not obstacle.static and lo > 0:
        lo, hi = 0.0, hi - lo
    return lo <= z <= hi


def _box_rows(boxes: tuple[Box, ...]) -> torch.Tensor:
    """``[M, 6]`` float64 (cx, cy, cos yaw, sin yaw, half x, half y)."""
    rows = [(b.center[0], b.center[1], math.cos(b.yaw), math.sin(b.yaw), b.size[0] / 2, b.size[1] / 2) for b in boxes]
    return torch.tensor(rows, dtype=torch.float64).reshape(-1, 6)


def _box_edges(boxes: tuple[Box, ...]) -> torch.Tensor:
    """``[4M, 4]`` float64 edges (x0, y0, x1, y1), counter-clockwise around each box (outward normal on the right)."""
    edges = []
    for b in boxes:
        c = b.corners()
        for i in range(4):
            edges.append((*c[i], *c[(i + 1) % 4]))
    return torch.tensor(edges, dtype=torch.float64).reshape(-1, 4)


def _point_segment_distance(points: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """``[P, E]`` distance from points ``[P, 2]`` to segments ``[E, 4]``."""
    a = edges[None, :, 0:2]
    e = edges[None, :, 2:4] - a
    rel = points[:, None, :] - a
    u = ((rel * e).sum(-1) / (e * e).sum(-1).clamp_min(1e-300)).clamp(0.0, 1.0)
    return (rel - u[..., None] * e).norm(dim=-1)


def _point_box_signed_distance(px, py, boxes) -> torch.Tensor:
    """Signed distance from points to boxes (``boxes`` as in :func:`_box_rows`, or its six columns as a sequence,
    broadcast against px, py): the distance to the boundary outside, minus the depth below the nearest face inside."""
    cx, cy, c, s, hx, hy = boxes.unbind(-1) if isinstance(boxes, torch.Tensor) else boxes
    dx, dy = px - cx, py - cy
    qx = (c * dx + s * dy).abs() - hx  # > 0: outside the slab along the box's x axis
    qy = (-s * dx + c * dy).abs() - hy
    outside = torch.hypot(qx.clamp_min(0.0), qy.clamp_min(0.0))
    return torch.where((qx > 0) | (qy > 0), outside, torch.maximum(qx, qy))


def _pad_lists(flags: torch.Tensor, pad_index: int) -> torch.Tensor:
    """Rows of a ``[G, M]`` bool table as index lists ``[G, K]`` (K = the longest row), padded with ``pad_index``."""
    width = max(int(flags.sum(1).max().item()) if flags.numel() else 0, 1)
    order = torch.argsort((~flags).to(torch.int8), dim=1, stable=True)[:, :width]
    keep = torch.gather(flags, 1, order)
    return torch.where(keep, order, torch.full_like(order, pad_index))


class TensorSimulator(NavSimulator):
    """N Burgers in N copies of one stage, simulated with analytic geometry on torch tensors.

    Implements :class:`tb3nav.envs.simulator.NavSimulator` (see its conventions). Kinematic only: poses follow the
    exact unicycle (:func:`tb3nav.envs.simulator.unicycle_step`) and pass through obstacles; the env reads
    :meth:`clearance` / :meth:`in_contact` to end an episode. **Stage 6's free-standing walls are static here**
    (they cannot be pushed and stay at their initial poses). Obstacles are treated as vertical prisms spanning the
    scan plane and the footprint's height. See the module docstring for the algorithms.

    Args:
        stage: the stage every copy holds (:func:`tb3nav.envs.stages.load_stage`).
        num_robots: N >= 1.
        beam_angles: ``[B]`` angles (rad, relative to the heading, counter-clockwise) that :meth:`scan` casts.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"`` or a :class:`torch.device`; every tensor lives there.
        ray_dtype: ``torch.float32`` (default, fast; ranges within a few 1e-7 m of float64 on the stages'
            scale) or ``torch.float64``. Poses are always float64. :meth:`scan` returns this dtype.
        chunk_elements: upper bound on the size of one ray-casting temporary (robots x candidate edges x beams);
            robots are processed in chunks of that size. Default: ``CPU_CHUNK_ELEMENTS`` per intra-op thread on CPU
            (the temporaries stay in cache: 2-4x faster than one big pass, measured), ``GPU_CHUNK_ELEMENTS`` elsewhere.
            ``matmul`` kernel only.
        scan_kernel: how :meth:`scan` casts: ``matmul`` (default: eager torch, one matrix product per chunk of
            robots; the faster one on CPU at 360 beams) or ``fused`` (the same geometry as one ``torch.compile``
            kernel, which also computes the clearance: 2.3-2.5x faster scans at 10 beams on 2 CPU cores, 0.7x at
            360, measured at N = 4096; it compiles on the first scan, 4-15 s on CPU, once per simulator, with a
            graph seen before back from inductor's on-disk cache in under a second, and needs a C++ compiler on CPU
            or Triton on a GPU). Ranges agree with ``matmul`` to float32 rounding.

    Example:
        >>> from tb3nav.envs.stages import load_stage
        >>> from tb3nav.envs.simulator import beam_angles
        >>> sim = TensorSimulator(load_stage("4"), 64, beam_angles(360)[0])
        >>> sim.set_poses(torch.arange(64), torch.zeros(64, 3, dtype=torch.float64))
        >>> sim.advance(torch.full((64,), 0.2), torch.zeros(64), 0.15)
        >>> sim.scan().shape
        torch.Size([64, 360])
    """

    def __init__(
        self,
        stage: Stage,
        num_robots: int,
        beam_angles: torch.Tensor,
        *,
        device: str | torch.device = "cpu",
        ray_dtype: torch.dtype = torch.float32,
        chunk_elements: int | None = None,
        scan_kernel: str = "matmul",
    ):
        if not isinstance(stage, Stage):
            raise ValueError(
                f"stage: expected a tb3nav.envs.stages.Stage (load_stage(name)), got {type(stage).__name__}"
            )
        if isinstance(num_robots, bool) or not isinstance(num_robots, int) or num_robots < 1:
            raise ValueError(f"num_robots: must be an int >= 1, got {num_robots!r}")
        if not isinstance(beam_angles, torch.Tensor) or beam_angles.ndim != 1 or beam_angles.numel() < 1:
            raise ValueError(f"beam_angles: must be a 1-D tensor of at least one angle, got {beam_angles!r}")
        if not torch.isfinite(beam_angles).all():
            raise ValueError("beam_angles: every angle must be finite")
        if ray_dtype not in (torch.float32, torch.float64):
            raise ValueError(f"ray_dtype: {ray_dtype!r} is not one of torch.float32, torch.float64")
        if chunk_elements is not None and (
            isinstance(chunk_elements, bool) or not isinstance(chunk_elements, int) or chunk_elements < 1
        ):
            raise ValueError(f"chunk_elements: must be None or an int >= 1, got {chunk_elements!r}")
        if scan_kernel not in SCAN_KERNELS:
            raise ValueError(f"scan_kernel: {scan_kernel!r} is not one of {', '.join(map(repr, SCAN_KERNELS))}")
        try:
            device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"device: {device!r} is not a torch device ('cpu', 'cuda', 'cuda:0', ...)") from err
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device: {device} requested but CUDA is not available; use 'cpu'")
        super().__init__(stage, num_robots, beam_angles, device=device)
        self.ray_dtype = ray_dtype
        self.scan_kernel = scan_kernel
        self._compiled_scan = None  # the fused kernel, compiled on the first scan (see _fused_scan)
        if chunk_elements is None and device.type != "cpu":  # a GPU wants few, big launches
            chunk_elements = GPU_CHUNK_ELEMENTS
        self.chunk_elements = chunk_elements  # None: CPU_CHUNK_ELEMENTS per intra-op thread, decided per call
        #: sort robots by their candidate count and cut each chunk's lists to its longest (see _scan_rows): free on a
        #: CPU, a host synchronisation on a GPU, so on by default only on CPU (same results either way).
        self.trim_candidate_lists = device.type == "cpu"
        f = self.facts
        self.range_min = float(f.lidar_range_min)
        self.range_max = float(f.lidar_range_max)
        self.lidar_offset = (float(f.lidar_mount[0]), float(f.lidar_mount[1]))
        self.clearance_cap = 0.5

        dev, f64 = self.device, torch.float64
        # only what meets the scan plane (every obstacle of the six stages does; a free wall counts at rest).
        scan_z = float(f.lidar_mount[2])
        boxes = tuple(b for b in stage.boxes if _spans(b, scan_z))
        cylinders = tuple(c for c in stage.cylinders if _spans(c, scan_z))
        # --- obstacles, packed once: boxes [M, 6], edges [S, 4], cylinders [C, 3]; each gets a far padding row.
        box_rows = _box_rows(boxes)
        edges = _box_edges(boxes)
        cyl = torch.tensor([(c.center[0], c.center[1], c.radius) for c in cylinders], dtype=f64).reshape(-1, 3)
        self.num_boxes, self.num_edges, self.num_cylinders = box_rows.shape[0], edges.shape[0], cyl.shape[0]

        # --- the robot's collision footprint, rectangles in the base frame: (centre x, centre y, half x, half y).
        bx, by = f.base_box_center[0], f.base_box_center[1]
        parts = [(bx, by, f.base_box_size[0] / 2, f.base_box_size[1] / 2)]
        half_sep = f.wheel_separation / 2
        for side in (1.0, -1.0):  # wheels: the cylinder's footprint, 2r along x by the width along y
            parts.append((0.0, side * half_sep, f.wheel_radius, f.wheel_width / 2))
        footprint = torch.tensor(parts, dtype=f64)
        # radius of the footprint about the LIDAR origin: beyond it no contact is possible.
        lx, ly = self.lidar_offset
        corners_x = footprint[:, 0:1] + footprint[:, 2:3] * torch.tensor([[1.0, -1.0, -1.0, 1.0]], dtype=f64)
        corners_y = footprint[:, 1:2] + footprint[:, 3:4] * torch.tensor([[1.0, 1.0, -1.0, -1.0]], dtype=f64)
        self.footprint_radius = float(torch.hypot(corners_x - lx, corners_y - ly).max())

        # --- culling grid over every obstacle's extent plus range_max: outside it no edge is within range_max.
        xs = torch.cat([edges[:, 0], cyl[:, 0] - cyl[:, 2], cyl[:, 0] + cyl[:, 2]])
        ys = torch.cat([edges[:, 1], cyl[:, 1] - cyl[:, 2], cyl[:, 1] + cyl[:, 2]])
        xmin, xmax, ymin, ymax = float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
        margin = self.range_max + CULL_CELL
        self._grid_origin = (xmin - margin, ymin - margin)
        self._grid_shape = (
            int(math.ceil((xmax - xmin + 2 * margin) / CULL_CELL)),
            int(math.ceil((ymax - ymin + 2 * margin) / CULL_CELL)),
        )
        gx, gy = self._grid_shape
        ix, iy = torch.meshgrid(torch.arange(gx, dtype=f64), torch.arange(gy, dtype=f64), indexing="ij")
        centres = torch.stack(
            [
                self._grid_origin[0] + (ix.reshape(-1) + 0.5) * CULL_CELL,
                self._grid_origin[1] + (iy.reshape(-1) + 0.5) * CULL_CELL,
            ],
            dim=-1,
        )  # [G, 2]
        half_diag = CULL_CELL * math.sqrt(0.5) + 1e-6
        slack = 1e-6
        if self.num_edges:
            edge_dist = _point_segment_distance(centres, edges)  # [G, S]
            cell_corners = centres[:, None, :] + (CULL_CELL / 2 + slack) * torch.tensor(
                [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=f64
            )  # [G, 4, 2]
            a = edges[:, 0:2]
            e = edges[:, 2:4] - a
            rel = cell_corners[:, :, None, :] - a  # [G, 4, S, 2]
            outer = rel[..., 0] * e[:, 1] - rel[..., 1] * e[:, 0]  # > 0: corner on the outer side of the edge's line
            ray_flags = (outer.amax(1) > -slack) & (edge_dist <= self.range_max + half_diag)
            # distance from the cell centre to each box as a region (0 inside): the box holding the nearest
            # surface within the cap, and any box the footprint can touch, are within reach of the whole cell.
            box_dist = _point_box_region_distance(centres[:, None, 0], centres[:, None, 1], box_rows[None])
            contact_reach = self.footprint_radius + MAX_CONTACT_MARGIN * math.sqrt(2.0)
            near_reach = max(self.clearance_cap, contact_reach) + half_diag
            near_box_flags = box_dist <= near_reach
        else:  # pragma: no cover - every stage has walls
            ray_flags = torch.zeros(centres.shape[0], 0, dtype=torch.bool)
            near_box_flags = torch.zeros(centres.shape[0], 0, dtype=torch.bool)
        # one extra empty cell for every point outside the grid.
        ray_flags = torch.cat([ray_flags, torch.zeros(1, ray_flags.shape[1], dtype=torch.bool)])
        near_box_flags = torch.cat([near_box_flags, torch.zeros(1, near_box_flags.shape[1], dtype=torch.bool)])
        self._ray_candidates = _pad_lists(ray_flags, self.num_edges).to(dev)  # [G + 1, Ke] into edges (+ pad)
        self._ray_counts = ray_flags.sum(1).to(dev)  # [G + 1] edges listed per cell (the rest is padding)
        self._near_candidates = _pad_lists(near_box_flags, self.num_boxes).to(dev)  # [G + 1, Kb] into boxes (+ pad)

        pad_edge = torch.tensor([[_FAR, _FAR, _FAR, _FAR]], dtype=f64)  # A x B = 0: never a front face
        pad_box = torch.tensor([[_FAR, _FAR, 1.0, 0.0, 0.0, 0.0]], dtype=f64)
        # [4, S + 1] rows x0, y0 (endpoint A) and ex, ey (B - A): gathers from it give contiguous [4, n, K] blocks.
        # The padding edge becomes A = far away, e = 0 (A x B = 0: never a front face).
        padded = torch.cat([edges, pad_edge])
        self._edge_columns = torch.cat([padded[:, 0:2], padded[:, 2:4] - padded[:, 0:2]], dim=1).T.contiguous().to(dev)
        self._boxes = torch.cat([box_rows, pad_box]).to(dev)
        # [G + 1, 6, Kb]: each cell's near boxes, column-major, for the clearance's one row gather per robot
        self._near_box_table = self._boxes[self._near_candidates].transpose(1, 2).contiguous()
        self._cylinders = cyl.to(dev)
        self._footprint = footprint.to(dev)
        # beam directions in the robot frame as the right-hand side of the cross products: [2, B] (-sin, cos)
        # so that [ax, ay] @ it = d x a; and (cos, sin) for the dot products of the cylinder test.
        ang = self.beam_angles
        self._cross_rhs = torch.stack([-torch.sin(ang), torch.cos(ang)]).to(ray_dtype)
        self._dot_rhs = torch.stack([torch.cos(ang), torch.sin(ang)]).to(ray_dtype)
        self._poses = torch.zeros(self.num_robots, 3, dtype=f64, device=dev)
        self._clearance_cache: torch.Tensor | None = None  # clearance() of the current poses
        sx, sy, syaw = stage.start_pose
        self._poses[:] = torch.tensor([sx, sy, math.atan2(math.sin(syaw), math.cos(syaw))], dtype=f64, device=dev)

    # ------------------------------------------------------------------ NavSimulator API
    def set_poses(self, ids: torch.Tensor, poses: torch.Tensor) -> None:
        """Teleport robots ``ids`` to ``poses`` (yaw wrapped to (-pi, pi]); the free walls are static here, so
        there is nothing else to restore. ``ids`` may also be a ``[N]`` bool mask. On CPU, ids outside
        ``[0, N)`` raise ValueError (on a GPU the check would synchronise, so it is left to the indexing)."""
        ids = torch.as_tensor(ids, device=self.device)
        if ids.dtype == torch.bool:
            if ids.shape != (self.num_robots,):
                raise ValueError(f"ids: a bool mask must have shape ({self.num_robots},), got {tuple(ids.shape)}")
            ids = ids.nonzero().squeeze(-1)
        ids = ids.to(torch.long).reshape(-1)
        if self.device.type == "cpu" and ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_robots):
            raise ValueError(f"ids: must be in [0, {self.num_robots}), got {ids.tolist()}")
        poses = torch.as_tensor(poses, device=self.device).to(torch.float64)
        if poses.shape != (ids.numel(), 3):
            raise ValueError(
                f"poses: expected shape ({ids.numel()}, 3) for {ids.numel()} ids, got {tuple(poses.shape)}"
            )
        yaw = torch.atan2(torch.sin(poses[:, 2]), torch.cos(poses[:, 2]))
        self._poses[ids] = torch.stack([poses[:, 0], poses[:, 1], yaw], dim=-1)
        self._clearance_cache = None

    def advance(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
        """Exact unicycle motion of every robot (no collision response: the env ends episodes on contact)."""
        linear = torch.as_tensor(linear, device=self.device).to(torch.float64).reshape(-1)
        angular = torch.as_tensor(angular, device=self.device).to(torch.float64).reshape(-1)
        if linear.shape != (self.num_robots,) or angular.shape != (self.num_robots,):
            raise ValueError(
                f"linear/angular: expected shape ({self.num_robots},), "
                f"got {tuple(linear.shape)} / {tuple(angular.shape)}"
            )
        if not float(duration) > 0:
            raise ValueError(f"duration: must be > 0 s, got {duration!r}")
        self._poses = unicycle_step(self._poses, linear, angular, float(duration))
        self._clearance_cache = None

    def poses(self) -> torch.Tensor:
        return self._poses.clone()

    def scan(self) -> torch.Tensor:
        if self.scan_kernel == "fused":
            return self._fused_scan()
        return self._scan_rows(self._poses)

    def clearance(self) -> torch.Tensor:
        """Exact planar distance from each LIDAR origin to the nearest obstacle surface, 0 inside one, capped at
        :attr:`clearance_cap`; computed once per pose update (the scan reads it too, see :meth:`_scan_rows`)."""
        if self._clearance_cache is None:
            ox, oy, _, _ = self._lidar_origins(self._poses)
            self._clearance_cache = self._clearance(ox, oy, self._cells(ox, oy))
        return self._clearance_cache.clone()

    def _clearance(self, ox: torch.Tensor, oy: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """The clearance of LIDAR origins ``(ox, oy)`` in culling-grid ``cells``."""
        return _clearance_of(ox, oy, cells, self._near_box_table, self._cylinders, self.clearance_cap)

    def in_contact(self) -> torch.Tensor:
        """Footprint (base box and wheels) touching or overlapping any box or cylinder; touching counts."""
        return self._contact(0.0)

    def _contact(self, margin: float) -> torch.Tensor:
        """In contact with the footprint's rectangles grown by ``margin`` on every side (square corners: a
        conservative stand-in for a distance test within ``margin``; at most MAX_CONTACT_MARGIN)."""
        x, y, yaw = self._poses.unbind(-1)
        ox, oy, _, _ = self._lidar_origins(self._poses)
        c, s = torch.cos(yaw), torch.sin(yaw)
        fp = self._footprint  # [P, 4]: centre x, centre y, half x, half y (base frame)
        contact = torch.zeros(self.num_robots, dtype=torch.bool, device=self.device)
        if self.num_boxes:
            boxes = self._boxes[self._near_candidates[self._cells(ox, oy)]]  # [N, Kb, 6]
            bcx, bcy, bc, bs, bhx, bhy = (v[:, :, None] for v in boxes.unbind(-1))  # [N, Kb, 1]
            # box centre and axes in the robot frame
            dx, dy = bcx - x[:, None, None], bcy - y[:, None, None]
            cr, sr = c[:, None, None], s[:, None, None]
            qx = cr * dx + sr * dy - fp[:, 0]  # [N, Kb, P]: box centre relative to the part's centre
            qy = -sr * dx + cr * dy - fp[:, 1]
            ca = cr * bc + sr * bs  # cos / sin of the box's yaw relative to the robot
            sa = cr * bs - sr * bc
            aca, asa = ca.abs(), sa.abs()
            hx, hy = fp[:, 2] + margin, fp[:, 3] + margin
            # separating-axis test of two rectangles (Gottschalk et al. 1996, OBBTree), touching counts.
            sep = (qx.abs() > hx + bhx * aca + bhy * asa) | (qy.abs() > hy + bhx * asa + bhy * aca)
            sep |= (qx * ca + qy * sa).abs() > hx * aca + hy * asa + bhx
            sep |= (-qx * sa + qy * ca).abs() > hx * asa + hy * aca + bhy
            contact |= (~sep).any(2).any(1)
        if self.num_cylinders:
            cyl = self._cylinders
            dx, dy = cyl[:, 0] - x[:, None], cyl[:, 1] - y[:, None]  # [N, C]
            lx = (c[:, None] * dx + s[:, None] * dy)[..., None] - fp[:, 0]  # [N, C, P]
            ly = (-s[:, None] * dx + c[:, None] * dy)[..., None] - fp[:, 1]
            gap = torch.hypot(
                (lx.abs() - fp[:, 2] - margin).clamp_min(0.0), (ly.abs() - fp[:, 3] - margin).clamp_min(0.0)
            )
            contact |= (gap <= cyl[:, 2, None]).any(2).any(1)
        return contact

    # ------------------------------------------------------------------ internals
    def _lidar_origins(self, poses: torch.Tensor):
        return _lidar_origins(poses, self.lidar_offset)

    def _cells(self, ox: torch.Tensor, oy: torch.Tensor) -> torch.Tensor:
        return _grid_cells(ox, oy, self._grid_origin, self._grid_shape)

    def _fused_scan(self) -> torch.Tensor:
        """``scan_kernel="fused"``: ranges and clearance of the current poses in one compiled call (the clearance is
        cached for :meth:`clearance`, which the env reads this step)."""
        if self._compiled_scan is None:
            self._compiled_scan = _compile_private(_fused_scan_and_clearance)
        ranges, clearance = self._compiled_scan(
            self._poses, self.lidar_offset, self._grid_origin, self._grid_shape, self._ray_candidates,
            self._edge_columns, self._near_box_table, self._cylinders, self._dot_rhs, self.range_min, self.range_max,
            self.clearance_cap,
        )
        if self._clearance_cache is None:
            self._clearance_cache = clearance
        return ranges

    def _scan_rows(self, poses: torch.Tensor) -> torch.Tensor:
        """Ranges ``[n, B]`` for the robots at ``poses`` ``[n, 3]``.

        Every per-(robot, edge) quantity lives in a contiguous ``[n, K]`` block (coefficient-major layout): the
        earlier interleaved ``[n, K, 2]`` / ``[n, K, 3]`` layout made each of these elementwise ops strided and cost
        5-8x more, which dominated the scan at 10 beams (measured, N = 4096). On CPU the robots are first sorted by
        their cell's number of candidate edges (the lists hold their edges first and the padding last), so that every
        chunk is a slice of rows cut to its own longest list: most cells list far fewer edges than the worst one
        (stage 6: 17.7 on average inside the arena, 33 at most), and reading the counts costs nothing there. On a GPU
        that would synchronise, so the GPU path keeps the fixed width and no sort.
        """
        dt = self.ray_dtype
        ox, oy, c, s = self._lidar_origins(poses)
        cells = self._cells(ox, oy)
        n, beams = poses.shape[0], self._cross_rhs.shape[1]
        order = None
        if self.trim_candidate_lists:
            if poses is self._poses and self._clearance_cache is None:  # read below, and by the env this step
                self._clearance_cache = self._clearance(ox, oy, cells)
            counts, order = torch.sort(self._ray_counts[cells], descending=True, stable=True)
            widths = counts.clamp_min(1).tolist()
            cells, ox, oy, c, s = cells[order], ox[order], oy[order], c[order], s[order]
            idx = self._ray_candidates[cells, : widths[0]]  # [n, K]: the longest list is the first
        else:
            idx = self._ray_candidates[cells]
        k = idx.shape[1]
        # [4, n, K] float64: x0, y0, ex, ey. One 1-D index_select per column: 5x faster than advanced indexing or
        # index_select along dim 1 of the [4, S] table (measured, N = 4096).
        flat, cols = idx.reshape(-1), torch.empty(4, n, k, dtype=torch.float64, device=c.device)
        for column, out in zip(self._edge_columns, cols.view(4, -1)):
            torch.index_select(column, 0, flat, out=out)
        # A relative to the LIDAR origin, A and e = B - A rotated into the robot frame, the cross product and the
        # weights in float64 (float32 here costs up to 1e-5 m on long walls, measured); only the [n, K, B] work in
        # ray_dtype. Each line is one pass over [n, K] (fewer than with both endpoints rotated: ~20 % of the scan at
        # 10 beams, measured).
        ax, ay, ex, ey = cols.unbind(0)
        rel_x, rel_y = ax - ox[:, None], ay - oy[:, None]
        # A x B = A x (A + e) = A x e (relative to the origin, any frame): < 0 when the origin is outside: a front face
        a_cross_b = torch.addcmul(rel_x * ey, rel_y, ex, value=-1.0)
        # 1 / range = d x (A - B) / -(A x B) = d x e / (A x B) for a hit: chord = e * inv with inv = 1 / (A x B) on
        # front faces and 0 on back faces and the padding rows.
        inv = a_cross_b.clamp(max=-1e-300).reciprocal_().mul_(a_cross_b < 0)
        cn, sn = c[:, None], s[:, None]
        a_x = torch.addcmul(cn * rel_x, sn, rel_y)
        a_y = torch.addcmul(cn * rel_y, sn, rel_x, value=-1.0)
        e_x = torch.addcmul(cn * ex, sn, ey)
        e_y = torch.addcmul(cn * ey, sn, ex, value=-1.0)
        # [coefficient, quantity, n, K]; quantities chord, A and -B = -(A + e): see _nearest_hits_impl. The writes
        # round to ray_dtype (computed in float64, cast on store).
        stacked = torch.empty(2, 3, n, k, dtype=dt, device=c.device)
        torch.mul(e_x, inv, out=stacked[0, 0])
        torch.mul(e_y, inv, out=stacked[1, 0])
        stacked[0, 1] = a_x
        stacked[1, 1] = a_y
        torch.sub(a_x.neg_(), e_x, out=stacked[0, 2])
        torch.sub(a_y.neg_(), e_y, out=stacked[1, 2])
        chunk = self.chunk_elements
        if chunk is None:  # CPU default, scaled by the intra-op threads that share each chunk
            chunk = CPU_CHUNK_ELEMENTS * max(1, torch.get_num_threads())
        inv_range_min = 1.0 / self.range_min
        if order is not None:
            # Hits nearer than range_min are possible only for a LIDAR within range_min of a surface (every hit
            # point lies on one): chunks free of such robots skip that test (same ranges, a quarter less work).
            # The clearance is exact, and the env reads it this step anyway (cached above).
            near = None  # None: test every chunk
            if poses is self._poses:
                near = (self._clearance_cache[order] < self.range_min + NEAR_TEST_SLACK).tolist()
            best = torch.empty(n, beams, dtype=dt, device=c.device)
            i = 0
            while i < n:
                width = widths[i]
                rows = max(1, chunk // (width * beams))
                test_near = near is None or any(near[i : i + rows])
                best[i : i + rows] = _nearest_hits_impl(
                    stacked[:, :, i : i + rows, :width], self._cross_rhs, inv_range_min if test_near else None
                )
                i += rows
        else:  # fixed shapes: no host synchronisation
            rows = max(1, chunk // max(k * beams, 1))
            best = torch.cat(
                [_nearest_hits_impl(stacked[:, :, i : i + rows], self._cross_rhs, inv_range_min)
                 for i in range(0, n, rows)]
            )
        ranges = best.clamp_(min=0.0).reciprocal_()  # no hit: 1 / 0 = inf
        if self.num_cylinders:
            cyl = self._cylinders
            cx, cy = cyl[:, 0] - ox[:, None], cyl[:, 1] - oy[:, None]  # [n, C] float64
            cr, sr = c[:, None], s[:, None]
            centre = torch.stack([cr * cx + sr * cy, -sr * cx + cr * cy], dim=-1).to(dt)  # robot frame
            along = centre @ self._dot_rhs  # [n, C, B]: d . c
            offset = (centre @ self._cross_rhs).abs_()  # |d x c|: distance of the centre from the beam's line
            radius = cyl[:, 2].to(dt)[None, :, None]
            disc = (radius - offset).mul_(radius + offset)  # (r - h)(r + h): no cancellation near tangency
            entry = along - disc.clamp(min=0.0).sqrt_()
            # a miss (disc < 0) or an entry nearer than range_min (ray starting inside the circle, or the circle
            # within range_min) is pushed beyond range_max.
            bad = disc.neg_().clamp_(min=0.0).add_(torch.rsub(entry, self.range_min).clamp_(min=0.0))
            entry = entry.add_(bad, alpha=HIT_PENALTY)
            ranges = torch.minimum(ranges, entry.amin(1))
        ranges = ranges.clamp_(max=self.range_max)
        if order is None:
            return ranges
        out = torch.empty_like(ranges)
        out[order] = ranges
        return out


def _nearest_hits_impl(
    stacked: torch.Tensor, cross_rhs: torch.Tensor, inv_range_min: float | None
) -> torch.Tensor:
    """Largest 1/range over the candidate edges for every beam: ``[n, B]``, <= 0 where nothing is hit.

    ``stacked`` is ``[2, 3, n, K]`` (coefficient, quantity, robot, edge): ``chord``, ``A`` and ``-B`` with
    ``chord = (A - B) * weight``, so that one matrix product with ``cross_rhs`` (``[2, B]``: ``-sin``, ``cos``)
    gives ``1/range = d x chord``, ``d x A`` and ``B x d`` for every beam ``d``. Only that product, mul/min/clamp
    and adds touch the ``[n, K, B]`` temporaries: comparisons, bool masks and ``torch.where`` cost 4-15x more per
    element on CPU (measured). A hit on a front face needs ``d x A`` and ``B x d`` of the same sign and a positive
    ``1/range`` (then both are >= 0), and ``1/range <= inv_range_min`` (skipped when ``inv_range_min`` is None: the
    caller knows no surface lies within range_min). ``margin = min((d x A)(B x d), inv_range_min - 1/range)`` is
    >= 0 exactly for those; adding ``HIT_PENALTY * min(margin, 0)`` leaves hits unchanged and sends every other
    pair far below zero, so the max over edges is the nearest hit.
    """
    _, _, n, k = stacked.shape
    # one GEMM for all three; the transposed left operand is what BLAS reads without a copy
    products = (stacked.reshape(2, -1).T @ cross_rhs).view(3, n, k, -1)
    inv_range, margin, other_side = products.unbind(0)
    margin = margin.mul_(other_side)
    if inv_range_min is not None:
        margin = torch.minimum(margin, torch.rsub(inv_range, inv_range_min), out=margin)
    margin = margin.clamp_(max=0.0)
    inv_range = inv_range.add_(margin, alpha=HIT_PENALTY)
    if inv_range.shape[-1] >= 64:
        return inv_range.amax(1)
    # few beams: amax over the middle dim of [n, K, B] runs 3x slower than a tree of elementwise maxima (measured)
    k = inv_range.shape[1]
    while k > 1:
        half = (k + 1) // 2  # overlapping halves: max is idempotent
        inv_range = torch.maximum(inv_range[:, :half], inv_range[:, k - half : k])
        k = half
    return inv_range[:, 0]


def _point_box_region_distance(px, py, boxes: torch.Tensor) -> torch.Tensor:
    """Distance from points to boxes as filled regions (0 inside), broadcast like :func:`_point_box_signed_distance`."""
    cx, cy, c, s, hx, hy = boxes.unbind(-1)
    dx, dy = px - cx, py - cy
    qx = ((c * dx + s * dy).abs() - hx).clamp_min(0.0)
    qy = ((-s * dx + c * dy).abs() - hy).clamp_min(0.0)
    return torch.hypot(qx, qy)


def _lidar_origins(poses: torch.Tensor, lidar_offset: tuple[float, float]):
    """LIDAR origins ``(ox, oy)`` of robots at ``poses`` ``[n, 3]`` and the cosine and sine of their yaw."""
    x, y, yaw = poses.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    lx, ly = lidar_offset
    return x + c * lx - s * ly, y + s * lx + c * ly, c, s


def _grid_cells(ox: torch.Tensor, oy: torch.Tensor, origin: tuple[float, float], shape: tuple[int, int]):
    """Culling-grid cell of each point; points outside the grid map to the extra empty cell ``gx * gy``."""
    gx, gy = shape
    fx = torch.floor((ox - origin[0]) / CULL_CELL)
    fy = torch.floor((oy - origin[1]) / CULL_CELL)
    inside = (fx >= 0) & (fx < gx) & (fy >= 0) & (fy < gy)  # also False for NaN
    cell = fx.clamp(0, gx - 1).to(torch.long) * gy + fy.clamp(0, gy - 1).to(torch.long)
    return torch.where(inside, cell, torch.full_like(cell, gx * gy))


def _clearance_of(ox, oy, cells, near_box_table, cylinders, cap: float) -> torch.Tensor:
    """Exact planar distance from the points ``(ox, oy)`` in culling-grid ``cells`` to the nearest of their cell's
    near boxes (``near_box_table`` ``[G + 1, 6, Kb]``) and every cylinder, 0 inside one, capped at ``cap``."""
    # [N, 6, Kb]: one row gather from the per-cell table (advanced indexing of [M, 6] box rows costs 4x more)
    boxes = torch.index_select(near_box_table, 0, cells)
    # signed: negative inside a box (depth), and inside anything the clearance is 0, as in the PyBullet backend
    dist = _point_box_signed_distance(ox[:, None], oy[:, None], boxes.unbind(1)).amin(1)
    if cylinders.shape[0]:
        to_centre = torch.hypot(ox[:, None] - cylinders[:, 0], oy[:, None] - cylinders[:, 1])
        dist = torch.minimum(dist, (to_centre - cylinders[:, 2]).amin(1))
    return dist.clamp(min=0.0, max=cap)


def _compile_private(fn):
    """``torch.compile(fn, dynamic=False)`` of a private copy of ``fn``.

    torch.compile keeps one cache of graphs per code object, shared by every caller: a second simulator with other
    shapes (N, beams, stage) would recompile it with symbolic shapes (stage 6 at 10 beams: 0.57 of the eager scan's
    time instead of 0.44 static, measured), and past 8 graphs (``torch._dynamo.config.recompile_limit``) every call
    silently runs eagerly. A copy with its own code object gives each simulator its own cache and one static graph
    for its fixed shapes (a graph seen before comes from inductor's on-disk cache in a fraction of a second).
    """
    private = types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
    return torch.compile(private, dynamic=False)


def _fused_scan_and_clearance(poses, lidar_offset, grid_origin, grid_shape, ray_candidates, edge_columns,
                              near_box_table, cylinders, dot_rhs, range_min: float, range_max: float,
                              clearance_cap: float):
    """The ``fused`` scan kernel: ranges ``[n, B]`` (``dot_rhs``'s dtype) and clearance ``[n]`` of robots at ``poses``.

    The same geometry as :meth:`TensorSimulator._scan_rows` (front faces of the cell's candidate edges, the
    cylinders' entry roots, rays starting at ``range_min``), written as plain broadcast expressions over
    ``[n, B, K]`` with boolean hit tests, for ``torch.compile`` to fuse into one loop nest: no ``[n, B, K]``
    temporary is stored, which is what the eager path's matrix product and its chunks work around. The beam axis
    comes before the edge axis so that the reduction over edges runs innermost (the other order compiled 3x
    slower on this CPU, measured). Per-edge terms in float64, per-beam terms in the ray dtype, as in the eager path.
    """
    dt = dot_rhs.dtype
    ox, oy, c, s = _lidar_origins(poses, lidar_offset)
    cells = _grid_cells(ox, oy, grid_origin, grid_shape)
    idx = ray_candidates[cells]  # [n, K]: the cell's candidate edges, padded with the never-hit far edge
    ax, ay, ex, ey = (column[idx] for column in edge_columns.unbind(0))
    rel_x, rel_y = ax - ox[:, None], ay - oy[:, None]
    a_cross_b = rel_x * ey - rel_y * ex  # A x B = A x e (relative to the origin): < 0 on a front face
    inv = torch.where(a_cross_b < 0, 1.0 / a_cross_b.clamp(max=-1e-300), 0.0)
    cn, sn = c[:, None], s[:, None]
    a_x, a_y = cn * rel_x + sn * rel_y, cn * rel_y - sn * rel_x  # A and e in the robot frame
    e_x, e_y = cn * ex + sn * ey, cn * ey - sn * ex

    def per_edge(v: torch.Tensor) -> torch.Tensor:  # [n, K] float64 -> [n, 1, K] ray dtype
        return v.to(dt)[:, None, :]

    chord_x, chord_y = per_edge(e_x * inv), per_edge(e_y * inv)
    b_x, b_y = per_edge(a_x + e_x), per_edge(a_y + e_y)
    a_x, a_y = per_edge(a_x), per_edge(a_y)
    d_x, d_y = dot_rhs[0][:, None], dot_rhs[1][:, None]  # [B, 1]: the beams' directions (cos, sin)
    inv_range = d_x * chord_y - d_y * chord_x  # d x chord = 1 / range for a hit
    hit = (d_x * a_y - d_y * a_x >= 0) & (b_x * d_y - b_y * d_x >= 0) & (inv_range > 0)
    hit &= inv_range <= 1.0 / range_min
    ranges = torch.where(hit, inv_range, 0.0).amax(2).reciprocal()  # no hit: 1 / 0 = inf
    if cylinders.shape[0]:
        rel_cx, rel_cy = cylinders[:, 0] - ox[:, None], cylinders[:, 1] - oy[:, None]  # [n, C] float64
        centre_x = per_edge(cn * rel_cx + sn * rel_cy)  # robot frame, [n, 1, C]
        centre_y = per_edge(cn * rel_cy - sn * rel_cx)
        along = d_x * centre_x + d_y * centre_y  # d . c
        offset = (d_x * centre_y - d_y * centre_x).abs()  # |d x c|: the centre's distance from the beam's line
        radius = cylinders[:, 2].to(dt)
        disc = (radius - offset) * (radius + offset)  # (r - h)(r + h): no cancellation near tangency
        entry = along - disc.clamp(min=0.0).sqrt()
        entry = torch.where((disc >= 0) & (entry >= range_min), entry, float("inf"))
        ranges = torch.minimum(ranges, entry.amin(2))
    clearance = _clearance_of(ox, oy, cells, near_box_table, cylinders, clearance_cap)
    return ranges.clamp(max=range_max), clearance
