"""The recipes through their real command lines: every conf/algo/*.yaml trains end to end with the debug
experiment, its checkpoint evaluates, the parameter count prints JSON, and a run killed with SIGKILL resumes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from omegaconf import OmegaConf

from conftest import LINEAR_STEERING_CFG, ROOT, subprocess_env
from tb3nav.platform.checkpoint import load_checkpoint
from tb3nav.platform.files import file_sha256
from tb3nav.platform.policy import evaluate_checkpoint
from tb3nav.platform.metrics import read_jsonl

ALGOS = sorted(p.stem for p in (ROOT / "conf" / "algo").glob("*.yaml"))
PY = sys.executable


def _train_cmd(*overrides: str) -> list[str]:
    return [PY, "-m", "tb3nav.recipes.train", *overrides]


def _run(cmd: list[str], timeout: float = 90, **env: str) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, cwd=ROOT, env=subprocess_env(**env), capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{' '.join(cmd)}\nstdout:\n{out.stdout[-3000:]}\nstderr:\n{out.stderr[-5000:]}"
    return out


_debug_runs: dict[str, Path] = {}
#: the debug runs' ``algo.prefill_steps``, which every debug preset sets to another value: the command line wins
PREFILL = 96


def _debug_run(algo: str, tmp_path_factory) -> Path:
    """Train ``algo`` through the CLI with ``experiment=debug`` once per session, with a command-line ``algo.``
    field that the debug preset also sets (:data:`PREFILL`); its run dir."""
    if algo not in _debug_runs:
        run_dir = tmp_path_factory.mktemp("runs") / algo
        _run(_train_cmd(f"algo={algo}", "experiment=debug", f"algo.prefill_steps={PREFILL}", f"run_dir={run_dir}"),
             timeout=300)
        _debug_runs[algo] = run_dir
    return _debug_runs[algo]


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algo_recipe_trains_end_to_end_with_debug(tmp_path_factory, tmp_path, algo):
    run_dir = _debug_run(algo, tmp_path_factory)
    rows = read_jsonl(run_dir / "metrics.jsonl")
    last = load_checkpoint(run_dir / "last.pt")
    assert last["loop"]["env_steps"] == rows[-1]["train/env_steps"] >= 512
    assert last["loop"]["updates"] > 0 and any(k.startswith("train/loss") for k in set().union(*rows))
    assert (run_dir / "best.pt").is_file() and json.loads((run_dir / "eval.json").read_text())["episodes"] == 4
    assert OmegaConf.load(run_dir / "config.yaml").algo.prefill_steps == PREFILL
    # the checkpoint evaluates (in-process here; the CLI is tested once below)
    summary = evaluate_checkpoint(run_dir / "best.pt", episodes=3, out=tmp_path / "eval_again")
    assert summary["episodes"] == 3


def test_evaluate_cli_on_a_trained_checkpoint(tmp_path_factory, tmp_path):
    run_dir = _debug_run("sac", tmp_path_factory)
    out = _run([PY, "-m", "tb3nav.recipes.evaluate", f"checkpoint={run_dir / 'last.pt'}", "episodes=6",
                f"out={tmp_path / 'ev'}"])
    summary = json.loads(out.stdout[out.stdout.index("{"):])
    assert summary["episodes"] == 6 and summary["env_steps"] == 512
    assert abs(summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"] - 1) < 1e-9
    assert len((tmp_path / "ev.csv").read_text().splitlines()) == 7
    assert json.loads((tmp_path / "ev.json").read_text())["success_rate"] == summary["success_rate"]


def test_params_cli_prints_json(tmp_path):
    out = _run([PY, "-m", "tb3nav.recipes.params", "algo=sac", "env.beams=360"])
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    assert counts["algo"] == "sac" and counts["beams"] == 360
    assert counts["total"] > 0 and all(isinstance(v, int) for k, v in counts.items() if k not in ("algo",))


def test_console_scripts_are_installed():
    bindir = Path(PY).parent
    for name in ("tb3nav-train", "tb3nav-evaluate", "tb3nav-params"):
        assert (bindir / name).exists() or shutil.which(name), name


def test_run_killed_with_sigkill_resumes_from_its_last_checkpoint(tmp_path):
    conf = tmp_path / "conf" / "algo"
    conf.mkdir(parents=True)
    (conf / "linear_steering.yaml").write_text(yaml.safe_dump(LINEAR_STEERING_CFG))
    run_dir = tmp_path / "run"
    total, log_every = 3072, 128
    cmd = _train_cmd("algo=linear_steering", f"hydra.searchpath=[file://{tmp_path / 'conf'}]", "experiment=debug",
                     f"run_dir={run_dir}", f"train.total_env_steps={total}", "train.checkpoint_every=256",
                     f"logger.log_every={log_every}", "train.eval_every=1024", "logger.wandb=true")
    env = subprocess_env(WANDB_MODE="offline")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while not (run_dir / "last.pt").exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint within 90 s"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed_at = load_checkpoint(run_dir / "last.pt")["loop"]
    assert killed_at["env_steps"] < total, "the run finished before it was killed: the test proved nothing"
    wandb_id = killed_at["wandb_id"]

    _run(cmd, timeout=120, WANDB_MODE="offline")  # the same command
    rows = read_jsonl(run_dir / "metrics.jsonl")
    train_steps = [r["train/env_steps"] for r in rows if "train/episodes" in r]
    assert train_steps == list(range(log_every, total + 1, log_every))  # no gap, no duplicate
    assert [r["train/env_steps"] for r in rows if "eval/episodes" in r] == [1024, 2048, 3072]
    final = load_checkpoint(run_dir / "last.pt")["loop"]
    assert final["env_steps"] == total and final["updates"] > killed_at["updates"]
    assert final["wandb_id"] == wandb_id
    runs = list((run_dir / "wandb").glob(f"offline-run-*-{wandb_id}"))
    assert len(runs) == 2  # the resumed wandb run has the same id


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_every_algo_is_deterministic_and_resumes(tmp_path, algo):
    # In-process (no CLI start-up): two seeded debug runs match; a run stopped after its checkpoint at 256 and
    # resumed to 512 logs the same steps as an uninterrupted one.
    from conftest import compose_config, debug_overrides
    from tb3nav.platform.loop import train

    def run(name, *extra):
        train(compose_config(debug_overrides(tmp_path / name, f"algo={algo}", *extra)))
        rows = read_jsonl(tmp_path / name / "metrics.jsonl")
        return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]

    first, second = run("a"), run("b")
    assert first == second
    run("cut", "train.total_env_steps=256")
    resumed = run("cut")
    steps = lambda rows: [r["train/env_steps"] for r in rows]  # noqa: E731
    assert steps(resumed) == steps(first)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["loop"]["env_steps"] == 512


def test_probe_cli_reports_what_the_world_model_keeps(tmp_path_factory, tmp_path):
    run_dir = _debug_run("dreamerv3", tmp_path_factory)
    out = _run([PY, "-m", "tb3nav.recipes.probe_world_model", f"checkpoint={run_dir / 'last.pt'}", "steps=12",
                "num_robots=3", f"out={tmp_path / 'probe.json'}"])
    report = json.loads(out.stdout[out.stdout.index("{"):])
    assert report["steps"] == 36 and report["env_steps"] == load_checkpoint(run_dir / "last.pt")["loop"]["env_steps"]
    for part in ("lidar", "goal_distance", "goal_angle", "prev_action"):
        assert report[part]["r2"] <= 1.0 and report[part]["variance"] >= 0.0
    assert report["kl_nats"] >= 0.0
    assert json.loads((tmp_path / "probe.json").read_text())["kl_nats"] == report["kl_nats"]
    # a model-free checkpoint has nothing to probe: a clear error, not a traceback deep inside
    sac_dir = _debug_run("sac", tmp_path_factory)
    bad = subprocess.run([PY, "-m", "tb3nav.recipes.probe_world_model", f"checkpoint={sac_dir / 'last.pt'}"],
                         cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=90)
    assert bad.returncode != 0 and "has no world model to probe" in bad.stderr


def test_action_statistics_tell_a_constant_actor_on_the_bounds_from_a_spread_one():
    from tb3nav.recipes.probe_actions import action_statistics

    low, high = torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0])
    spinning = torch.tensor([0.0, 1.0]).expand(5, 4, 2)  # v on its lower bound, w on its upper: turning on the spot
    stats = action_statistics(spinning, low, high, tolerance=1e-3)
    assert stats["samples"] == 20 and stats["share_all_on_bounds"] == 1.0
    assert [d["std"] for d in stats["dims"]] == [0.0, 0.0]
    assert (stats["dims"][0]["share_at_low"], stats["dims"][1]["share_at_high"]) == (1.0, 1.0)
    spread = low + (high - low) * torch.rand(200, 2, generator=torch.Generator().manual_seed(0)) * 0.9 + 0.05
    stats = action_statistics(spread, low, high, tolerance=1e-3)
    assert stats["share_all_on_bounds"] == 0.0 and min(d["std"] for d in stats["dims"]) > 0.1


def test_probe_actions_cli_reports_the_policy_actions_and_refuses_bad_input(tmp_path_factory, tmp_path):
    run_dir = _debug_run("td3", tmp_path_factory)
    out = _run([PY, "-m", "tb3nav.recipes.probe_actions", f"policy={run_dir}", "steps=6", "num_robots=2",
                f"out={tmp_path / 'actions.json'}"])
    report = json.loads(out.stdout[out.stdout.index("{"):])
    assert report["samples"] == 12 and report["algo"] == "td3" and len(report["dims"]) == 2
    assert report["policy_sha256"] == file_sha256(report["policy"])  # which policy it describes
    assert [(d["low"], d["high"]) for d in report["dims"]] == [(0.0, 1.0), (-1.0, 1.0)]
    assert all(d["low"] <= d["min"] <= d["mean"] <= d["max"] <= d["high"] for d in report["dims"])
    assert json.loads((tmp_path / "actions.json").read_text())["dims"] == report["dims"]
    bad = subprocess.run([PY, "-m", "tb3nav.recipes.probe_actions", f"policy={run_dir}", "tolerance=0.7",
                          f"out={tmp_path / 'bad.json'}"], cwd=ROOT, env=subprocess_env(), capture_output=True,
                         text=True, timeout=90)
    assert bad.returncode == 2 and "tolerance" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad.json").exists()
