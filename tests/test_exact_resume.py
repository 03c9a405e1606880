"""A run killed with SIGKILL and started again with the same command equals the uninterrupted run, bitwise on CPU:
its metric rows (without the wall-clock ``time/`` keys), its evaluations and its final weights."""

from __future__ import annotations

import subprocess
import sys

import pytest

from benchmarks.chaos import evaluations, kill_when, metric_rows, weight_differences
from conftest import ROOT, compose_config, debug_overrides, subprocess_env
from tb3nav.platform.checkpoint import load_checkpoint
from tb3nav.platform.loop import train
from tb3nav.platform.metrics import read_jsonl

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

    assert kill_when(cmd, past_the_first_checkpoint, env), "the run finished before it was killed"
    killed_at = load_checkpoint(run_dir / "last.pt")["loop"]["env_steps"]
    assert 128 <= killed_at < 384
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert metric_rows(run_dir) == metric_rows(tmp_path / "full")
    assert evaluations(run_dir) == evaluations(tmp_path / "full")
    assert weight_differences(run_dir, tmp_path / "full") == []


class _Killed(BaseException):
    """Stops a run in the middle of a batch, past its last checkpoint (a BaseException: no handler catches it)."""


def test_a_pybullet_kinematic_run_stopped_mid_run_and_restarted_equals_the_uninterrupted_run(tmp_path, monkeypatch):
    """The kinematic PyBullet backend through the loop, in-process (the SIGKILL runs of every algorithm and backend
    are `make chaos`): a run stopped between two checkpoints, with metric rows past the checkpoint on disk, then
    run again, equals the uninterrupted run."""
    from tb3nav.platform import loop

    overrides = ["algo=td3", "env.backend=pybullet", "env.motion=kinematic", "env.num_robots=2",
                 "train.total_env_steps=256", "train.checkpoint_every=128", "train.eval_every=128",
                 "logger.log_every=64"]
    train(compose_config(debug_overrides(tmp_path / "full", *overrides)))
    cfg = compose_config(debug_overrides(tmp_path / "stopped", *overrides))
    learn = loop._learn

    def stop_past_the_checkpoint(run, state, batch):
        if state.env_steps > 192:  # the rows at 192 and the batch of 160 are on disk, the checkpoint is at 128
            raise _Killed
        learn(run, state, batch)

    monkeypatch.setattr(loop, "_learn", stop_past_the_checkpoint)
    with pytest.raises(_Killed):
        train(cfg)
    assert load_checkpoint(tmp_path / "stopped" / "last.pt")["loop"]["env_steps"] == 128
    monkeypatch.setattr(loop, "_learn", learn)
    train(cfg)
    assert metric_rows(tmp_path / "stopped") == metric_rows(tmp_path / "full")
    assert evaluations(tmp_path / "stopped") == evaluations(tmp_path / "full")
    assert weight_differences(tmp_path / "stopped", tmp_path / "full") == []
