"""A hostile user's commands: every user error prints one line `error: <what>: <problem>; <fix>` on stderr, exits
with status 2 and writes nothing; one run per directory; atomic writes that leave the previous checkpoint usable."""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from benchmarks.error_cases import immutable_flag_works
from conftest import ROOT, compose_config, debug_overrides, one_line_error, snapshot, subprocess_env
from tb3nav.platform.checkpoint import load_checkpoint
from tb3nav.platform.files import atomic_torch_save, atomic_write_text
from tb3nav.platform.loop import train
from tb3nav.platform.rundir import LOCK_NAME, RunDirectory, RunDirError

PY = sys.executable
TRAIN = ["train", "algo=td3", "experiment=debug", "logger=files"]


def _cli(recipe: str, *args: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    """``python -m tb3nav.recipes.<recipe> args...`` in a subprocess (the real command line, its exit status)."""
    return subprocess.run([PY, "-m", f"tb3nav.recipes.{recipe}", *args], cwd=cwd, env=subprocess_env(**env),
                          capture_output=True, text=True, timeout=180)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished TD3 debug run (tiny budget), trained in-process."""
    run_dir = tmp_path_factory.mktemp("finished") / "td3"
    train(compose_config(debug_overrides(run_dir, "algo=td3", "train.total_env_steps=96", "train.eval_every=0",
                                         "train.checkpoint_every=64", "train.eval_episodes=2")))
    return run_dir


@pytest.fixture
def run_copy(finished_run, tmp_path) -> Path:
    copy = tmp_path / "runs" / "td3"
    shutil.copytree(finished_run, copy)
    return copy


@pytest.mark.parametrize("override, expected", [
    ("env.stage=7", "env.stage: unknown stage '7'; known stages are 1, 2, 3, 4, 5, 6"),
    ("env.beams=-3", "env.beams: -3 is not one of 10, 360"),
    ("train.total_env_steps=-1", "train.total_env_steps: -1 is not allowed; it must be an integer >= 1"),
])
def test_a_bad_config_value_is_one_line_and_writes_nothing(cli, tmp_path, override, expected):
    out = cli(*TRAIN, override, cwd=tmp_path)
    one_line_error(out, expected)
    assert list(tmp_path.iterdir()) == []  # no run directory, no .hydra, no log


def test_a_bad_value_on_a_finished_run_leaves_its_record_untouched(cli, run_copy):
    before = snapshot(run_copy)
    out = cli(*TRAIN, f"run_dir={run_copy}", "train.total_env_steps=-1", cwd=run_copy.parent)
    one_line_error(out, "train.total_env_steps: -1 is not allowed; it must be an integer >= 1")
    assert snapshot(run_copy) == before


@pytest.mark.parametrize("override, expected", [
    ("algo=ppo", "algo: unknown option 'ppo'; known options are ddpg, dreamerv3, dreamerv3_small, sac, td3"),
    ("env.beamz=10", "env.beamz: no such field; check its name (--cfg job prints every field), or add a new one "
                     "with +env.beamz=..."),
    ("env.beams=abc", "env.beams: Value 'abc' of type 'str' could not be converted to Integer; give a value of the "
                      "field's type (--cfg job prints every field)"),
])
def test_an_unknown_option_or_field_is_one_line_before_hydra_runs(cli, tmp_path, override, expected):
    one_line_error(cli(*TRAIN, override, cwd=tmp_path), expected)
    assert list(tmp_path.iterdir()) == []


def test_a_sweep_with_an_unknown_option_is_left_to_hydras_own_message(cli, tmp_path):
    out = cli(*TRAIN, "-m", "algo=ppo", cwd=tmp_path)
    assert out.returncode != 0 and "Traceback" not in out.stderr and "ppo" in out.stderr


def test_checkpoint_errors_are_one_line_and_write_nothing(cli, run_copy):
    before = snapshot(run_copy)
    cwd = run_copy.parent
    out = cli(*TRAIN, "algo=sac", f"run_dir={run_copy}", cwd=cwd)
    one_line_error(out, f"checkpoint {run_copy / 'last.pt'}: written by algo 'td3', this command runs algo 'sac'; "
                         "give another run_dir, or algo=td3")
    buffer = next(run_copy.glob("replay_buffer-*.pt"))
    out = cli("evaluate", f"checkpoint={buffer}", cwd=cwd)
    one_line_error(out, f"checkpoint {buffer}: a replay-buffer file, not a checkpoint; give the run's last.pt or "
                         "best.pt")
    missing = run_copy / "nope.pt"
    out = cli("evaluate", f"checkpoint={missing}", cwd=cwd)
    one_line_error(out, f"checkpoint {missing}: no such file; give the path of a last.pt or best.pt written by "
                         "tb3nav-train")
    assert snapshot(run_copy) == before

    last = run_copy / "last.pt"
    last.write_bytes(last.read_bytes()[:5000])
    truncated = snapshot(run_copy)
    for args in (TRAIN + [f"run_dir={run_copy}"], ["evaluate", f"checkpoint={last}"], ["probe_world_model",
                                                                                        f"checkpoint={last}"],
                 ["probe_actions", f"policy={last}"]):
        out = cli(*args, cwd=cwd)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr[-3000:]
        assert out.stderr.startswith(f"error: checkpoint {last}: truncated or corrupt (")
    assert snapshot(run_copy) == truncated


def test_the_real_command_line_exits_2_with_one_line_and_a_traceback_only_with_tb3nav_debug(tmp_path):
    out = _cli(*TRAIN, "env.stage=7", cwd=tmp_path)
    one_line_error(out, "env.stage: unknown stage '7'; known stages are 1, 2, 3, 4, 5, 6")
    out = _cli("params", "env.beams=-3", cwd=tmp_path, TB3NAV_DEBUG="1")
    assert out.returncode != 0 and "Traceback" in out.stderr and "env.beams: -3 is not one of 10, 360" in out.stderr
    assert list(tmp_path.iterdir()) == []


def _immutable(path: Path) -> None:
    if not immutable_flag_works(path):
        pytest.skip("needs root, chattr and a file system with the immutable flag: a chmod does not stop root")
    subprocess.run(["chattr", "+i", str(path)], check=True)


def test_a_read_only_runs_dir_or_an_immutable_run_dir_is_one_line(cli, run_copy, tmp_path):
    runs_root = tmp_path / "readonly"
    runs_root.mkdir()
    before = snapshot(run_copy)
    _immutable(runs_root)
    _immutable(run_copy)
    try:
        out = cli(*TRAIN, f"runs_root={runs_root}", cwd=tmp_path)
        one_line_error(out, f"run_dir {runs_root}/td3/stage1-beams10-seed0: cannot create {runs_root}/td3 "
                             "(Operation not permitted); give a writable runs_root or run_dir")
        out = cli(*TRAIN, f"run_dir={run_copy}", cwd=tmp_path)
        one_line_error(out, f"run_dir {run_copy}: not writable; make it writable (chmod u+w, chattr -i) or give "
                             "another run_dir")
    finally:
        subprocess.run(["chattr", "-i", str(runs_root), str(run_copy)])
    assert list(runs_root.iterdir()) == [] and snapshot(run_copy) == before


def test_a_second_command_on_a_run_dir_in_use_stops_with_the_holders_pid(cli, run_copy):
    before = snapshot(run_copy)
    with open(run_copy / LOCK_NAME, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        out = cli(*TRAIN, f"run_dir={run_copy}", "train.total_env_steps=128", cwd=run_copy.parent)
    one_line_error(out, f"run_dir {run_copy} is in use by pid {os.getpid()}; wait for that run to end, or give "
                         "another run_dir")
    assert snapshot(run_copy) == before


def test_a_lock_left_by_a_dead_process_is_taken_and_a_failed_claim_leaves_nothing(tmp_path):
    run_dir = tmp_path / "a" / "b"
    with pytest.raises(RunDirError, match="in use"):
        with RunDirectory(run_dir):
            with RunDirectory(run_dir):  # a second claim (another open file description) is refused
                pass
    assert not (tmp_path / "a").exists()  # the first claim never started: its directories went with it
    run_dir.mkdir(parents=True)
    (run_dir / LOCK_NAME).write_text("")  # what a killed run leaves: the file, never the lock
    with RunDirectory(run_dir) as claim:
        claim.start()
    assert (run_dir / LOCK_NAME).exists()


def test_an_atomic_write_that_fails_leaves_the_old_file(tmp_path):
    target = tmp_path / "f.txt"
    atomic_write_text(target, "old")

    class Full:
        def __reduce__(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError):
        atomic_torch_save({"x": torch.zeros(1000), "y": Full()}, target)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


def test_a_checkpoint_save_that_raises_leaves_the_previous_checkpoint_usable(tmp_path, monkeypatch, linear_cfg):
    overrides = debug_overrides(tmp_path, "train.checkpoint_every=64", "train.eval_every=0", "train.final_eval=false")
    train(compose_config([*overrides, "train.total_env_steps=64"], algo=linear_cfg))
    before = load_checkpoint(tmp_path / "last.pt")
    real_save = torch.save

    def disk_full(obj, handle, *args, **kwargs):
        real_save(obj, handle, *args, **kwargs)  # most of the bytes reach the temporary file, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device", str(handle.name))

    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(OSError, match="No space left"):
        train(compose_config([*overrides, "train.total_env_steps=128"], algo=linear_cfg))
    monkeypatch.setattr(torch, "save", real_save)
    after = load_checkpoint(tmp_path / "last.pt")
    assert after["loop"] == before["loop"] and not list(tmp_path.glob("*.tmp"))
    assert (tmp_path / after["replay_buffer"]).exists()
    state = train(compose_config([*overrides, "train.total_env_steps=128"], algo=linear_cfg))  # and it resumes
    assert state["env_steps"] == 128
