"""Sweeps through Hydra's launchers (the `[sweep]` extra): a tiny debug grid through joblib (`hydra/launcher=local`)
and through submitit's local executor, every run in its own directory; a sweep run again skips finished runs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import ROOT, subprocess_env
from tb3nav.platform.metrics import read_jsonl

pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="the [sweep] extra is not installed")
pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="the [sweep] extra is not installed")

TINY = ("experiment=debug", "train.total_env_steps=64", "train.eval_every=0", "train.eval_episodes=2",
        "train.checkpoint_every=0", "logger.progress_bar=false")


def _sweep(runs_root, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "tb3nav.recipes.train", "-m", *TINY, f"runs_root={runs_root}", *overrides]
    out = subprocess.run(cmd, cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"{' '.join(cmd)}\n{out.stdout[-3000:]}\n{out.stderr[-5000:]}"
    return out


@pytest.mark.parametrize("launcher", ["local", "submitit_local"])
def test_debug_sweep_runs_every_job_in_its_own_directory(tmp_path, launcher):
    before = {p.name for p in ROOT.iterdir()}
    _sweep(tmp_path, f"hydra/launcher={launcher}", "algo=td3", "seed=0,1")
    assert {p.name for p in ROOT.iterdir()} == before, "the sweep wrote into the working directory"
    assert (tmp_path / "multirun" / "multirun.yaml").is_file()
    for seed in (0, 1):
        run_dir = tmp_path / "td3" / f"stage1-beams10-seed{seed}"
        assert (run_dir / "eval.json").is_file(), f"{run_dir} has no final evaluation"
        assert read_jsonl(run_dir / "metrics.jsonl")[-1]["train/env_steps"] >= 64
        # the command that makes this run again: the job's own overrides, not the launcher's worker command line
        command = json.loads((run_dir / "eval.json").read_text())["command"].split()
        assert command[0] == "tb3nav-train" and f"seed={seed}" in command and "algo=td3" in command, command
        assert not any("," in arg or "hydra/launcher" in arg for arg in command), command


def test_sweep_again_skips_finished_runs(tmp_path):
    _sweep(tmp_path, "hydra/launcher=local", "algo=td3", "seed=0")
    run_dir = tmp_path / "td3" / "stage1-beams10-seed0"
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()}
    out = _sweep(tmp_path, "hydra/launcher=local", "algo=td3", "seed=0")
    assert "already finished" in out.stdout + out.stderr
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()} == before
