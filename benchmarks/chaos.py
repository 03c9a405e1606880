"""Chaos check of exact resume: kill debug training runs with SIGKILL at random moments, restart the same command each
time, and compare the finished run with an uninterrupted one, bitwise: metric rows without the wall-clock ``time/``
keys, evaluations, final weights, the final replay buffer and the env's state in the final checkpoint (poses, goals,
step counters, generator, carried tensordict). Writes ``results/chaos.json``.

The cases (``make chaos``): TD3 and DreamerV3 on the tensor backend killed 20 times each, the rest of the matrix
algorithm x {tensor, PyBullet kinematic} killed 5 times each, and TD3 on PyBullet with dynamic motion killed 5 times,
where the poses of the final checkpoint are also compared within :data:`POSE_TOLERANCE_M`.

    python -m benchmarks.chaos                        # every case (make chaos), two at a time
    python -m benchmarks.chaos --cases td3-tensor --kills 3
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

ROOT = Path(__file__).resolve().parents[1]

#: Keys of an evaluation record that hold wall-clock time or the command line, the only things a resume may change.
WALL_CLOCK_KEYS = ("wall_clock_s", "command")
#: Issue 17's bound on the poses of a resumed dynamic PyBullet run, in metres.
POSE_TOLERANCE_M = 1e-6
#: Overrides of every case: the debug preset with a checkpoint every two batches and evaluations on the way.
BUDGET = ["train.total_env_steps=512", "train.checkpoint_every=64", "train.eval_every=128", "logger.log_every=64"]
#: The env options of each backend: PyBullet with two robots, as its world build is paid at every restart.
BACKENDS = {
    "tensor": ["env.backend=tensor"],
    "pybullet-kinematic": ["env.backend=pybullet", "env.motion=kinematic", "env.num_robots=2"],
    "pybullet-dynamic": ["env.backend=pybullet", "env.motion=dynamic", "env.num_robots=2"],
}
#: Share of the kills that hit a process during its start-up (imports, building, loading the checkpoint).
STARTUP_KILL_SHARE = 0.2


@dataclass(frozen=True)
class Case:
    algo: str
    backend: str  # a key of BACKENDS
    kills: int

    @property
    def name(self) -> str:
        return f"{self.algo}-{self.backend}"


def default_cases() -> list[Case]:
    long = [Case("td3", "tensor", 20), Case("dreamerv3", "tensor", 20)]
    matrix = [Case(algo, backend, 5) for backend in ("tensor", "pybullet-kinematic")
              for algo in ("sac", "td3", "ddpg", "dreamerv3") if (algo, backend) not in {("td3", "tensor"),
                                                                                         ("dreamerv3", "tensor")}]
    return long + matrix + [Case("td3", "pybullet-dynamic", 5)]


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    from tb3nav.platform.metrics import read_jsonl

    return read_jsonl(path)


def metric_rows(run_dir: Path) -> list[dict[str, Any]]:
    """The run's metric rows without their ``time/`` keys."""
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in _read_jsonl(run_dir / "metrics.jsonl")]


def evaluations(run_dir: Path) -> dict[str, Any]:
    """Every evaluation record of the run (``eval.json`` and ``eval/*.json``) without its wall-clock keys."""
    out = {}
    for path in sorted([run_dir / "eval.json", *(run_dir / "eval").glob("*.json")]):
        if path.exists():
            record = json.loads(path.read_text())
            out[str(path.relative_to(run_dir))] = {k: v for k, v in record.items() if k not in WALL_CLOCK_KEYS}
    return out


def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    if hasattr(tree, "to_dict") and not isinstance(tree, torch.Tensor):  # a TensorDict (the carried step input)
        tree = tree.to_dict()
    if isinstance(tree, dict):
        return {key: value for name, sub in tree.items() for key, value in _flat(sub, f"{prefix}/{name}").items()}
    if isinstance(tree, (list, tuple)):
        return {key: value for i, sub in enumerate(tree) for key, value in _flat(sub, f"{prefix}/{i}").items()}
    return {prefix: tree}


