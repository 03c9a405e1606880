"""PyBullet robots sharded over worker processes, behind the one-process simulator interface.

pybullet holds the GIL for the whole of ``rayTestBatch`` and ``stepSimulation``, so a second core needs a second
process (shared/notes/performance.md: a second process gives 1.7-2.0x, a thread nothing). TorchRL's ``ParallelEnv``
(:mod:`tb3nav.envs.parallel`) puts whole envs in the workers and pays for it with a copy of every tensordict through
shared memory and its generic bookkeeping in the parent on every step. This module splits one level lower: the
env stays one :class:`~tb3nav.envs.nav_env.TurtleBot3NavEnv` in the parent (goals, rewards, noise, resets, seeding:
unchanged and in one place), and only its simulator is split. Each worker process owns a
:class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator` of a contiguous slice of the robots (its own ``DIRECT``
client, serial ray casts) and reads and writes its rows of shared-memory tensors; a command is one short message
over a pipe each way.

:meth:`ShardedSimulator.advance` only starts the work: every worker moves its robots and then casts their scan and
computes their clearance right away, since the env reads both after every step; :meth:`poses`, :meth:`scan` and
:meth:`clearance` wait for it. The parent blocks on the pipes while it waits (no polling), so the workers get both
cores. Every robot is independent, so the results are those of one :class:`PyBulletSimulator` of all N robots
(tested: kinematic bit for bit; dynamic within 1e-8 m, since PyBullet's contact pairs are sorted there and each
copy's physics does not depend on the others).

Example:
    >>> from tb3nav.envs.stages import load_stage
    >>> from tb3nav.envs.simulator import beam_angles
    >>> sim = ShardedSimulator(load_stage("4"), 32, beam_angles(360)[0], processes=2)
    >>> sim.advance(torch.full((32,), 0.2), torch.zeros(32), 0.15)
    >>> sim.scan().shape
    torch.Size([32, 360])
    >>> sim.close()
"""

from __future__ import annotations

import traceback

import torch
import torch.multiprocessing as mp

from tb3nav.envs.simulator import NavSimulator
from tb3nav.envs.stages import Stage

__all__ = ["ShardedSimulator", "shard_bounds", "split_by_shard", "check_split"]

#: seconds to wait for a worker's reply before calling it dead (building a world of 64 robots takes ~2 s).
REPLY_TIMEOUT = 120.0


def shard_bounds(num_robots: int, processes: int) -> list[tuple[int, int]]:
    """Contiguous ``[start, stop)`` robot ranges of ``processes`` shards, sizes differing by at most one."""
    base, extra = divmod(num_robots, processes)
    bounds, start = [], 0
    for i in range(processes):
        stop = start + base + (1 if i < extra else 0)
        bounds.append((start, stop))
        start = stop
    return bounds


def split_by_shard(ids: torch.Tensor, rows: torch.Tensor, bounds: list[tuple[int, int]]):
    """``(shard, local ids, rows)`` for every shard of ``bounds`` holding some of the robots ``ids`` (``rows``: one
    per id, e.g. their poses)."""
    for shard, (start, stop) in enumerate(bounds):
        mine = (ids >= start) & (ids < stop)
        if bool(mine.any()):
            yield shard, ids[mine] - start, rows[mine]


