"""Smoke tests of the benchmark and demo recipes through their command lines (tiny settings)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

PY = sys.executable
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(args, tmp_path, module=True):
    out = subprocess.run([PY, "-m", *args] if module else [PY, *args], cwd=tmp_path, capture_output=True, text=True,
                         timeout=600, env={"WANDB_MODE": "disabled", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_bench_learner_writes_records(tmp_path):
    out = tmp_path / "learner.json"
    _run([str(BENCHMARKS / "bench_learner.py"), "--algos", "td3,dreamerv3", "--beams", "10", "--preset", "debug",
          "--min-time", "0", "--min-updates", "1", "--threads", "1", "--out", str(out)], tmp_path, module=False)
    records = json.loads(out.read_text())
    assert [r["algo"] for r in records] == ["td3", "dreamerv3"]
    for r in records:
        assert r["updates"] >= 1 and r["updates_per_s"] > 0 and r["transitions_per_update"] > 0
        assert r["omp_wait_policy"] == "PASSIVE"  # set by the benchmark before torch loaded (not in _run's env)
    td3, dreamer = records
    assert td3["transitions_per_update"] == td3["batch_size"]  # single transitions
    assert dreamer["transitions_per_update"] == dreamer["batch_size"] * dreamer["seq_len"]  # sequences


def test_demo_writes_a_picture_per_stage_and_a_gif(tmp_path):
    _run(["tb3nav.recipes.demo_env", "--out", str(tmp_path / "demo"), "--steps", "4", "--beams", "10"], tmp_path)
    pictures = sorted((tmp_path / "demo").glob("stage*.png"))
    assert [p.name for p in pictures] == [f"stage{k}.png" for k in range(1, 7)]
    assert np.asarray(Image.open(pictures[0])).shape == (480, 480, 3)
    gif = Image.open(tmp_path / "demo" / "random_rollout_stage4.gif")
    assert gif.n_frames == 5