def tree_differences(a: Any, b: Any) -> list[str]:
    """The leaves of two nested states (dicts, lists, tensors, TensorDicts) that are not bitwise equal, or present
    in one only."""
    fa, fb = _flat(a), _flat(b)
    if fa.keys() != fb.keys():
        return sorted(fa.keys() ^ fb.keys())

    def same(x, y):
        if isinstance(x, torch.Tensor):
            return isinstance(y, torch.Tensor) and x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y)
        return x == y

    return [key for key in fa if not same(fa[key], fb[key])]


def _last(run_dir: Path) -> dict[str, Any]:
    from tb3nav.platform.checkpoint import load_checkpoint

    return load_checkpoint(run_dir / "last.pt")


def weight_differences(a: Path, b: Path) -> list[str]:
    """The entries of the two runs' final ``last.pt`` algorithm states that are not bitwise equal."""
    return tree_differences(_last(a)["algorithm"], _last(b)["algorithm"])


def replay_buffer_differences(a: Path, b: Path) -> list[str]:
    """The entries of the two runs' final replay-buffer files (every stored transition) that differ."""
    def rows(run_dir: Path) -> Any:
        name = _last(run_dir)["replay_buffer"]
        return None if name is None else torch.load(run_dir / name, map_location="cpu", weights_only=False)
    return tree_differences(rows(a), rows(b))


def env_state_differences(a: Path, b: Path) -> tuple[list[str], float]:
    """The entries of the env's state in the two runs' final ``last.pt`` that differ (poses, goals, step counters,
    the generator, the carried tensordict; the dynamic world's Bullet bytes apart, see :func:`compare_runs`), and the
    largest difference of a robot's pose (x, y in metres, yaw in radians)."""
    ea, eb = _last(a)["env"], _last(b)["env"]
    world = [ea["state"]["simulator"].pop("world", None), eb["state"]["simulator"].pop("world", None)]
    differences = tree_differences(ea, eb)
    if world[0] != world[1]:
        differences.append("/state/simulator/world")
    poses = [e["state"]["simulator"]["poses"] for e in (ea, eb)]
    return differences, float((poses[0] - poses[1]).abs().max())


def compare_runs(reference: Path, other: Path) -> dict[str, Any]:
    """Rows compared and the mismatches of rows, evaluations, weights, the replay buffer and the env's state (all 0
    for equal runs), and the largest pose difference in the final checkpoint.

    Dynamic PyBullet's world (``saveBullet`` bytes) is listed under ``env_state_differing`` if its bytes differ, but
    only the poses (``max_pose_diff``) and everything the run computed from them (rows, buffer, weights) count."""
    rows_a, rows_b = metric_rows(reference), metric_rows(other)
    evals_a, evals_b = evaluations(reference), evaluations(other)
    env_differences, pose_diff = env_state_differences(reference, other)
    counted_env = [key for key in env_differences if key != "/state/simulator/world"]
    return {
        "rows_compared": max(len(rows_a), len(rows_b)),
        "row_mismatches": sum(x != y for x, y in zip(rows_a, rows_b)) + abs(len(rows_a) - len(rows_b)),
        "evaluations_compared": len(evals_a.keys() | evals_b.keys()),
        "eval_mismatches": sum(evals_a.get(key) != evals_b.get(key) for key in evals_a.keys() | evals_b.keys()),
        "weight_mismatches": len(weight_differences(reference, other)),
        "replay_buffer_mismatches": len(replay_buffer_differences(reference, other)),
        "env_state_mismatches": len(counted_env),
        "env_state_differing": env_differences,
        "max_pose_diff": pose_diff,
    }


def mismatches(result: dict[str, Any]) -> int:
    """All mismatches of a case's comparison; a pose beyond :data:`POSE_TOLERANCE_M` counts one."""
    keys = ("row_mismatches", "eval_mismatches", "weight_mismatches", "replay_buffer_mismatches",
            "env_state_mismatches")
    return sum(result[key] for key in keys) + int(result["max_pose_diff"] > POSE_TOLERANCE_M)