def check_split(field: str, unit: str, count, num_robots, device) -> None:
    """``ValueError`` naming ``field`` unless ``count`` shards (``unit``: processes, threads) of ``num_robots`` PyBullet
    robots on ``device`` can be built: an int >= 1, at least one robot each, on cpu."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"{field}: must be an int >= 1, got {count!r}")
    if isinstance(num_robots, bool) or not isinstance(num_robots, int) or num_robots < count:
        raise ValueError(f"{field}: {count} {unit} need at least as many robots, got num_robots={num_robots!r}")
    if torch.device(device).type != "cpu":
        raise ValueError(f"env.device: the pybullet backend runs on 'cpu' only, got {device!r}")


def _worker(conn, stage: Stage, bounds: tuple[int, int], beam_angles: torch.Tensor, sim_kwargs: dict,
            shared: dict[str, torch.Tensor]) -> None:
    """One shard: a PyBulletSimulator of robots ``bounds`` serving the parent's commands until ``close``."""
    from tb3nav.envs.pybullet_sim import PyBulletSimulator

    torch.set_num_threads(1)
    start, stop = bounds
    rows = slice(start, stop)
    sim = None
    try:
        sim = PyBulletSimulator(stage, stop - start, beam_angles, **sim_kwargs)
        shared["poses"][rows] = sim.poses()
        conn.send(("ok", None))
        while True:
            command, payload = conn.recv()
            if command == "close":
                conn.send(("ok", None))
                return
            try:
                if command == "advance":  # move, then what the env reads next: poses, scan, clearance
                    sim.advance(shared["linear"][rows], shared["angular"][rows], payload)
                    shared["poses"][rows] = sim.poses()
                    shared["scan"][rows] = sim.scan()
                    shared["clearance"][rows] = sim.clearance()
                elif command == "set_poses":
                    local_ids, poses = payload
                    sim.set_poses(local_ids, poses)
                    shared["poses"][rows] = sim.poses()
                elif command == "scan":
                    shared["scan"][rows] = sim.scan()
                elif command == "clearance":
                    shared["clearance"][rows] = sim.clearance()
                elif command == "in_contact":
                    shared["contact"][rows] = sim.in_contact()
                else:
                    raise ValueError(f"unknown command {command!r}")
                conn.send(("ok", None))
            except Exception:  # noqa: BLE001 - reported to the parent, which raises it
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):  # the parent went away
        return
    except Exception:  # noqa: BLE001 - a failed build is reported, then the worker ends
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if sim is not None:
            sim.close()


