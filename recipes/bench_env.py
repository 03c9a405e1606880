"""Benchmark the navigation env's backends: robot-steps per second through the full TorchRL step, plus the time of
the simulator's LIDAR scan and motion alone.

    python -m tb3nav.recipes.bench_env [--quick] [--out results/bench_env.json] [--backends pybullet,tensor]

Writes a JSON list of records, one per (backend, motion, stage, beams, robots[, processes]), each with
``robot_steps_per_s`` (N robots × env steps / wall time of ``step_and_maybe_reset`` with random actions: the median of
``--repeats`` timed windows, each window's rate in ``robot_steps_per_s_windows``), ``empty_world_rays_per_s`` (the
machine's PyBullet ray ceiling measured just before the record: this VM's speed drifts by up to 2x), ``scan_ms`` /
``motion_ms`` / ``clearance_ms`` (one call of the simulator's ``scan()`` / ``advance()`` / ``clearance()``),
``vs_gazebo`` (the ratio to the study's ROS 2 + Gazebo loop, 6.67 steps/s: one robot, 0.15 s per step) and the
environment (versions, threads, processes, load average: the machine is shared, so a loaded machine reads slower), plus
``ray_api`` (how PyBullet's rays were cast: ``c``, Bullet's C API, the default, or ``python``, ``rayTestBatch``),
``sim_threads``, ``scan_kernel`` (the tensor backend's kernel: ``matmul``, or ``fused``, compiled, at N = 1024 and 4096
in the same run), ``build_s`` (seconds to build the env, a compile included), ``code_commit`` (the git commit measured,
``+dirty`` with local changes) and, on the two-process records of TorchRL's modes, ``ratio_to_raw_processes`` (their
rate over that of the two plain processes of the same run: the VM drifts, so compare that ratio across runs). The grid
(stage 4): beams 10 and 360; N = 1, 8, 32, 128; kinematic and dynamic for ``pybullet``; at N = 32 also through
``rayTestBatch`` (``env.ray_api=python``, the baseline of the C-API path in the same run) and with two worlds in two
threads of the one process (``env.sim_threads=2``; there ``motion_ms`` includes the scan, which the threads cast right
after moving, and ``scan_ms`` is empty); kinematic 360 beams at N = 32 also over two processes (TorchRL's
``MultiSyncCollector`` with two env workers; :func:`tb3nav.envs.parallel.make_parallel_env`, a TorchRL ``ParallelEnv``
of two batched envs of N/2 robots; one env whose simulator is split over two worker processes, ``env.sim_processes=2``,
also in dynamic mode; and two plain processes: PyBullet holds the GIL, so a second core needs a second process);
kinematic at N = 32, beams 10 and 360, also the floor of TorchRL's step machinery (``mode`` ``torchrl_floor``: an env
with the real env's specs replaying its recorded outputs, :class:`_ReplayEnv`), that floor plus the real scan
(``torchrl_floor_scan``: the fastest any env with this LIDAR could be) and plus the simulator's whole step
(``torchrl_floor_sim``: motion, scan and clearance; the fastest any env on this simulator could be);
``tensor`` (when ``tb3nav.envs.tensor_sim`` imports): N up to 4096 on stages 4 and 6. Each measurement runs for a time
budget (``--min-time``, at least ``--min-steps`` steps, at most ``--max-time``), so the full grid takes a few minutes
and ``--quick`` well under one.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from torchrl.envs import EnvBase

from tb3nav.envs.nav_env import NavEnvConfig, TurtleBot3NavEnv

#: The study's ROS 2 + Gazebo loop: one robot, 0.15 s per step (shared/notes/performance.md).
GAZEBO_STEPS_PER_S = 6.67
CONTROL_PERIOD = 0.15


def _versions() -> dict:
    out = {"python": sys.version.split()[0], "torch": torch.__version__}
    for name in ("torchrl", "tensordict", "pybullet", "numpy"):
        try:
            mod = importlib.import_module(name)
            out[name] = getattr(mod, "__version__", None) or _pybullet_version(mod)
        except Exception:  # noqa: BLE001 - a missing package just has no version
            out[name] = None
    return out


def _pybullet_version(mod) -> str | None:
    try:
        from importlib.metadata import version

        return version(mod.__name__)
    except Exception:  # noqa: BLE001
        return None


def _code_commit() -> str | None:
    """The git commit of the checkout this module runs from, ``+dirty`` when it has uncommitted changes; None outside
    a git checkout (an installed wheel): each record names the code it measured, since the VM's speed drifts and
    runs are compared across sessions."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}+dirty" if dirty else commit or None


