"""A batched, analytic simulator backend: N TurtleBot3 Burgers as torch tensors, on CPU or GPU.

Every obstacle of the six stages is a vertical prism spanning the scan plane (walls and boxes of any yaw, and
cylinders), so the LIDAR, the clearance and the contact test have exact planar answers. This backend computes them
with tensor algebra instead of a physics engine:

- **Motion**: the exact unicycle integration :func:`tb3nav.envs.geometry.unicycle_step` on float64 poses, the
  same function PyBullet's ``kinematic`` mode calls, so the two backends agree to rounding.
- **LIDAR**: every box is packed at init into its four edges, oriented counter-clockwise, in one ``[S, 4]`` tensor;
  cylinders into one ``[C, 3]`` tensor. A beam ``d`` from the LIDAR origin hits edge ``A -> B`` (both relative to
  the origin) iff ``d x A >= 0`` and ``d x B <= 0``, at range ``t = (A x B) / (d x (B - A))``. With the beam
  directions fixed in the robot frame, every cross product of every (robot, edge, beam) comes out of one
  ``[3 n K, 2] @ [2, B]`` matrix product per chunk of robots (its operand built as contiguous coefficient-major
  blocks), and the hit test is folded into adds and clamps (see :func:`_nearest_hits`); the test that a hit
  lies beyond ``range_min`` runs only for chunks holding a robot within ``range_min`` of a surface (from the exact
  clearance, computed once per pose update and shared with :meth:`TensorSimulator.clearance`). Only *front* faces
  are kept (``A x B < 0``: the origin lies outside the face's line), which halves the work and gives the rule that
  a ray whose start point lies inside an obstacle does not see that obstacle. Rays start at ``range_min`` as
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
- **Clearance**: exact planar distance from the LIDAR origin to the nearest box or cylinder surface
  (:func:`tb3nav.envs.geometry.clearance`), 0 when the origin is inside an obstacle, capped at
  :attr:`clearance_cap` = 0.5 m.
- **Contact**: the Burger's collision footprint (:func:`tb3nav.envs.geometry.footprint_rectangles`: the base box
  and the two wheels) against every box by the separating-axis test and every cylinder by the rectangle-circle
  distance; touching counts.

**Stage 6's free-standing walls are static in this backend**: the robot cannot push them, they stay at their
initial poses (``inner_wall_big2`` in its resting pose, spanning the scan plane), and ``set_poses`` has nothing to
restore. Stage 3's rotating wall is also taken at its initial yaw (its rotation is off by default in the data).
"""

from __future__ import annotations

import math

import torch

from tb3nav.envs import geometry
from tb3nav.envs.simulator import NavSimulator
from tb3nav.envs.stages import Stage

__all__ = ["TensorSimulator"]

#: side of the culling grid's square cells (m); 0.25 m keeps the candidate lists short without many cells.
CULL_CELL = 0.25
#: a box edge stands for a point far away: padding for the fixed-size candidate lists, never hit, never near.
_FAR = 1.0e6
#: the largest footprint growth ``_contact`` supports (the near-box lists are built for it).
MAX_CONTACT_MARGIN = 0.01
#: default ray-casting chunk (elements of one float32 temporary): per intra-op thread on CPU, so that the
#: temporaries stay in cache; a GPU wants few, big launches.
CPU_CHUNK_ELEMENTS = 1 << 17
GPU_CHUNK_ELEMENTS = 1 << 27
#: scale that turns a failed hit condition (a negative margin, metres or 1/metres) into a huge negative 1/range;
#: a miss passing within about 1e-10 m of an edge's end can read as a hit: far below float32 resolution.
HIT_PENALTY = 1.0e12
#: a robot whose clearance exceeds range_min by this much cannot see a surface nearer than range_min (float32
#: ranges round by ~1e-7 m), so its scan skips that test.
NEAR_TEST_SLACK = 1.0e-4


def _pad_lists(flags: torch.Tensor, pad_index: int) -> torch.Tensor:
    """Rows of a ``[G, M]`` bool table as index lists ``[G, K]`` (K = the longest row), padded with ``pad_index``."""
    width = max(int(flags.sum(1).max().item()) if flags.numel() else 0, 1)
    order = torch.argsort((~flags).to(torch.int8), dim=1, stable=True)[:, :width]
    keep = torch.gather(flags, 1, order)
    return torch.where(keep, order, torch.full_like(order, pad_index))


