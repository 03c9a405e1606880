"""Smoke tests of the benchmark and demo recipes through their command lines (tiny settings)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]


def _run(args, cwd):
    """``python -m args`` in ``cwd`` (the repo root for the developer tools under benchmarks/)."""
    out = subprocess.run([PY, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=600,
                         env={"WANDB_MODE": "disabled", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_bench_train_writes_runs_and_ratios(tmp_path):
    out = tmp_path / "train.json"
    _run(["benchmarks.bench_train", "--algo", "dreamerv3", "--set", "train.algo_preset=debug", "--env-steps", "200",
          "--eval-episodes", "1", "--repeats", "1", "--variant", "one=seed=0", "--variant", "two=seed=1",
          "--out", str(out)], ROOT)
    result = json.loads(out.read_text())
    assert [(r["variant"], r["repeat"]) for r in result["runs"]] == [("one", 0), ("two", 0)]
    assert all(r["env_steps"] >= 200 and r["env_steps_per_s"] > 0 and r["wall_s"] > 0 for r in result["runs"])
    one, two = result["summary"]["one"], result["summary"]["two"]
    assert one["env_steps_per_s_vs_first"] == 1.0
    assert two["env_steps_per_s_vs_first"] == pytest.approx(two["env_steps_per_s"] / one["env_steps_per_s"], rel=1e-2)


def test_bench_train_rejects_a_malformed_variant(tmp_path):
    out = subprocess.run([PY, "-m", "benchmarks.bench_train", "--variant", "nothing", "--out", str(tmp_path / "x")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--variant: expected NAME=KEY=VALUE" in out.stderr
    assert not (tmp_path / "x").exists()


def test_bench_learner_writes_records(tmp_path):
    out = tmp_path / "learner.json"
    _run(["benchmarks.bench_learner", "--algos", "td3,dreamerv3", "--beams", "10", "--preset", "debug",
          "--min-time", "0", "--min-updates", "1", "--threads", "1", "--no-sb3", "--out", str(out)], ROOT)
    records = json.loads(out.read_text())
    assert [r["algo"] for r in records] == ["td3", "dreamerv3"]
    for r in records:
        assert r["updates"] >= 1 and r["updates_per_s"] > 0 and r["transitions_per_update"] > 0
        assert r["omp_wait_policy"] == "PASSIVE"  # set by the benchmark before torch loaded (not in _run's env)
        assert r["flops_per_update"] > 0 and r["sgemm_gflops"] == max(r["sgemm_gflops_by_size"].values())
        assert r["roofline_ratio"] == pytest.approx(r["s_per_update"] / r["roofline_s"], rel=2e-2)
        assert r["cpu_s_per_update"] > 0 and r["cpu_roofline_ratio"] > 0
        assert "vs_sb3" not in r
    td3, dreamer = records
    assert td3["transitions_per_update"] == td3["batch_size"]  # single transitions
    assert dreamer["transitions_per_update"] == dreamer["batch_size"] * dreamer["seq_len"]  # sequences


def test_bench_learner_matmul_flops_count_the_products():
    from benchmarks.bench_learner import matmul_flops

    a, b = torch.randn(8, 16, requires_grad=True), torch.randn(16, 4)
    # forward a @ b (2*8*16*4) and backward grad_a = g @ b.T (the same count); the elementwise ops are left out
    assert matmul_flops(lambda x: (torch.relu(x @ b) * 3).sum().backward(), a) == 2 * (2 * 8 * 16 * 4)


def test_profile_dreamer_splits_an_update_into_its_pieces(tmp_path):
    from benchmarks.profile_dreamer import PIECES

    out = tmp_path / "profile.json"
    _run(["benchmarks.profile_dreamer", "--algo", "dreamerv3", "--preset", "debug", "--updates", "2",
          "--threads", "1", "--out", str(out)], ROOT)
    (record,) = json.loads(out.read_text())
    assert record["threads"] == 1
    pieces = record["pieces_cpu_s"]
    assert list(pieces) == list(PIECES)
    # Every hook fired: each loss forward, the backward and the optimiser step took time inside the update.
    assert all(pieces[name] > 0 for name in PIECES if name != "rest_of_update")
    assert sum(pieces.values()) == pytest.approx(record["update_cpu_s"], abs=1e-4)
    assert pieces["actor_loss"] < record["update_cpu_s"] and pieces["rest_of_update"] > -1e-3
    assert 0 < record["matmul_share"] < 1 and record["aten_calls"] > 0
    times = [op["self_cpu_s"] for op in record["top_ops"]]
    assert times == sorted(times, reverse=True) and "compiled_networks" not in record


@pytest.mark.parametrize("option, error", [
    (["--algo", "sac"], "--algo: 'sac' is not a DreamerV3 config; allowed: dreamerv3, dreamerv3_small"),
    (["--threads", "1,x"], "--threads: '1,x'; allowed: integers >= 1, comma-separated"),
])
def test_profile_dreamer_refuses_bad_options_in_one_line(tmp_path, option, error):
    out = subprocess.run([PY, "-m", "benchmarks.profile_dreamer", *option, "--out", str(tmp_path / "p.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.strip().splitlines() == [f"error: {error}"]
    assert not (tmp_path / "p.json").exists()


@pytest.mark.slow  # a cold Inductor compile of the 13 networks takes minutes on two cores
def test_compiled_networks_update_as_the_eager_ones():
    from benchmarks.profile_dreamer import build_learners, compare_compiled, register_configs

    register_configs()
    _, (eager, compiled), replay = build_learners("dreamerv3", 10, num_robots=8, preset="debug", copies=2)
    result = compare_compiled(eager, compiled, replay, updates=1)
    assert result["networks"] >= 10 and result["first_update_max_rel_diff"] < 1e-5

@pytest.mark.parametrize("name", ["sac", "td3"])
def test_sb3_reference_trains_at_the_given_sizes(name):
    pytest.importorskip("stable_baselines3")
    from benchmarks.sb3_reference import make_sb3_learner

    cfg = SimpleNamespace(actor_hidden=[16, 8], critic_hidden=[16, 8], batch_size=32, gamma=0.99, tau=0.005,
                          critic_lr=1e-3, num_critics=2, actor_delay=2, policy_noise=0.2, noise_clip=0.5)
    train, policy = make_sb3_learner(name, cfg, 14, [0.0, -1.0], [1.0, 1.0], with_policy=True)
    before = [p.detach().clone() for p in policy.parameters()]
    train(2)
    widths = [m.out_features for m in policy.actor.modules() if isinstance(m, torch.nn.Linear)]
    assert widths[:2] == [16, 8] and any(not torch.equal(a, b) for a, b in zip(before, policy.parameters()))


def test_demo_writes_a_picture_per_stage_and_a_gif(tmp_path):
    _run(["benchmarks.demo_env", "--out", str(tmp_path / "demo"), "--steps", "4", "--beams", "10"], ROOT)
    pictures = sorted((tmp_path / "demo").glob("stage*.png"))
    assert [p.name for p in pictures] == [f"stage{k}.png" for k in range(1, 7)]
    assert np.asarray(Image.open(pictures[0])).shape == (480, 480, 3)
    gif = Image.open(tmp_path / "demo" / "random_rollout_stage4.gif")
    assert gif.n_frames == 5


def test_bench_env_measures_a_case_and_lists_the_grid():
    from benchmarks import bench_env

    case = {"backend": "tensor", "motion": "kinematic", "stage": "1", "beams": 10, "robots": 2}
    out = _run(["benchmarks.bench_env", "--worker", json.dumps(case), "--min-time", "0.01", "--repeats", "2"], ROOT)
    record = json.loads(out.stdout.strip().splitlines()[-1])
    assert {k: record[k] for k in case} == case and record["robot_steps_per_s"] > 0 and len(record["windows"]) == 2
    cases = bench_env.grid(quick=False)
    pybullet = {(c["motion"], c["beams"], c["robots"]) for c in cases if c["backend"] == "pybullet"}
    assert pybullet == {(m, b, n) for m in ("kinematic", "dynamic") for b in (10, 360) for n in (1, 8, 32, 128)}
    tensor = {(c["stage"], c["robots"]) for c in cases if c["backend"] == "tensor"}
    assert {("4", 4096), ("6", 4096)} <= tensor
    assert all(c in cases for c in bench_env.BASELINE_CASES)


def test_bench_env_import_root_points_tb3nav_at_another_tree(tmp_path):
    """What --baseline runs on: ``tb3nav`` assembled from a tree's package-dir mapping wins over the installed one."""
    from benchmarks import bench_env

    path = bench_env.import_root(ROOT, tmp_path / "path")
    out = subprocess.run([PY, "-c", "import tb3nav.envs.nav_env as m; print(m.__file__)"], capture_output=True,
                         text=True, env={"PYTHONPATH": str(path), "PATH": "/usr/bin:/bin"}, cwd=tmp_path, check=True)
    assert Path(out.stdout.strip()).is_relative_to(path / "tb3nav" / "envs")