def _timed_loop(fn, min_time: float, min_steps: int, max_time: float) -> tuple[int, float, float]:
    """Call ``fn`` until ``min_time`` s and ``min_steps`` calls have passed (stopping at ``max_time`` s, after at least
    two calls); return (calls, wall seconds, CPU seconds of this process). On a shared machine the CPU time is the
    better estimate of what the code costs; the wall time is what a user gets."""
    count, start, cpu_start = 0, time.perf_counter(), time.process_time()
    while True:
        fn()
        count += 1
        elapsed = time.perf_counter() - start
        if (elapsed >= min_time and count >= min_steps) or (elapsed >= max_time and count >= 2):
            return count, elapsed, time.process_time() - cpu_start


#: timed windows per measurement (``--repeats``); the record's rate is their median (a gc pass or a burst of the
#: shared VM's neighbours lands in one window, not in the median).
REPEATS = 3


def _random_actions(env):
    """A function drawing ``[N, 2]`` actions uniformly in the env's action box with one ``torch.rand``. The spec's own
    ``rand()`` costs about 100 µs of Python per call at N = 32 (measured, a third of TorchRL's whole step machinery
    there): that is the harness's cost, not the env's, and a trained policy does not pay it either."""
    low, high = env.action_spec.space.low, env.action_spec.space.high
    span = high - low
    return lambda: torch.rand(low.shape, dtype=low.dtype, device=low.device).mul_(span).add_(low)


def _env_rate(env, min_time: float, min_steps: int, max_time: float,
              repeats: int = REPEATS) -> tuple[float, int, float, list[float]]:
    """Robot-steps per wall second and per CPU second of ``step_and_maybe_reset`` with random actions (uniform over
    the action box, :func:`_random_actions`): the medians over ``repeats`` consecutive timed windows, the steps of all
    windows, and every window's wall rate."""
    td = env.reset()
    state = {"td": td}
    actions = _random_actions(env)

    def one_step():
        t = state["td"]
        t["action"] = actions()
        _, state["td"] = env.step_and_maybe_reset(t)

    for _ in range(3):  # warm-up: first-call allocations, lazy imports
        one_step()
    robots = math.prod(env.batch_size)
    rates, cpu_rates, total = [], [], 0
    for _ in range(repeats):
        steps, elapsed, cpu = _timed_loop(one_step, min_time, min_steps, max_time)
        rates.append(robots * steps / elapsed)
        cpu_rates.append(robots * steps / max(cpu, 1e-9))
        total += steps
    return statistics.median(rates), total, statistics.median(cpu_rates), rates


def empty_world_ray_ceiling(rays: int = 11_520, repeats: int = 15) -> float:
    """Rays per second of ``rayTestBatch`` in an empty PyBullet world (one serial call of ``rays`` rays, the size of a
    360-beam scan of 32 robots; median of ``repeats``): what the shared machine allows at this moment, since the ray
    API's per-ray overhead of building the result tuples dominates there. shared/notes/performance.md measured 2.5-2.8
    million rays/s on these machines; every record carries this figure, measured just before it, so that runs on a
    slower or faster moment of the VM compare."""
    import gc

    import numpy as np
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        angle = np.linspace(0.0, 2.0 * np.pi, rays, endpoint=False)
        start = np.zeros((rays, 3))
        end = np.ascontiguousarray(np.stack([3.5 * np.cos(angle), 3.5 * np.sin(angle), np.zeros(rays)], axis=1))
        times = []
        for _ in range(repeats + 1):
            gc.disable()
            t = time.perf_counter()
            hits = p.rayTestBatch(start, end, numThreads=1, physicsClientId=client)
            np.fromiter((h[2] for h in hits), dtype=np.float64, count=rays)
            del hits
            times.append(time.perf_counter() - t)
            gc.enable()
        return rays / statistics.median(times[1:])
    finally:
        p.disconnect(physicsClientId=client)


