"""Chaos check of exact resume: kill a TD3 and a DreamerV3 debug run with SIGKILL at random moments, restart the same
command each time, and compare the finished run with an uninterrupted one (metric rows without the wall-clock
``time/`` keys, evaluations, final weights; bitwise). Writes ``results/chaos.json``.

    python -m benchmarks.chaos                 # 20 kills per algorithm (make chaos)
    python -m benchmarks.chaos --kills 3 --algos td3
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
from pathlib import Path
from typing import Any, Callable

import torch

ROOT = Path(__file__).resolve().parents[1]

#: Keys of an evaluation record that hold wall-clock time or the command line, the only things a resume may change.
WALL_CLOCK_KEYS = ("wall_clock_s", "command")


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
    if isinstance(tree, dict):
        return {key: value for name, sub in tree.items() for key, value in _flat(sub, f"{prefix}/{name}").items()}
    if isinstance(tree, (list, tuple)):
        return {key: value for i, sub in enumerate(tree) for key, value in _flat(sub, f"{prefix}/{i}").items()}
    return {prefix: tree}


def weight_differences(a: Path, b: Path) -> list[str]:
    """The entries of the two runs' final ``last.pt`` algorithm states that are not bitwise equal."""
    from tb3nav.platform.checkpoint import load_checkpoint

    wa, wb = (_flat(load_checkpoint(path / "last.pt")["algorithm"]) for path in (a, b))
    if wa.keys() != wb.keys():
        return sorted(wa.keys() ^ wb.keys())

    def same(x, y):
        if isinstance(x, torch.Tensor):
            return isinstance(y, torch.Tensor) and x.dtype == y.dtype and torch.equal(x, y)
        return x == y

    return [key for key in wa if not same(wa[key], wb[key])]


def compare_runs(reference: Path, other: Path) -> dict[str, int]:
    """Rows compared and the mismatches of rows, evaluations and weights (all 0 for equal runs)."""
    rows_a, rows_b = metric_rows(reference), metric_rows(other)
    evals_a, evals_b = evaluations(reference), evaluations(other)
    return {
        "rows_compared": max(len(rows_a), len(rows_b)),
        "row_mismatches": sum(x != y for x, y in zip(rows_a, rows_b)) + abs(len(rows_a) - len(rows_b)),
        "eval_mismatches": sum(evals_a.get(key) != evals_b.get(key) for key in evals_a.keys() | evals_b.keys()),
        "weight_mismatches": len(weight_differences(reference, other)),
    }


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


def _command(run_dir: Path, algo: str, overrides: list[str]) -> list[str]:
    return [sys.executable, "-m", "tb3nav.recipes.train", f"algo={algo}", "experiment=debug", "logger=files",
            f"run_dir={run_dir}", *overrides]


def chaos(algo: str, kills: int, work: Path, rng: random.Random, overrides: list[str]) -> dict[str, Any]:
    """An uninterrupted run, then the same run killed ``kills`` times at random moments (a random delay after the
    process starts, within the uninterrupted run's wall time) and restarted each time; the comparison."""
    env = _environment()
    started = time.monotonic()
    subprocess.run(_command(work / f"{algo}-reference", algo, overrides), cwd=ROOT, env=env, check=True,
                   capture_output=True)
    wall = time.monotonic() - started
    run_dir = work / f"{algo}-killed"
    cmd = _command(run_dir, algo, overrides)
    killed, finished_early = 0, False
    while killed < kills and not finished_early:
        # A random moment of the process's life (start-up, collection, updates, evaluation, a checkpoint write):
        # on average wall / kills, so that the kills spread over the whole run.
        deadline = time.monotonic() + rng.uniform(0.0, 2 * wall / kills)
        if kill_when(cmd, lambda: time.monotonic() >= deadline, env):
            killed += 1
        else:
            finished_early = True
    if not finished_early:
        subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True)
    return {"algo": algo, "kills": killed, "resumes": killed, "finished_before_the_last_kill": finished_early,
            "uninterrupted_wall_s": round(wall, 1), **compare_runs(work / f"{algo}-reference", run_dir)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", nargs="+", default=["td3", "dreamerv3"])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "chaos.json")
    parser.add_argument("overrides", nargs="*", default=["train.total_env_steps=512", "train.checkpoint_every=64",
                                                          "train.eval_every=128", "logger.log_every=64"])
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="tb3nav-chaos-") as work:
        results = [chaos(algo, args.kills, Path(work), rng, args.overrides) for algo in args.algos]
    mismatches = sum(r["row_mismatches"] + r["eval_mismatches"] + r["weight_mismatches"] for r in results)
    report = {"runs": results, "mismatches": mismatches, "overrides": args.overrides, "seed": args.seed}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    sys.exit(1 if mismatches else 0)


if __name__ == "__main__":
    main()