class ShardedSimulator(NavSimulator):
    """N PyBullet robots split over ``processes`` worker processes; the same interface and results as one
    :class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator` of all N.

    Args:
        stage: the stage every copy holds.
        num_robots: N >= processes.
        beam_angles: ``[B]`` angles (rad, relative to the heading) of the rays :meth:`scan` casts.
        processes: worker processes, >= 1 (each casts its rays serially: ``ray_threads`` is 1 there).
        motion, physics_dt, ray_api: as for :class:`~tb3nav.envs.pybullet_sim.PyBulletSimulator`.

    The workers start with the ``spawn`` method (a fresh interpreter each, no forked PyBullet state), so building
    one takes a few seconds, and a script that builds one must guard its entry point with
    ``if __name__ == "__main__":`` (spawn re-imports it). :meth:`close` (or garbage collection) stops them.
    Measured on the 2-core VM (N = 32, 360 beams, stage 4, results/bench_env_history/): 0.8-1.1x the one-process
    env's robot-steps/s kinematic and 1.0-1.3x dynamic; two PyBullet processes side by side each run slower there
    than one alone.
    """

    def __init__(self, stage: Stage, num_robots: int, beam_angles: torch.Tensor, *, processes: int = 2,
                 motion: str = "kinematic", physics_dt: float = 1.0 / 60.0, ray_api: str = "auto",
                 device: str | torch.device = "cpu"):
        self._conns: list = []
        self._workers: list = []
        self._pending: list = []  # pipes owing a reply to the last command sent on them
        check_split("env.sim_processes", "processes", processes, num_robots, device)
        super().__init__(stage, num_robots, beam_angles, device="cpu")
        self.processes = processes
        self.motion = motion
        self.clearance_cap = float(self.facts.lidar_range_max)  # what PyBulletSimulator reports up to
        self.bounds = shard_bounds(num_robots, processes)
        n, b = num_robots, self.beam_angles.numel()
        self._shared = {
            "linear": torch.zeros(n, dtype=torch.float64),
            "angular": torch.zeros(n, dtype=torch.float64),
            "poses": torch.zeros(n, 3, dtype=torch.float64),
            "scan": torch.zeros(n, b, dtype=torch.float32),
            "clearance": torch.zeros(n, dtype=torch.float64),
            "contact": torch.zeros(n, dtype=torch.bool),
        }
        for tensor in self._shared.values():
            tensor.share_memory_()
        self._fresh: set[str] = set()  # shared results valid for the current poses
        sim_kwargs = {"motion": motion, "physics_dt": physics_dt, "ray_threads": 1, "ray_api": ray_api}
        ctx = mp.get_context("spawn")
        for bounds in self.bounds:
            parent, child = ctx.Pipe()
            worker = ctx.Process(target=_worker, daemon=True,
                                 args=(child, stage, bounds, self.beam_angles.clone(), sim_kwargs, self._shared))
            worker.start()
            child.close()
            self._conns.append(parent)
            self._workers.append(worker)
        self._wait(self._conns)  # every world built (or the first build error raised)
        self._fresh = {"poses"}

    # ------------------------------------------------------------------ plumbing
    def _wait(self, conns) -> None:
        errors = []
        for conn in conns:
            i = self._conns.index(conn)  # the shard's number (conns may be a subset)
            if not conn.poll(REPLY_TIMEOUT):
                errors.append(f"shard {i}: no reply within {REPLY_TIMEOUT:.0f} s")
                continue
            try:
                status, message = conn.recv()
            except EOFError:
                errors.append(f"shard {i}: worker process died (exit code {self._workers[i].exitcode})")
                continue
            if status != "ok":
                errors.append(f"shard {i}:\n{message}")
        if errors:
            raise RuntimeError("ShardedSimulator worker failed: " + "\n".join(errors))

    def _finish(self) -> None:
        pending, self._pending = self._pending, []
        if pending:
            self._wait(pending)

    def _broadcast(self, command: str, payload=None) -> None:
        self._finish()
        for conn in self._conns:
            conn.send((command, payload))
        self._wait(self._conns)

    # ------------------------------------------------------------------ NavSimulator
    def set_poses(self, ids: torch.Tensor, poses: torch.Tensor) -> None:
        ids, poses = self._checked_poses(ids, poses)
        self._finish()
        busy = []
        for shard, local_ids, shard_poses in split_by_shard(ids, poses, self.bounds):
            self._conns[shard].send(("set_poses", (local_ids, shard_poses)))
            busy.append(self._conns[shard])
        # no wait here: the env's reset reads nothing back, and the next command or read waits for these replies
        self._pending = busy
        if busy:
            self._fresh = {"poses"}

    def advance(self, linear: torch.Tensor, angular: torch.Tensor, duration: float) -> None:
        linear, angular = self._checked_velocities(linear, angular, duration)
        self._finish()
        self._shared["linear"].copy_(linear)
        self._shared["angular"].copy_(angular)
        for conn in self._conns:
            conn.send(("advance", float(duration)))
        self._pending = list(self._conns)  # poses(), scan() and clearance() wait for it
        self._fresh = {"poses", "scan", "clearance"}

    def _result(self, key: str) -> torch.Tensor:
        """The shared tensor ``key`` for the current poses, asking the workers for it if it is stale."""
        self._finish()
        if key not in self._fresh:
            self._broadcast(key)
            self._fresh.add(key)
        return self._shared[key].clone()

    def poses(self) -> torch.Tensor:
        self._finish()
        return self._shared["poses"].clone()

    def scan(self) -> torch.Tensor:
        return self._result("scan")

    def clearance(self) -> torch.Tensor:
        return self._result("clearance")

    def in_contact(self) -> torch.Tensor:
        self._broadcast("in_contact")
        return self._shared["contact"].clone()

    def close(self) -> None:
        conns, workers = getattr(self, "_conns", []), getattr(self, "_workers", [])
        pending, self._pending = getattr(self, "_pending", []), []
        for conn in conns:
            try:
                if conn in pending:
                    conn.poll(REPLY_TIMEOUT) and conn.recv()
                conn.send(("close", None))
            except (BrokenPipeError, EOFError, OSError):
                pass
        for worker in workers:
            worker.join(timeout=10)
            if worker.is_alive():  # pragma: no cover - a stuck worker
                worker.terminate()
        for conn in conns:
            conn.close()
        self._conns, self._workers = [], []