def _sim_ms(sim, num_robots: int, min_time: float, min_steps: int, max_time: float) -> dict:
    """Milliseconds per call of the simulator's scan / advance / clearance, timed directly."""
    gen = torch.Generator().manual_seed(0)
    linear = torch.rand(num_robots, generator=gen, dtype=torch.float64) * 0.22
    angular = (torch.rand(num_robots, generator=gen, dtype=torch.float64) * 2 - 1) * 2.84
    out = {}
    budget = (min_time / 2, max(min_steps // 2, 2), max_time / 2)

    def step():
        sim.advance(linear, angular, CONTROL_PERIOD)

    def step_and_clearance():  # a backend may cache clearance() until the next advance(): time it after one
        sim.advance(linear, angular, CONTROL_PERIOD)
        sim.clearance()

    for name, fn in (("scan", sim.scan), ("motion", step), ("motion_clearance", step_and_clearance)):
        n, t, cpu = _timed_loop(fn, *budget)
        out[f"{name}_ms"] = 1e3 * t / n
        out[f"{name}_cpu_ms"] = 1e3 * cpu / n
    out["clearance_ms"] = max(out.pop("motion_clearance_ms") - out["motion_ms"], 0.0)
    out["clearance_cpu_ms"] = max(out.pop("motion_clearance_cpu_ms") - out["motion_cpu_ms"], 0.0)
    return out


def _record(backend, motion, stage, beams, robots, processes, rate, steps, cpu_rate, sim_ms, common,
            window_rates=None) -> dict:
    rec = {
        "backend": backend,
        "motion": motion,
        "stage": stage,
        "beams": beams,
        "robots": robots,
        "processes": processes,
        "robot_steps_per_s": round(rate, 1),
        "robot_steps_per_s_windows": None if window_rates is None else [round(r, 1) for r in window_rates],
        "env_steps_per_s": round(rate / robots, 2),
        "steps_measured": steps,
        "robot_steps_per_cpu_s": None if cpu_rate is None else round(cpu_rate, 1),
        **{k: None if sim_ms is None or sim_ms[k] is None else round(sim_ms[k], 4)
           for k in ("scan_ms", "motion_ms", "clearance_ms", "scan_cpu_ms", "motion_cpu_ms", "clearance_cpu_ms")},
        "vs_gazebo": round(rate / GAZEBO_STEPS_PER_S, 1),
        "gazebo_steps_per_s": GAZEBO_STEPS_PER_S,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    rec.update(common)
    return rec


def bench_single(backend, motion, stage, beams, robots, budget, common, ray_api: str = "auto",
                 sim_threads: int = 1, scan_kernel: str = "matmul") -> dict:
    cfg = NavEnvConfig(stage=stage, num_robots=robots, beams=beams, backend=backend, motion=motion,
                       ray_threads=common["ray_threads"] if sim_threads == 1 else 1, ray_api=ray_api,
                       sim_threads=sim_threads, scan_kernel=scan_kernel)
    started = time.perf_counter()
    env = TurtleBot3NavEnv(cfg, seed=0)  # builds the world; with scan_kernel="fused" also compiles the kernel
    build_s = time.perf_counter() - started
    try:
        rate, steps, cpu_rate, windows = _env_rate(env, *budget, repeats=common.get("repeats", REPEATS))
        sim_ms = _sim_ms(env.sim, robots, *budget)
        if sim_threads > 1:  # advance() casts the scan in its threads: motion_ms includes it, scan() reads a copy
            sim_ms.update(scan_ms=None, scan_cpu_ms=None)
        used = getattr(env.sim, "ray_api", None)  # the PyBullet backend says which path its rays took
    finally:
        env.close()
    extra = {"mode": "single"} if sim_threads == 1 else {"mode": "sim_threads", "ray_threads": 1, "threads": 1}
    kernel = scan_kernel if backend == "tensor" else None
    return _record(backend, motion, stage, beams, robots, 1, rate, steps, cpu_rate, sim_ms,
                   {**common, **extra, "ray_api": used, "sim_threads": sim_threads, "scan_kernel": kernel,
                    "build_s": round(build_s, 2)}, windows)


#: What :class:`_ReplayEnv` computes besides replaying outputs: nothing, the real scan, or the simulator's whole step.
FLOOR_WORK = ("none", "scan", "simulator")
_FLOOR_MODES = {"none": "torchrl_floor", "scan": "torchrl_floor_scan", "simulator": "torchrl_floor_sim"}


class _ReplayEnv(EnvBase):
    """An env with a real env's specs that replays that env's recorded step and reset outputs, and on every step does
    ``work`` (:data:`FLOOR_WORK`) with the real env's simulator: ``none``, what TorchRL's ``step_and_maybe_reset``
    costs around a free env; ``scan``, around an env whose only work is its LIDAR; ``simulator``, around an env whose
    only work is its simulator's step: the recorded action's motion, the scan and the clearance (the robots follow the
    recorded trajectories: same actions, reset to the start pose where the recording reset them). Keys, dtypes and
    episode ends are the real env's, so is the rate of partial resets. No env built on this step machinery and this
    simulator can beat the ``simulator`` rate; the gap between it and the real env's rate is the env's own math (goal
    geometry, noise, outcomes, output tensors)."""

    batch_locked = True

    def __init__(self, env: TurtleBot3NavEnv, steps: int, work: str):
        if work not in FLOOR_WORK:
            raise ValueError(f"work: expected one of {FLOOR_WORK}, got {work!r}")
        super().__init__(device=env.device, batch_size=env.batch_size)
        self.observation_spec = env.observation_spec.clone()
        self.action_spec = env.action_spec.clone()
        self.reward_spec = env.reward_spec.clone()
        self.full_done_spec = env.full_done_spec.clone()
        self._work = work
        self._sim = env.sim
        self._start_pose = env._start_pose
        self._period = env.task.control_period
        actions, td = _random_actions(env), env.reset()
        self._reset_output = td.clone()
        self._step_outputs, self._velocities = [], []
        for _ in range(steps):
            td["action"] = actions()
            self._velocities.append(td["action"].to(torch.float64) * env._velocity_scale)
            stepped, td = env.step_and_maybe_reset(td)
            self._step_outputs.append(stepped["next"].clone())
        self._next = 0
        if work == "simulator":  # back to where the recording started
            self._to_start_pose(torch.arange(env.batch_size[0]))

    def _to_start_pose(self, ids: torch.Tensor) -> None:
        self._sim.set_poses(ids, self._start_pose.expand(ids.numel(), 3).clone())

    def _set_seed(self, seed):
        pass

    # Fresh copies: TorchRL may write into what a step returns (a partial reset merges into it), and a real env
    # allocates its outputs on every step too.
    def _reset(self, tensordict=None, **kwargs):
        if self._work == "simulator":
            mask = None if tensordict is None else tensordict.get("_reset", None)
            ids = torch.arange(self.batch_size[0]) if mask is None else mask.reshape(-1).nonzero().flatten()
            if ids.numel():
                self._to_start_pose(ids)
        return self._reset_output.clone()

    def _step(self, tensordict):
        if self._work == "simulator":
            velocity = self._velocities[self._next]
            self._sim.advance(velocity[:, 0], velocity[:, 1], self._period)
            self._sim.scan()
            self._sim.clearance()
        elif self._work == "scan":
            self._sim.scan()
        out = self._step_outputs[self._next]
        self._next = (self._next + 1) % len(self._step_outputs)
        return out.clone()


def bench_torchrl_floor(backend, motion, stage, beams, robots, budget, common, work: str = "none") -> dict:
    """``step_and_maybe_reset`` of :class:`_ReplayEnv` doing ``work`` (``mode``: ``torchrl_floor``,
    ``torchrl_floor_scan`` or ``torchrl_floor_sim``), in the same run as the real env's record; ``scan_ms`` there is
    the real scan's."""
    cfg = NavEnvConfig(stage=stage, num_robots=robots, beams=beams, backend=backend, motion=motion,
                       ray_threads=common["ray_threads"])
    env = TurtleBot3NavEnv(cfg, seed=0)
    try:
        replay = _ReplayEnv(env, steps=400, work=work)
        rate, steps, cpu_rate, windows = _env_rate(replay, *budget, repeats=common.get("repeats", REPEATS))
        sim_ms = {k: None for k in ("scan_ms", "motion_ms", "clearance_ms", "scan_cpu_ms", "motion_cpu_ms",
                                    "clearance_cpu_ms")}
        if work != "none":
            n, t, cpu = _timed_loop(env.sim.scan, budget[0] / 2, max(budget[1] // 2, 2), budget[2] / 2)
            sim_ms.update(scan_ms=1e3 * t / n, scan_cpu_ms=1e3 * cpu / n)
        used = env.sim.ray_api
    finally:
        env.close()
    return _record(backend, motion, stage, beams, robots, 1, rate, steps, cpu_rate, sim_ms,
                   {**common, "mode": _FLOOR_MODES[work], "ray_api": used, "sim_threads": 1, "scan_kernel": None},
                   windows)


def bench_torchrl_floor_scan(backend, motion, stage, beams, robots, budget, common) -> dict:
    """:func:`bench_torchrl_floor` with the real env's scan on every step."""
    return bench_torchrl_floor(backend, motion, stage, beams, robots, budget, common, work="scan")


def bench_torchrl_floor_sim(backend, motion, stage, beams, robots, budget, common) -> dict:
    """:func:`bench_torchrl_floor` with the real simulator's step (motion, scan, clearance) on every step."""
    return bench_torchrl_floor(backend, motion, stage, beams, robots, budget, common, work="simulator")


def bench_fused_scan(backend, motion, stage, beams, robots, budget, common) -> dict:
    """:func:`bench_single` with the tensor backend's compiled kernel (``env.scan_kernel=fused``); ``build_s``
    includes its compile."""
    return bench_single(backend, motion, stage, beams, robots, budget, common, scan_kernel="fused")


def bench_single_raytestbatch(backend, motion, stage, beams, robots, budget, common) -> dict:
    """:func:`bench_single` with the rays cast through ``p.rayTestBatch`` (``env.ray_api=python``): the baseline the
    default C-API path is compared with, measured in the same run."""
    return bench_single(backend, motion, stage, beams, robots, budget, common, ray_api="python")


def bench_sim_threads(backend, motion, stage, beams, robots, budget, common) -> dict:
    """One process, its robots in two PyBullet worlds stepped and scanned side by side by two threads
    (``env.sim_threads=2``, :class:`tb3nav.envs.threaded_sim.ThreadedSimulator`: Bullet's C API releases the GIL)."""
    return bench_single(backend, motion, stage, beams, robots, budget, common, sim_threads=2)


def bench_two_processes(backend, motion, stage, beams, robots, budget, common) -> dict:
    """Two worker processes behind one TorchRL ``ParallelEnv`` (:func:`tb3nav.envs.parallel.make_parallel_env`: each
    a batched env of ``robots // 2`` robots casting its rays serially, the parent sleeping while it waits)."""
    from tb3nav.envs.parallel import make_parallel_env

    cfg = NavEnvConfig(stage=stage, num_robots=robots, beams=beams, backend=backend, motion=motion)
    return _two_process_record(make_parallel_env(cfg, processes=2, seed=0), cfg, budget, common, "parallel_env")


def bench_sharded_sim(backend, motion, stage, beams, robots, budget, common) -> dict:
    """One env in this process whose PyBullet robots live in two worker processes
    (``env.sim_processes=2``, :class:`tb3nav.envs.sharded_sim.ShardedSimulator`)."""
    cfg = NavEnvConfig(stage=stage, num_robots=robots, beams=beams, backend=backend, motion=motion, sim_processes=2)
    return _two_process_record(TurtleBot3NavEnv(cfg, seed=0), cfg, budget, common, "sharded_sim")


def _two_process_record(env, cfg: NavEnvConfig, budget, common, mode: str) -> dict:
    """The record of an env whose work runs in two worker processes (closed here): their CPU time is not this
    process's, so there is no per-CPU rate, and no simulator timings of this process."""
    try:
        rate, steps, _, windows = _env_rate(env, *budget, repeats=common.get("repeats", REPEATS))
    finally:
        env.close()
    return _record(cfg.backend, cfg.motion, cfg.stage, cfg.beams, cfg.num_robots, 2, rate, steps, None, None,
                   {**common, "ray_threads": 1, "threads": 1, "mode": mode, "ray_api": _default_ray_api()}, windows)


def _default_ray_api() -> str:
    """The ray path ``env.ray_api=auto`` takes in this installation (what worker processes use)."""
    from tb3nav.envs.bullet_capi import capi_unavailable_reason

    return "c" if capi_unavailable_reason() is None else "python"


def _raw_worker(cfg: NavEnvConfig, seed: int, budget: tuple, start_at: float, queue) -> None:
    torch.set_num_threads(1)
    env = TurtleBot3NavEnv(cfg, seed=seed)
    try:
        td = env.reset()
        actions = _random_actions(env)
        for _ in range(3):
            td["action"] = actions()
            _, td = env.step_and_maybe_reset(td)
        while time.time() < start_at:  # both workers measure over the same wall-clock window
            time.sleep(0.001)
        state = {"td": td}

        def one_step():
            t = state["td"]
            t["action"] = actions()
            _, state["td"] = env.step_and_maybe_reset(t)

        steps, elapsed, cpu = _timed_loop(one_step, *budget)
        queue.put((cfg.num_robots * steps, elapsed, cpu, steps))
    finally:
        env.close()


def bench_two_raw_processes(backend, motion, stage, beams, robots, budget, common) -> dict:
    """Two plain worker processes, each stepping its own batched env of ``robots // 2`` robots over the same
    wall-clock window; the rate is the sum of theirs (no TorchRL ``ParallelEnv`` plumbing in between)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    cfg = NavEnvConfig(stage=stage, num_robots=robots // 2, beams=beams, backend=backend, motion=motion,
                       ray_threads=1)
    queue = ctx.Queue()
    start_at = time.time() + 8.0  # time for both to spawn, import and build their worlds
    workers = [ctx.Process(target=_raw_worker, args=(cfg, seed, budget, start_at, queue)) for seed in (0, 1)]
    for w in workers:
        w.start()
    results = [queue.get(timeout=120) for _ in workers]
    for w in workers:
        w.join(timeout=30)
    rate = sum(r[0] / r[1] for r in results)
    cpu_rate = sum(r[0] / max(r[2], 1e-9) for r in results)
    steps = min(r[3] for r in results)
    return _record(backend, motion, stage, beams, robots, 2, rate, steps, cpu_rate, None,
                   {**common, "ray_threads": 1, "threads": 1, "mode": "raw_processes", "ray_api": _default_ray_api()})


def bench_collector_workers(backend, motion, stage, beams, robots, budget, common) -> dict:
    """TorchRL's own multi-process collection: a ``MultiSyncCollector`` of two worker processes, each stepping a
    batched env of ``robots // 2`` robots with a random policy (``policy=None``); the rate counts the frames of the
    batches it delivers (20 env steps per worker per batch)."""
    import functools

    from torchrl.collectors import MultiSyncCollector

    from tb3nav.envs.nav_env import make_env

    cfg = NavEnvConfig(stage=stage, num_robots=robots // 2, beams=beams, backend=backend, motion=motion,
                       ray_threads=1)
    factories = [functools.partial(make_env, cfg, seed) for seed in (0, 1)]
    collector = MultiSyncCollector(factories, policy=None, frames_per_batch=robots * 20, total_frames=-1,
                                   num_threads=1, num_sub_threads=1)
    try:
        batches = iter(collector)
        next(batches)  # warm-up: worker start, first resets
        state = {"frames": 0}

        def one_batch():
            state["frames"] += next(batches).numel()

        rates, total = [], 0
        for _ in range(common.get("repeats", REPEATS)):
            state["frames"] = 0
            calls, elapsed, _ = _timed_loop(one_batch, budget[0], 2, budget[2])
            rates.append(state["frames"] / elapsed)
            total += state["frames"] // robots
    finally:
        collector.shutdown()
    return _record(backend, motion, stage, beams, robots, 2, statistics.median(rates), total, None, None,
                   {**common, "ray_threads": 1, "threads": 1, "mode": "collector_workers",
                    "ray_api": _default_ray_api()}, rates)


def add_ratios_to_raw_processes(records: list[dict]) -> None:
    """Give every two-process record of a TorchRL mode (``parallel_env``, ``sharded_sim``, ``collector_workers``) its
    ``ratio_to_raw_processes``: its rate over that of the two plain processes with the same motion, beams and robots
    in the same run. The VM's speed drifts by up to 2x between runs, so this ratio, not the rate, says what a mode's
    plumbing costs."""
    raw = {(r["motion"], r["beams"], r["robots"]): r["robot_steps_per_s"]
           for r in records if r.get("mode") == "raw_processes"}
    for rec in records:
        base = raw.get((rec["motion"], rec["beams"], rec["robots"]))
        if rec.get("processes", 1) > 1 and rec.get("mode") != "raw_processes" and base:
            rec["ratio_to_raw_processes"] = round(rec["robot_steps_per_s"] / base, 3)


def grid(quick: bool, backends: list[str]) -> list[tuple]:
    """(function, backend, motion, stage, beams, robots) of every measurement."""
    jobs = []
    if "pybullet" in backends:
        robots = (32,) if quick else (1, 8, 32, 128)
        for motion in ("kinematic", "dynamic"):
            for beams in (10, 360):
                for n in robots:
                    jobs.append((bench_single, "pybullet", motion, "4", beams, n))
            for beams in (10, 360):  # the rayTestBatch baseline of the N = 32 targets, in the same run
                jobs.append((bench_single_raytestbatch, "pybullet", motion, "4", beams, 32))
            for beams in (10, 360):
                jobs.append((bench_sim_threads, "pybullet", motion, "4", beams, 32))
        for beams in (10, 360):  # what TorchRL's step machinery, plus the scan, plus the simulator leave of the targets
            jobs.append((bench_torchrl_floor, "pybullet", "kinematic", "4", beams, 32))
            jobs.append((bench_torchrl_floor_scan, "pybullet", "kinematic", "4", beams, 32))
            jobs.append((bench_torchrl_floor_sim, "pybullet", "kinematic", "4", beams, 32))
        jobs.append((bench_two_processes, "pybullet", "kinematic", "4", 360, 32))
        jobs.append((bench_sharded_sim, "pybullet", "kinematic", "4", 360, 32))
        jobs.append((bench_sharded_sim, "pybullet", "dynamic", "4", 360, 32))
        jobs.append((bench_two_raw_processes, "pybullet", "kinematic", "4", 360, 32))
        jobs.append((bench_collector_workers, "pybullet", "kinematic", "4", 360, 32))
    if "tensor" in backends:
        robots = (32, 1024) if quick else (1, 8, 32, 128, 512, 1024, 4096)
        stages = ("4",) if quick else ("4", "6")
        for stage in stages:
            for beams in (10, 360):
                for n in robots:
                    jobs.append((bench_single, "tensor", "kinematic", stage, beams, n))
                for n in (1024,) if quick else (1024, 4096):  # the compiled kernel, against the rows above
                    jobs.append((bench_fused_scan, "tensor", "kinematic", stage, beams, n))
    return jobs


def _available(backend: str) -> bool:
    module = {"pybullet": "tb3nav.envs.pybullet_sim", "tensor": "tb3nav.envs.tensor_sim"}.get(backend)
    if module is None:
        raise ValueError(f"--backends: {backend!r} is not one of 'pybullet', 'tensor'")
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m tb3nav.recipes.bench_env", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a tiny grid (N = 32; tensor 32 and 1024) for smoke runs")
    parser.add_argument("--out", default="results/bench_env.json", help="where to write the JSON list of records")
    parser.add_argument("--backends", default="pybullet,tensor", help="comma-separated: pybullet, tensor")
    parser.add_argument("--min-time", type=float, default=None, help="seconds per measurement (default 1.0; quick 0.3)")
    parser.add_argument("--min-steps", type=int, default=20, help="at least this many steps per measurement")
    parser.add_argument("--max-time", type=float, default=4.0, help="stop a slow measurement after this (>= 2 steps)")
    parser.add_argument("--ray-threads", type=int, default=0, help="rayTestBatch numThreads (0: all cores)")
    parser.add_argument("--torch-threads", type=int, default=0,
                        help="torch intra-op threads of this process (0: all cores, as rayTestBatch's ray_threads=0; "
                             "the targets are for one process on 2 cores)")
    parser.add_argument("--repeats", type=int, default=REPEATS,
                        help="timed windows per measurement; the record holds their median and each window's rate")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats: must be >= 1, got {args.repeats}")

    if args.torch_threads < 0:
        parser.error(f"--torch-threads: must be >= 0 (0: all cores), got {args.torch_threads}")
    torch.set_num_threads(args.torch_threads or os.cpu_count() or 1)
    min_time = args.min_time if args.min_time is not None else (0.3 if args.quick else 1.0)
    budget = (min_time, args.min_steps, max(args.max_time, min_time))
    asked = [b.strip() for b in args.backends.split(",") if b.strip()]
    backends = [b for b in asked if _available(b)]
    skipped = sorted(set(asked) - set(backends))
    common = {
        "repeats": args.repeats,
        "ray_threads": args.ray_threads,
        "threads": args.ray_threads,
        "torch_threads": torch.get_num_threads(),
        # libgomp's policy as torch loaded it (the recipes set PASSIVE since 2026-12-18: recipes/__init__.py)
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "cpu_count": os.cpu_count(),
        "quick": args.quick,
        "code_commit": _code_commit(),
        **{f"{k}_version": v for k, v in _versions().items()},
    }

    records = []
    header = f"{'backend':9} {'motion':9} {'st':>2} {'beams':>5} {'N':>5} {'proc':>4} {'robot-steps/s':>13} " \
             f"{'per CPU-s':>10} {'scan ms':>8} {'motion ms':>9} {'x gazebo':>9} {'load':>5} {'ceiling':>7} {'rays':>6}"
    # rays: how PyBullet cast (c / python); for the tensor backend, its scan kernel (matmul / fused)
    print(header, flush=True)
    for fn, backend, motion, stage, beams, robots in grid(args.quick, backends):
        # the machine's speed right now (it drifts): the empty-world ray ceiling, just before each measurement
        ceiling = empty_world_ray_ceiling(repeats=7) if _available("pybullet") else None
        rec = fn(backend, motion, stage, beams, robots, budget,
                 {**common, "empty_world_rays_per_s": None if ceiling is None else round(ceiling)})
        records.append(rec)
        scan = "-" if rec["scan_ms"] is None else f"{rec['scan_ms']:.3f}"
        mot = "-" if rec["motion_ms"] is None else f"{rec['motion_ms']:.3f}"
        cpu = "-" if rec["robot_steps_per_cpu_s"] is None else f"{rec['robot_steps_per_cpu_s']:,.0f}"
        print(f"{backend:9} {motion:9} {stage:>2} {beams:>5} {robots:>5} {rec['processes']:>4} "
              f"{rec['robot_steps_per_s']:>13,.0f} {cpu:>10} {scan:>8} {mot:>9} {rec['vs_gazebo']:>9,.0f} "
              f"{rec['load_avg_1min']:>5} {'-' if ceiling is None else f'{ceiling / 1e6:.2f}M':>7} "
              f"{rec.get('ray_api') or rec.get('scan_kernel') or '-':>6}", flush=True)
    add_ratios_to_raw_processes(records)
    if skipped:
        print(f"skipped backends that do not import: {', '.join(skipped)}", flush=True)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {len(records)} records to {out}", flush=True)
    return records


if __name__ == "__main__":
    main()
