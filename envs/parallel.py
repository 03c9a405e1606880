"""Several processes of batched navigation envs behind one TorchRL env: the way to a second core for PyBullet.

pybullet never releases the GIL (``shared/notes/performance.md``), so one process steps its robots on one core.
:func:`make_parallel_env` splits N robots over ``processes`` worker processes, each a
:class:`~tb3nav.envs.nav_env.TurtleBot3NavEnv` of N / processes robots, behind TorchRL's ``ParallelEnv``
(batch size ``[processes, N / processes]``)::

    env = make_parallel_env(NavEnvConfig(stage="4", num_robots=32, beams=360), processes=2, seed=0)
    td = env.reset()                      # [2, 16]
    td["action"] = env.action_spec.rand()
    _, td = env.step_and_maybe_reset(td)

Worker ``i`` is seeded ``seed + i``. :class:`YieldingParallelEnv` is TorchRL's ``ParallelEnv`` with one change: while
the workers step, the parent sleeps between polls of their done flags instead of spinning. TorchRL 0.15's parent
spin-polls shared memory (``batched_envs.py``, ``_wait_for_workers``), which keeps a whole core busy while the
workers step. Measured here (kinematic, 360 beams, N = 32, 2 cores): 1,750 robot-steps/s through the spinning parent,
1,726–1,972 with this one, 2,467–3,402 for two plain processes: sleeping frees the parent's core for other work but
the remaining gap lies elsewhere in the ``ParallelEnv`` step (shared-memory copies, the reset path), not measured.
Interleaved in one run (2026-12-15, three rounds of each, 360 beams, N = 32): this ``ParallelEnv`` reached
0.60–0.71 of two plain processes (2,026–2,164 against 2,982–3,403 robot-steps/s) and TorchRL's
``MultiSyncCollector`` over two single-env workers 0.81–0.92 (2,473–2,912), whose workers each spent 73 % of their
time in the ray cast (sampled): for training on two cores, the collector's workers are the better of TorchRL's two
ways.
"""

from __future__ import annotations

import dataclasses
import functools
import time

from torchrl.envs import ParallelEnv

from tb3nav.envs.nav_env import NavEnvConfig, make_env

__all__ = ["YieldingParallelEnv", "make_parallel_env", "POLL_INTERVAL_S"]

#: Sleep between two polls of the workers' done flags. A 360-beam step of 16 robots takes ~6 ms and a 10-beam one
#: ~0.6 ms, so 50 us costs a few percent at most; Linux wakes a sleeper within ~60 us here.
POLL_INTERVAL_S = 50e-6


class YieldingParallelEnv(ParallelEnv):
    """``ParallelEnv`` whose parent sleeps while it waits for the workers (see the module docstring)."""

    def _wait_for_workers(self, workers_range):
        if not self._use_buffers:  # the pipe protocol already blocks in the OS
            return super()._wait_for_workers(workers_range)
        flags, index = self._shm_done_flags, self._worker_indices
        timeout, started = self.BATCHED_PIPE_TIMEOUT, time.monotonic()
        pending = list(workers_range)
        while pending:
            pending = [i for i in pending if not flags[index[i]]]
            if not pending:
                break
            if time.monotonic() - started > timeout:
                raise RuntimeError(f"ParallelEnv: workers {pending} did not finish within {timeout} s "
                                   "(BATCHED_PIPE_TIMEOUT)")
            for i in pending:
                if not self._workers[i].is_alive():
                    self._shutdown_workers()
                    raise RuntimeError(f"ParallelEnv: worker {i} died")
            time.sleep(POLL_INTERVAL_S)
        for i in workers_range:
            flags[index[i]] = 0


def make_parallel_env(config: NavEnvConfig | dict, processes: int, seed: int = 0) -> YieldingParallelEnv:
    """``processes`` worker processes of ``config.num_robots / processes`` robots each (an even split is required).
    Each worker casts its rays serially (``ray_threads=1``: with one process per core a ray thread only competes)
    and uses one torch thread."""
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise ValueError(f"processes: must be an int >= 1, got {processes!r}")
    cfg = config if isinstance(config, NavEnvConfig) else NavEnvConfig(**dict(config))
    if cfg.num_robots % processes:
        raise ValueError(f"num_robots: {cfg.num_robots} robots do not split evenly over {processes} processes")
    worker_cfg = dataclasses.replace(cfg, num_robots=cfg.num_robots // processes, ray_threads=1)
    factories = [functools.partial(make_env, worker_cfg, seed + i) for i in range(processes)]  # picklable
    return YieldingParallelEnv(processes, factories, num_threads=1, num_sub_threads=1)