def _grid_cells(ox: torch.Tensor, oy: torch.Tensor, origin: tuple[float, float], shape: tuple[int, int]):
    """Culling-grid cell of each point; points outside the grid map to the extra empty cell ``gx * gy``."""
    gx, gy = shape
    fx = torch.floor((ox - origin[0]) / CULL_CELL)
    fy = torch.floor((oy - origin[1]) / CULL_CELL)
    inside = (fx >= 0) & (fx < gx) & (fy >= 0) & (fy < gy)  # also False for NaN
    cell = fx.clamp(0, gx - 1).to(torch.long) * gy + fy.clamp(0, gy - 1).to(torch.long)
    return torch.where(inside, cell, torch.full_like(cell, gx * gy))


def _check_arguments(stage, num_robots, beam_angles, ray_dtype, chunk_elements, device) -> torch.device:
    """``ValueError`` naming the argument for a bad one; returns the device."""
    if not isinstance(stage, Stage):
        raise ValueError(f"stage: expected a tb3nav.envs.stages.Stage (load_stage(name)), got {type(stage).__name__}")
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
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device: {device!r} is not a torch device ('cpu', 'cuda', 'cuda:0', ...)") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device} requested but CUDA is not available; use 'cpu'")
    return device


class TensorSimulator(NavSimulator):
    """N Burgers in N copies of one stage, simulated with analytic geometry on torch tensors.

    Implements :class:`tb3nav.envs.simulator.NavSimulator` (see its conventions). Kinematic only: poses follow the
    exact unicycle and pass through obstacles; the env reads :meth:`clearance` / :meth:`in_contact` to end an
    episode. **Stage 6's free-standing walls are static here** (they cannot be pushed and stay at their initial
    poses). See the module docstring for the algorithms.

    Args:
        stage: the stage every copy holds (:func:`tb3nav.envs.stages.load_stage`).
        num_robots: N >= 1.
        beam_angles: ``[B]`` angles (rad, relative to the heading, counter-clockwise) that :meth:`scan` casts.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"`` or a :class:`torch.device`; every tensor lives there.
        ray_dtype: ``torch.float32`` (default, fast; ranges within a few 1e-7 m of float64 on the stages'
            scale) or ``torch.float64``. Poses are always float64. :meth:`scan` returns this dtype.
        chunk_elements: upper bound on the size of one ray-casting temporary (robots x candidate edges x beams);
            robots are processed in chunks of that size. Default: ``CPU_CHUNK_ELEMENTS`` per intra-op thread on CPU,
            ``GPU_CHUNK_ELEMENTS`` elsewhere.

    Example:
        >>> from tb3nav.envs.stages import load_stage
        >>> from tb3nav.envs.simulator import beam_angles
        >>> sim = TensorSimulator(load_stage("4"), 4096, beam_angles(10)[0])  # all at the stage's start pose
        >>> sim.advance(torch.full((4096,), 0.2), torch.linspace(-2.8, 2.8, 4096), 0.15)
        >>> ranges, clearance = sim.scan(), sim.clearance()  # [4096, 10] float32, [4096] float64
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
    ):
        device = _check_arguments(stage, num_robots, beam_angles, ray_dtype, chunk_elements, device)
        super().__init__(stage, num_robots, beam_angles, device=device)
        self.ray_dtype = ray_dtype
        if chunk_elements is None and device.type != "cpu":
            chunk_elements = GPU_CHUNK_ELEMENTS
        self.chunk_elements = chunk_elements  # None: CPU_CHUNK_ELEMENTS per intra-op thread, decided per call
        #: sort robots by their candidate count and cut each chunk's lists to its longest (see _scan_rows): free on a
        #: CPU, a host synchronisation on a GPU, so on by default only on CPU (same results either way).
        self.trim_candidate_lists = device.type == "cpu"
        f = self.facts
        self.range_min = float(f.lidar_range_min)
        self.range_max = float(f.lidar_range_max)
        self.clearance_cap = 0.5
        self.footprint_radius = geometry.footprint_radius(f)
        boxes = tuple(b for b in stage.boxes if geometry.spans_height(b, f.lidar_mount[2]))
        cylinders = tuple(c for c in stage.cylinders if geometry.spans_height(c, f.lidar_mount[2]))
        box_rows, edges = geometry.box_rows(boxes), geometry.box_edges(boxes)
        cyl = geometry.cylinder_rows(cylinders)
        self.num_boxes, self.num_edges, self.num_cylinders = box_rows.shape[0], edges.shape[0], cyl.shape[0]
        self._build_candidate_lists(box_rows, edges, cyl)
        self._build_tables(box_rows, edges, cyl)
        self._poses = torch.zeros(self.num_robots, 3, dtype=torch.float64, device=self.device)
        self._clearance_cache: torch.Tensor | None = None  # clearance() of the current poses
        start = torch.tensor(stage.start_pose, dtype=torch.float64).expand(self.num_robots, 3)
        self.set_poses(torch.arange(self.num_robots), start)

    # ------------------------------------------------------------------ construction
    def _grid_centres(self, edges: torch.Tensor, cyl: torch.Tensor) -> torch.Tensor:
        """Lay the culling grid over every obstacle's extent plus range_max (outside it no edge is within
        range_max); returns the ``[G, 2]`` cell centres."""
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
        ix, iy = torch.meshgrid(torch.arange(gx, dtype=torch.float64), torch.arange(gy, dtype=torch.float64),
                                indexing="ij")
        return torch.stack([self._grid_origin[0] + (ix.reshape(-1) + 0.5) * CULL_CELL,
                            self._grid_origin[1] + (iy.reshape(-1) + 0.5) * CULL_CELL], dim=-1)

    def _build_candidate_lists(self, box_rows: torch.Tensor, edges: torch.Tensor, cyl: torch.Tensor) -> None:
        """Per culling cell, the edges that can be a front face within range_max of some point of the cell, and the
        boxes within reach of the footprint or of the clearance cap (both conservative); plus one empty cell for
        every point outside the grid."""
        centres = self._grid_centres(edges, cyl)
        half_diag = CULL_CELL * math.sqrt(0.5) + 1e-6
        slack = 1e-6
        signs = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=torch.float64)
        cell_corners = centres[:, None, :] + (CULL_CELL / 2 + slack) * signs  # [G, 4, 2]
        a, e = edges[:, 0:2], edges[:, 2:4] - edges[:, 0:2]
        rel = cell_corners[:, :, None, :] - a  # [G, 4, S, 2]
        outer = rel[..., 0] * e[:, 1] - rel[..., 1] * e[:, 0]  # > 0: corner on the outer side of the edge's line
        edge_dist = geometry.point_segment_distance(centres, edges)  # [G, S]
        ray_flags = (outer.amax(1) > -slack) & (edge_dist <= self.range_max + half_diag)
        # the box holding the nearest surface within the cap, and any box the footprint can touch, are within reach
        # of the whole cell (distance to the box as a region: 0 inside)
        box_dist = geometry.point_box_signed_distance(centres[:, None, 0], centres[:, None, 1], box_rows[None])
        contact_reach = self.footprint_radius + MAX_CONTACT_MARGIN * math.sqrt(2.0)
        near_box_flags = box_dist.clamp_min(0.0) <= max(self.clearance_cap, contact_reach) + half_diag
        outside = torch.zeros(1, ray_flags.shape[1], dtype=torch.bool)
        ray_flags = torch.cat([ray_flags, outside])
        near_box_flags = torch.cat([near_box_flags, torch.zeros(1, near_box_flags.shape[1], dtype=torch.bool)])
        self._ray_candidates = _pad_lists(ray_flags, self.num_edges).to(self.device)  # [G + 1, Ke] (+ pad)
        self._ray_counts = ray_flags.sum(1).to(self.device)  # [G + 1] edges listed per cell (the rest is padding)
        self._near_candidates = _pad_lists(near_box_flags, self.num_boxes).to(self.device)  # [G + 1, Kb] (+ pad)

    def _build_tables(self, box_rows: torch.Tensor, edges: torch.Tensor, cyl: torch.Tensor) -> None:
        """The device tables the step reads: edge columns, box rows and each cell's near boxes (a far padding row
        each), cylinders, the footprint and the beam directions."""
        dev = self.device
        pad_edge = torch.tensor([[_FAR, _FAR, _FAR, _FAR]], dtype=torch.float64)  # A x B = 0: never a front face
        pad_box = torch.tensor([[_FAR, _FAR, 1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        # [4, S + 1] rows x0, y0 (endpoint A) and ex, ey (B - A): gathers from it give contiguous [4, n, K] blocks.
        padded = torch.cat([edges, pad_edge])
        self._edge_columns = torch.cat([padded[:, 0:2], padded[:, 2:4] - padded[:, 0:2]], dim=1).T.contiguous().to(dev)
        self._boxes = torch.cat([box_rows, pad_box]).to(dev)
        # [G + 1, 6, Kb]: each cell's near boxes, column-major, for the clearance's one row gather per robot
        self._near_box_table = self._boxes[self._near_candidates].transpose(1, 2).contiguous()
        self._cylinders = cyl.to(dev)
        self._footprint = geometry.footprint_rectangles(self.facts).to(dev)
        # beam directions in the robot frame as the right-hand side of the cross products: [2, B] (-sin, cos)
        # so that [ax, ay] @ it = d x a; and (cos, sin) for the dot products of the cylinder test.
        ang = self.beam_angles
        self._cross_rhs = torch.stack([-torch.sin(ang), torch.cos(ang)]).to(self.ray_dtype)
        self._dot_rhs = torch.stack([torch.cos(ang), torch.sin(ang)]).to(self.ray_dtype)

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
        self._poses = geometry.unicycle_step(self._poses, linear, angular, float(duration))
        self._clearance_cache = None

    def poses(self) -> torch.Tensor:
        return self._poses.clone()

    def checkpoint_state(self) -> dict:
        return {"poses": self._poses.clone()}  # nothing else moves here

    def load_checkpoint_state(self, state: dict) -> None:
        self._poses = self._checked_state_poses(state)
        self._clearance_cache = None

    def scan(self) -> torch.Tensor:
        return self._scan_rows(self._poses)

    def clearance(self) -> torch.Tensor:
        """Exact planar distance from each LIDAR origin to the nearest obstacle surface, 0 inside one, capped at
        :attr:`clearance_cap`; computed once per pose update (the scan reads it too, see :meth:`_scan_rows`)."""
        if self._clearance_cache is None:
            ox, oy, _, _ = geometry.lidar_origins(self._poses, self.facts)
            self._clearance_cache = self._clearance(ox, oy, self._cells(ox, oy))
        return self._clearance_cache.clone()

    def _clearance(self, ox: torch.Tensor, oy: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """The clearance of LIDAR origins ``(ox, oy)`` in culling-grid ``cells``: their cell's near boxes (one row
        gather from the per-cell table) and every cylinder."""
        near_boxes = torch.index_select(self._near_box_table, 0, cells).unbind(1)  # 6 x [n, Kb]
        return geometry.clearance(ox, oy, [near_boxes], self._cylinders, self.clearance_cap)

    def in_contact(self) -> torch.Tensor:
        """Footprint (base box and wheels) touching or overlapping any box or cylinder; touching counts."""
        return self._contact(0.0)

    def _contact(self, margin: float) -> torch.Tensor:
        """In contact with the footprint's rectangles grown by ``margin`` on every side (square corners: a
        conservative stand-in for a distance test within ``margin``; at most MAX_CONTACT_MARGIN)."""
        x, y, yaw = self._poses.unbind(-1)
        ox, oy, c, s = geometry.lidar_origins(self._poses, self.facts)
        contact = torch.zeros(self.num_robots, dtype=torch.bool, device=self.device)
        if self.num_boxes:
            contact |= self._boxes_touch(x, y, c, s, self._boxes[self._near_candidates[self._cells(ox, oy)]], margin)
        if self.num_cylinders:
            fp, cyl = self._footprint, self._cylinders
            dx, dy = cyl[:, 0] - x[:, None], cyl[:, 1] - y[:, None]  # [N, C]
            lx = (c[:, None] * dx + s[:, None] * dy)[..., None] - fp[:, 0]  # [N, C, P]
            ly = (-s[:, None] * dx + c[:, None] * dy)[..., None] - fp[:, 1]
            gap = torch.hypot(
                (lx.abs() - fp[:, 2] - margin).clamp_min(0.0), (ly.abs() - fp[:, 3] - margin).clamp_min(0.0)
            )
            contact |= (gap <= cyl[:, 2, None]).any(2).any(1)
        return contact

    def _boxes_touch(self, x, y, c, s, boxes: torch.Tensor, margin: float) -> torch.Tensor:
        """``[N]`` whether any footprint rectangle (grown by ``margin``) overlaps any of each robot's ``boxes``
        ``[N, Kb, 6]``: the separating-axis test of two rectangles (Gottschalk et al. 1996, OBBTree)."""
        fp = self._footprint  # [P, 4]: centre x, centre y, half x, half y (base frame)
        bcx, bcy, bc, bs, bhx, bhy = (v[:, :, None] for v in boxes.unbind(-1))  # [N, Kb, 1]
        dx, dy = bcx - x[:, None, None], bcy - y[:, None, None]
        cr, sr = c[:, None, None], s[:, None, None]
        qx = cr * dx + sr * dy - fp[:, 0]  # [N, Kb, P]: box centre relative to the part's centre, robot frame
        qy = -sr * dx + cr * dy - fp[:, 1]
        ca = cr * bc + sr * bs  # cos / sin of the box's yaw relative to the robot
        sa = cr * bs - sr * bc
        aca, asa = ca.abs(), sa.abs()
        hx, hy = fp[:, 2] + margin, fp[:, 3] + margin
        sep = (qx.abs() > hx + bhx * aca + bhy * asa) | (qy.abs() > hy + bhx * asa + bhy * aca)
        sep |= (qx * ca + qy * sa).abs() > hx * aca + hy * asa + bhx
        sep |= (-qx * sa + qy * ca).abs() > hx * asa + hy * aca + bhy
        return (~sep).any(2).any(1)

    # ------------------------------------------------------------------ the LIDAR
    def _cells(self, ox: torch.Tensor, oy: torch.Tensor) -> torch.Tensor:
        return _grid_cells(ox, oy, self._grid_origin, self._grid_shape)

    def _scan_rows(self, poses: torch.Tensor) -> torch.Tensor:
        """Ranges ``[n, B]`` for the robots at ``poses`` ``[n, 3]``: the nearest front-face hit among each robot's
        candidate edges, then the cylinders, clamped to range_max.

        On CPU the robots are first sorted by their cell's number of candidate edges (the lists hold their edges
        first and the padding last), so that every chunk is a slice of rows cut to its own longest list: most cells
        list far fewer edges than the worst one, and reading the counts costs nothing there. On a GPU that would
        synchronise, so the GPU path keeps the fixed width and no sort.
        """
        ox, oy, c, s = geometry.lidar_origins(poses, self.facts)
        cells = self._cells(ox, oy)
        order, widths, near = None, None, None
        if self.trim_candidate_lists:
            if poses is self._poses and self._clearance_cache is None:  # read below, and by the env this step
                self._clearance_cache = self._clearance(ox, oy, cells)
            counts, order = torch.sort(self._ray_counts[cells], descending=True, stable=True)
            widths = counts.clamp_min(1).tolist()
            cells, ox, oy, c, s = cells[order], ox[order], oy[order], c[order], s[order]
            idx = self._ray_candidates[cells, : widths[0]]  # [n, K]: the longest list is the first
            if poses is self._poses:
                # Hits nearer than range_min are possible only for a LIDAR within range_min of a surface (every hit
                # point lies on one): chunks free of such robots skip that test (same ranges, less work).
                near = (self._clearance_cache[order] < self.range_min + NEAR_TEST_SLACK).tolist()
        else:
            idx = self._ray_candidates[cells]
        stacked = self._edge_terms(ox, oy, c, s, idx)
        best = self._edge_hits(stacked, widths, near)
        ranges = best.clamp_(min=0.0).reciprocal_()  # no hit: 1 / 0 = inf
        if self.num_cylinders:
            ranges = torch.minimum(ranges, self._cylinder_hits(ox, oy, c, s))
        ranges = ranges.clamp_(max=self.range_max)
        if order is None:
            return ranges
        out = torch.empty_like(ranges)
        out[order] = ranges
        return out

    def _edge_terms(self, ox, oy, c, s, idx: torch.Tensor) -> torch.Tensor:
        """``[2, 3, n, K]`` (coefficient, quantity, robot, edge) in ray_dtype: the chord, ``A`` and ``-B`` of every
        candidate edge in the robot frame, as :func:`_nearest_hits` reads them.

        Every per-(robot, edge) quantity lives in a contiguous ``[n, K]`` block (coefficient-major layout): strided
        interleaved layouts make each elementwise op several times slower. A relative to the LIDAR origin, the
        rotation, the cross product and the weights run in float64 (float32 here loses up to 1e-5 m on long
        walls); only the ``[n, K, B]`` work runs in ray_dtype."""
        n, k = idx.shape
        flat, cols = idx.reshape(-1), torch.empty(4, n, k, dtype=torch.float64, device=c.device)
        for column, out in zip(self._edge_columns, cols.view(4, -1)):  # one 1-D gather per column: contiguous
            torch.index_select(column, 0, flat, out=out)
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
        stacked = torch.empty(2, 3, n, k, dtype=self.ray_dtype, device=c.device)  # writes round to ray_dtype
        torch.mul(e_x, inv, out=stacked[0, 0])
        torch.mul(e_y, inv, out=stacked[1, 0])
        stacked[0, 1] = a_x
        stacked[1, 1] = a_y
        torch.sub(a_x.neg_(), e_x, out=stacked[0, 2])
        torch.sub(a_y.neg_(), e_y, out=stacked[1, 2])
        return stacked

    def _edge_hits(self, stacked: torch.Tensor, widths: list[int] | None, near: list[bool] | None) -> torch.Tensor:
        """Largest 1/range over each robot's edges ``[n, B]``, in chunks of robots that bound the temporaries.
        ``widths``: each (sorted) robot's list length, or None for the fixed width; ``near``: per robot, whether
        the range_min test is needed (None: test every chunk)."""
        n, k, beams = stacked.shape[2], stacked.shape[3], self._cross_rhs.shape[1]
        chunk = self.chunk_elements
        if chunk is None:  # CPU default, scaled by the intra-op threads that share each chunk
            chunk = CPU_CHUNK_ELEMENTS * max(1, torch.get_num_threads())
        inv_range_min = 1.0 / self.range_min
        if widths is None:  # fixed shapes: no host synchronisation
            rows = max(1, chunk // max(k * beams, 1))
            return torch.cat([_nearest_hits(stacked[:, :, i : i + rows], self._cross_rhs, inv_range_min)
                              for i in range(0, n, rows)])
        best = torch.empty(n, beams, dtype=stacked.dtype, device=stacked.device)
        i = 0
        while i < n:
            width = widths[i]
            rows = max(1, chunk // (width * beams))
            test_near = near is None or any(near[i : i + rows])
            best[i : i + rows] = _nearest_hits(
                stacked[:, :, i : i + rows, :width], self._cross_rhs, inv_range_min if test_near else None
            )
            i += rows
        return best

    def _cylinder_hits(self, ox, oy, c, s) -> torch.Tensor:
        """``[n, B]`` range of each beam's entry into the nearest cylinder, beyond range_max for a miss or an entry
        nearer than range_min (a ray starting inside the circle, or the circle within range_min)."""
        dt, cyl = self.ray_dtype, self._cylinders
        cx, cy = cyl[:, 0] - ox[:, None], cyl[:, 1] - oy[:, None]  # [n, C] float64
        cr, sr = c[:, None], s[:, None]
        centre = torch.stack([cr * cx + sr * cy, -sr * cx + cr * cy], dim=-1).to(dt)  # robot frame
        along = centre @ self._dot_rhs  # [n, C, B]: d . c
        offset = (centre @ self._cross_rhs).abs_()  # |d x c|: distance of the centre from the beam's line
        radius = cyl[:, 2].to(dt)[None, :, None]
        disc = (radius - offset).mul_(radius + offset)  # (r - h)(r + h): no cancellation near tangency
        entry = along - disc.clamp(min=0.0).sqrt_()
        bad = disc.neg_().clamp_(min=0.0).add_(torch.rsub(entry, self.range_min).clamp_(min=0.0))
        return entry.add_(bad, alpha=HIT_PENALTY).amin(1)


def _nearest_hits(stacked: torch.Tensor, cross_rhs: torch.Tensor, inv_range_min: float | None) -> torch.Tensor:
    """Largest 1/range over the candidate edges for every beam: ``[n, B]``, <= 0 where nothing is hit.

    ``stacked`` is ``[2, 3, n, K]`` (coefficient, quantity, robot, edge): ``chord``, ``A`` and ``-B`` with
    ``chord = (A - B) * weight``, so that one matrix product with ``cross_rhs`` (``[2, B]``: ``-sin``, ``cos``)
    gives ``1/range = d x chord``, ``d x A`` and ``B x d`` for every beam ``d``. Only that product, mul/min/clamp
    and adds touch the ``[n, K, B]`` temporaries: comparisons, bool masks and ``torch.where`` cost several times
    more per element on CPU. A hit on a front face needs ``d x A`` and ``B x d`` of the same sign and a positive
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
    # few beams: a reduction over the middle dim of [n, K, B] is slower than a tree of elementwise maxima
    k = inv_range.shape[1]
    while k > 1:
        half = (k + 1) // 2  # overlapping halves: max is idempotent
        inv_range = torch.maximum(inv_range[:, :half], inv_range[:, k - half : k])
        k = half
    return inv_range[:, 0]
