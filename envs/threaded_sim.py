"""PyBullet robots sharded over threads of this process: one PyBullet world per thread, run without the GIL.

pybullet's own calls hold the GIL for the whole of ``stepSimulation`` and ``rayTestBatch``, so two worlds in two
Python threads used to take turns. Through Bullet's C API (:mod:`tb3nav.envs.bullet_capi`) both calls release it,
so :class:`ThreadedSimulator` gives each of ``threads`` threads its own
:class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator` (its own ``DIRECT`` client, a contiguous slice of the robots,
serial ray casts) and runs their physics sub-steps and LIDAR casts side by side, on as many cores. Unlike
:class:`~tb3nav.envs.sharded_sim.ShardedSimulator` (worker processes) nothing is copied between processes and no
interpreter starts per worker. What still takes the GIL are the per-robot pybullet calls around the physics (motor
targets, base poses: microseconds each) and the numpy work around the rays. Measured on the 2-core VM (N = 32, stage
4, results/bench_env_history/): 1.3-1.7x one world's robot-steps/s in ``dynamic`` mode, about 1x kinematic at 360
beams (one world already casts on two ray threads) and 0.6x at 10 beams (the hand-off costs more than the work).

:meth:`ThreadedSimulator.advance` moves every shard's robots and casts their scan in the same thread (the env reads
the scan right after), so a step costs one round of thread hand-offs. Every robot is independent and each world's
physics is deterministic with sorted contact pairs, so the results are those of one :class:`PyBulletSimulator` of all N
robots (tested: kinematic bit for bit, dynamic within 1e-8 m).

Example:
    >>> from tb3nav.envs.stages import load_stage
    >>> from tb3nav.envs.simulator import beam_angles
    >>> sim = ThreadedSimulator(load_stage("4"), 32, beam_angles(360)[0], threads=2, motion="dynamic")
    >>> sim.advance(torch.full((32,), 0.2), torch.zeros(32), 0.15)
    >>> sim.scan().shape
    torch.Size([32, 360])
    >>> sim.close()
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import torch

from tb3nav.envs.pybullet_sim import PyBulletSimulator
from tb3nav.envs.bullet_capi import capi_unavailable_reason
from tb3nav.envs.sharded_sim import check_split, shard_bounds, split_by_shard
from tb3nav.envs.simulator import NavSimulator
from tb3nav.envs.stages import Stage

__all__ = ["ThreadedSimulator"]


class ThreadedSimulator(NavSimulator):
    """N PyBullet robots in ``threads`` worlds stepped by as many threads; the interface and results of one
    :class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator` of all N.

    Args:
        stage: the stage every copy holds.
        num_robots: N >= threads.
        beam_angles: ``[B]`` angles (rad, relative to the heading) of the rays :meth:`scan` casts.
        threads: worlds and threads, >= 1 (each world casts its rays serially: ``ray_threads`` is 1 there).
        motion, physics_dt: as for :class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator`.

    Needs Bullet's C API (``ray_api="c"``): without it the threads would only take turns, so a ``ValueError`` says so.
    """

    def __init__(self, stage: Stage, num_robots: int, beam_angles: torch.Tensor, *, threads: int = 2,
                 motion: str = "kinematic", physics_dt: float = 1.0 / 60.0, device: str | torch.device = "cpu"):
        self._shards: list[PyBulletSimulator] = []
        self._pool = None
        check_split("env.sim_threads", "threads", threads, num_robots, device)
        reason = capi_unavailable_reason()
        if reason is not None:
            raise ValueError(f"env.sim_threads: threads run side by side only through Bullet's C API, which releases "
                             f"the GIL ({reason}); use env.sim_threads=1")
        super().__init__(stage, num_robots, beam_angles, device="cpu")
        self.threads = threads
        self.motion = motion
        self.bounds = shard_bounds(num_robots, threads)
        try:
            for start, stop in self.bounds:
                self._shards.append(PyBulletSimulator(stage, stop - start, self.beam_angles, motion=motion,
                                                      physics_dt=physics_dt, ray_threads=1, ray_api="c"))
        except Exception:
            self.close()
            raise
        self.clearance_cap = self._shards[0].clearance_cap
        self.ray_api = "c"  # what every world's rays go through (PyBulletSimulator.ray_api)
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="tb3nav-world")
        self._scan: torch.Tensor | None = None  # the scan of the current poses, cast by advance()'s threads

    def _in_threads(self, work) -> list:
        """``work(shard, start, stop)`` for every shard, each in its own thread; the results in shard order (the
        first exception, if any, raised here)."""
        futures = [self._pool.submit(work, shard, start, stop)
                   for shard, (start, stop) in zip(self._shards, self.bounds)]
        return [f.result() for f in futures]

    # ------------------------------------------------------------------ NavSimulator
    def set_poses(self, ids: torch.Tensor, poses: torch.Tensor) -> None:
        ids, poses = self._checked_poses(ids, poses)
        for shard, local_ids, shard_poses in split_by_shard(ids, poses, self.bounds):
            self._shards[shard].set_poses(local_ids, shard_poses)
            self._scan = None

    def advance(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
        linear, angular = self._checked_velocities(linear, angular, duration)

        def move_and_scan(shard: PyBulletSimulator, start: int, stop: int) -> torch.Tensor:
            shard.advance(linear[start:stop], angular[start:stop], duration)
            return shard.scan()  # the env reads it next: cast it in this thread too

        self._scan = torch.cat(self._in_threads(move_and_scan))

    def poses(self) -> torch.Tensor:
        return torch.cat([shard.poses() for shard in self._shards])

    def scan(self) -> torch.Tensor:
        if self._scan is None:
            self._scan = torch.cat(self._in_threads(lambda shard, start, stop: shard.scan()))
        return self._scan.clone()

    def clearance(self) -> torch.Tensor:
        return torch.cat([shard.clearance() for shard in self._shards])

    def in_contact(self) -> torch.Tensor:
        return torch.cat([shard.in_contact() for shard in self._shards])

    def close(self) -> None:
        pool, self._pool = getattr(self, "_pool", None), None
        if pool is not None:
            pool.shutdown(wait=True)
        for shard in getattr(self, "_shards", []):
            shard.close()
        self._shards = []
