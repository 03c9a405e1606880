"""A run killed with SIGKILL and started again with the same command equals the uninterrupted run, bitwise on CPU:
its metric rows (without the wall-clock ``time/`` keys), its evaluations and its final weights."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from conftest import ROOT, compose_config, debug_overrides, subprocess_env
from tb3nav.platform.checkpoint import load_checkpoint
from tb3nav.platform.loop import train
from tb3nav.platform.metrics import read_jsonl

#: Keys that hold wall-clock time or the command line, the only things a resumed run may change.
WALL_CLOCK_KEYS = ("wall_clock_s", "command")


def metric_rows(run_dir: Path) -> list[dict[str, Any]]:
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in read_jsonl(run_dir / "metrics.jsonl")]


def evaluations(run_dir: Path) -> dict[str, Any]:
    out = {}
    for path in sorted([run_dir / "eval.json", *(run_dir / "eval").glob("*.json")]):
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
    """The entries of the two ``last.pt`` algorithm states that are not bitwise equal."""
    wa, wb = (_flat(load_checkpoint(path / "last.pt")["algorithm"]) for path in (a, b))
    if wa.keys() != wb.keys():
        return sorted(wa.keys() ^ wb.keys())

    def same(x, y):
        if isinstance(x, torch.Tensor):
            return isinstance(y, torch.Tensor) and x.dtype == y.dtype and torch.equal(x, y)
        return x == y

    return [key for key in wa if not same(wa[key], wb[key])]


def compare_runs(reference: Path, other: Path) -> dict[str, int]:
    """Mismatch counts of rows, evaluations and weights (all 0 for equal runs) and how many rows were compared."""
    rows_a, rows_b = metric_rows(reference), metric_rows(other)
    evals_a, evals_b = evaluations(reference), evaluations(other)
    return {
        "rows_compared": max(len(rows_a), len(rows_b)),
        "row_mismatches": sum(x != y for x, y in zip(rows_a, rows_b)) + abs(len(rows_a) - len(rows_b)),
        "eval_mismatches": sum(evals_a.get(key) != evals_b.get(key) for key in evals_a.keys() | evals_b.keys()),
        "weight_mismatches": len(weight_differences(reference, other)),
    }


def kill_when(cmd: list[str], ready, env: dict[str, str], timeout: float = 240) -> None:
    """Start ``cmd``, SIGKILL it as soon as ``ready()`` holds (polled every 10 ms); fails if it ends first."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, f"the run ended before it was killed: {proc.stderr.read().decode()[-3000:]}"
            assert time.monotonic() < deadline, "not ready in time"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.parametrize("algo", ["td3", "dreamerv3"])
def test_a_run_killed_with_sigkill_and_restarted_equals_the_uninterrupted_run(tmp_path, algo):
    overrides = [f"algo={algo}", "train.total_env_steps=384", "train.checkpoint_every=128", "train.eval_every=128",
                 "logger.log_every=64"]
    train(compose_config(debug_overrides(tmp_path / "full", *overrides)))

    run_dir = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tb3nav.recipes.train", *debug_overrides(run_dir, *overrides)]
    env = subprocess_env()

    def past_the_first_checkpoint() -> bool:  # between two checkpoints: an episode and a logging window in flight
        rows = read_jsonl(run_dir / "metrics.jsonl") if (run_dir / "last.pt").exists() else []
        return any(row["train/env_steps"] > 128 for row in rows)

    kill_when(cmd, past_the_first_checkpoint, env)
    killed_at = load_checkpoint(run_dir / "last.pt")["loop"]["env_steps"]
    assert 128 <= killed_at < 384
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert metric_rows(run_dir) == metric_rows(tmp_path / "full")
    assert evaluations(run_dir) == evaluations(tmp_path / "full")
    assert weight_differences(run_dir, tmp_path / "full") == []