def kill_when(cmd: list[str], ready: Callable[[], bool], env: dict[str, str], timeout: float = 600) -> bool:
    """Start ``cmd`` and SIGKILL it as soon as ``ready()`` holds (polled every 10 ms). Returns False when the run
    ended by itself first (it was already past the kill point), True when it was killed."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            if proc.poll() is not None:
                if proc.returncode != 0:
                    raise RuntimeError(f"{' '.join(cmd)} failed: {proc.stderr.read().decode()[-3000:]}")
                return False
            if time.monotonic() > deadline:
                raise TimeoutError(f"{' '.join(cmd)}: not ready within {timeout} s")
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        return True
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _environment() -> dict[str, str]:
    return {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "RL_WARNINGS": "0"}


def _command(run_dir: Path, case: Case, overrides: list[str]) -> list[str]:
    return [sys.executable, "-m", "tb3nav.recipes.train", f"algo={case.algo}", "experiment=debug", "logger=files",
            f"run_dir={run_dir}", *BACKENDS[case.backend], *overrides]


def _training_started(run_dir: Path, since: float) -> bool:
    """The process started at ``since`` (``time.time()``) entered its training loop: it rewrote ``config.yaml``."""
    try:
        return (run_dir / "config.yaml").stat().st_mtime >= since
    except FileNotFoundError:
        return False


def _logged_since(run_dir: Path, since: float, step: int) -> bool:
    """The process started at ``since`` logged a metric row at ``step`` or later (the file it read at its start, with
    the rows past its checkpoint, has an older modification time)."""
    path = run_dir / "metrics.jsonl"
    try:
        if path.stat().st_mtime < since:
            return False
    except FileNotFoundError:
        return False
    return any(row.get("train/env_steps", -1) >= step for row in _read_jsonl(path))


def _reference(cmd: list[str], run_dir: Path, env: dict[str, str]) -> tuple[float, float]:
    """Run ``cmd`` uninterrupted; returns its start-up and training wall times in seconds."""
    started, since = time.monotonic(), time.time()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    startup = None
    while proc.poll() is None:
        if startup is None and _training_started(run_dir, since):
            startup = time.monotonic() - started
        time.sleep(0.01)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {proc.stderr.read().decode()[-3000:]}")
    wall = time.monotonic() - started
    startup = wall if startup is None else startup
    return startup, wall - startup


def _checkpoint_step(run_dir: Path) -> int | None:
    return _last(run_dir)["loop"]["env_steps"] if (run_dir / "last.pt").exists() else None


def _budget(overrides: list[str], key: str) -> int:
    return next(int(o.split("=", 1)[1]) for o in overrides if o.startswith(f"{key}="))


def chaos(case: Case, work: Path, seed: int, overrides: list[str]) -> dict[str, Any]:
    """An uninterrupted run, then the same run killed ``case.kills`` times at random moments and restarted each time
    (the last restart runs to the end); the comparison.

    A kill hits the start-up (a random moment within the reference's start-up: imports, building, loading the
    checkpoint) with probability :data:`STARTUP_KILL_SHARE`, else the training loop: kill ``i`` of ``K`` waits for a
    metric row at or past a step drawn from the ``i``-th of ``K`` equal parts of the budget but its last logging
    interval (for a part before the resume point: for the loop to start), then a random delay of up to one logging
    interval of the reference, so that the kills spread over the whole run and land anywhere in it: collection,
    updates, evaluations, checkpoint writes."""
    rng = random.Random(f"{seed}-{case.name}")
    env = _environment()
    total, log_every = _budget(overrides, "train.total_env_steps"), _budget(overrides, "logger.log_every")
    reference = work / f"{case.name}-reference"
    startup_s, training_s = _reference(_command(reference, case, overrides), reference, env)
    row_interval_s = training_s * log_every / total
    run_dir = work / f"{case.name}-killed"
    cmd = _command(run_dir, case, overrides)
    kills: list[dict[str, Any]] = []
    finished_early = False
    while len(kills) < case.kills and not finished_early:
        since, started = time.time(), time.monotonic()
        resumed_at = _checkpoint_step(run_dir) or 0
        if rng.random() < STARTUP_KILL_SHARE:
            # Within the reference's start-up, or when the loop starts if this process got there sooner.
            phase, step, delay = "startup", None, rng.uniform(0.0, startup_s)
            ready = lambda: time.monotonic() >= started + delay or _training_started(run_dir, since)  # noqa: E731
        else:
            # The parts cover the budget but its last logging interval: a kill after the last row would come too
            # late (the run ends within one interval of its last row).
            part, span = len(kills), total - log_every
            drawn = rng.uniform(part * span / case.kills, (part + 1) * span / case.kills)
            row = int(drawn) // log_every * log_every
            # A part the run already checkpointed past: a moment of the first logging interval after the resume.
            phase, step, delay = "training", (row if row > resumed_at else None), rng.uniform(0.0, row_interval_s)
            logged: list[float] = []

            def ready() -> bool:
                if not logged and (_logged_since(run_dir, since, step) if step is not None
                                   else _training_started(run_dir, since)):
                    logged.append(time.monotonic())
                return bool(logged) and time.monotonic() >= logged[0] + delay
        if kill_when(cmd, ready, env):
            kills.append({"phase": phase, "after_row": step, "delay_s": round(delay, 2), "resumed_at": resumed_at,
                          "checkpoint_step": _checkpoint_step(run_dir)})
        else:
            finished_early = True
    if not finished_early:
        subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True)
    return {"case": case.name, "algo": case.algo, "backend": "pybullet" if "pybullet" in case.backend else "tensor",
            "motion": "dynamic" if "dynamic" in case.backend else "kinematic", "env_overrides": BACKENDS[case.backend],
            "kills": len(kills), "kills_in_startup": sum(k["phase"] == "startup" for k in kills),
            "resumes": sum(k["checkpoint_step"] is not None for k in kills),
            "resumed_from_steps": sorted({k["checkpoint_step"] for k in kills if k["checkpoint_step"] is not None}),
            "finished_before_the_last_kill": finished_early,
            "uninterrupted_startup_s": round(startup_s, 1), "uninterrupted_training_s": round(training_s, 1),
            **compare_runs(reference, run_dir), "kill_log": kills}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", help="case names (algo-backend, e.g. sac-pybullet-kinematic); "
                        "default: every case of default_cases()")
    parser.add_argument("--kills", type=int, help="kills of every case (default: each case's own)")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (each run uses one thread)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "chaos.json")
    parser.add_argument("overrides", nargs="*", default=BUDGET)
    args = parser.parse_args(argv)
    cases = default_cases()
    if args.cases:
        known = {case.name: case for case in cases}
        known.update({f"{algo}-{backend}": Case(algo, backend, 5) for algo in ("sac", "td3", "ddpg", "dreamerv3")
                      for backend in BACKENDS if f"{algo}-{backend}" not in known})
        unknown = sorted(set(args.cases) - known.keys())
        if unknown:
            parser.error(f"unknown cases {unknown}; known: {sorted(known)}")
        cases = [known[name] for name in args.cases]
    if args.kills is not None:
        cases = [Case(case.algo, case.backend, args.kills) for case in cases]
    started = time.monotonic()
    results: list[dict[str, Any]] = []

    def write(done: bool) -> dict[str, Any]:
        """The report so far (after every finished case, so that an interrupted chaos run leaves what it found)."""
        ordered = sorted(results, key=lambda r: [case.name for case in cases].index(r["case"]))
        report = {"complete": done, "mismatches": sum(mismatches(r) for r in ordered),
                  "pose_tolerance_m": POSE_TOLERANCE_M, "overrides": args.overrides, "seed": args.seed,
                  "jobs": args.jobs, "wall_s": round(time.monotonic() - started, 1),
                  "load_average": os.getloadavg()[0], "cases_not_run": [case.name for case in cases if case.name
                                                                        not in {r["case"] for r in ordered}],
                  "runs": ordered}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        return report

    with tempfile.TemporaryDirectory(prefix="tb3nav-chaos-") as work, ThreadPoolExecutor(args.jobs) as pool:
        for future in as_completed([pool.submit(chaos, case, Path(work), args.seed, args.overrides)
                                    for case in cases]):
            results.append(future.result())
            write(done=False)
    report = write(done=True)
    results, total = report["runs"], report["mismatches"]
    for r in results:
        print(f"{r['case']:28s} kills {r['kills']:2d} (startup {r['kills_in_startup']}) resumes {r['resumes']:2d} "
              f"rows {r['rows_compared']} evals {r['evaluations_compared']} mismatches {mismatches(r)} "
              f"max pose diff {r['max_pose_diff']:.3g} {r['env_state_differing'] or ''}")
    print(f"total mismatches {total}, wall {report['wall_s']} s")
    sys.exit(1 if total else 0)


if __name__ == "__main__":
    main()
