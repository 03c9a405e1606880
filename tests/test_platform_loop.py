"""The training loop: exact update ratio for any N, seeded determinism, resume without gaps, loud bad checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from conftest import LinearSteeringAlgorithm, compose_config, debug_overrides
from tb3nav.platform.checkpoint import CheckpointError, load_checkpoint
from tb3nav.platform.loop import train
from tb3nav.platform.metrics import read_jsonl

_instances: list[LinearSteeringAlgorithm] = []


@pytest.fixture(autouse=True)
def _track_instances(monkeypatch):
    """Keep the algorithm each run builds, to inspect what the loop did to it."""
    original = LinearSteeringAlgorithm.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        _instances.append(self)

    monkeypatch.setattr(LinearSteeringAlgorithm, "__init__", init)
    _instances.clear()
    yield


def _run(run_dir: Path, linear_cfg, *extra: str, algo_extra: dict | None = None) -> dict:
    cfg = compose_config(debug_overrides(run_dir, *extra), algo={**linear_cfg, **(algo_extra or {})})
    return train(cfg)


def _without_time(rows):
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in rows]


@pytest.mark.parametrize(
    "num_robots, ratio, frames_per_batch, prefill",
    [(1, 0.37, 5, 7), (3, 1.5, 16, 40), (5, 0.25, 32, 0), (8, 2 / 3, 24, 30)],
)
def test_update_count_is_the_exact_running_ratio_for_any_num_robots(
    tmp_path, linear_cfg, num_robots, ratio, frames_per_batch, prefill
):
    state = _run(
        tmp_path, linear_cfg,
        f"env.num_robots={num_robots}", f"train.frames_per_batch={frames_per_batch}", "train.total_env_steps=150",
        "train.eval_every=0", "train.final_eval=false", "train.checkpoint_every=0",
        algo_extra={"updates_per_env_step": ratio, "prefill_steps": prefill},
    )
    algo = _instances[0]
    batch = -(-frames_per_batch // num_robots) * num_robots  # rounded up to a multiple of N
    steps = [s for s, _ in algo.collected]
    assert steps == [batch * (i + 1) for i in range(len(steps))]
    expected = lambda s: round((s - prefill) * ratio) if s >= prefill else 0  # noqa: E731
    # updates done before batch i+1 == the running target after batch i
    for (s_prev, _), (_, updates_before_next) in zip(algo.collected, algo.collected[1:]):
        assert updates_before_next == expected(s_prev), (s_prev, updates_before_next)
    assert state["updates"] == algo.updates_done == expected(state["env_steps"])
    assert state["env_steps"] == steps[-1] >= 150


def test_two_seeded_runs_give_identical_metrics(tmp_path, linear_cfg):
    _run(tmp_path / "a", linear_cfg, "seed=3")
    _run(tmp_path / "b", linear_cfg, "seed=3")
    _run(tmp_path / "c", linear_cfg, "seed=4")
    a, b, c = (_without_time(read_jsonl(tmp_path / d / "metrics.jsonl")) for d in "abc")
    assert len(a) > 4 and any("eval/success_rate" in row for row in a)
    assert a == b
    assert a != c  # the seed matters: the comparison above can fail
    # same weights at the end, too
    wa = load_checkpoint(tmp_path / "a" / "last.pt")["algorithm"]["net"]
    wb = load_checkpoint(tmp_path / "b" / "last.pt")["algorithm"]["net"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_run_dir_holds_config_metrics_checkpoints_and_eval(tmp_path, linear_cfg, caplog):
    with caplog.at_level("INFO", logger="tb3nav.platform.loop"):
        state = _run(tmp_path, linear_cfg, "train.total_env_steps=512", "train.eval_gif=true",
                     "train.eval_gif_frames=4")
    # every evaluation is logged (stdout and train.log), the final one with where its eval.json lies
    logged = [r.getMessage() for r in caplog.records if "evaluation at env step" in r.getMessage()]
    assert [m.split(" at ")[0] for m in logged] == ["evaluation", "final evaluation"]
    assert "env step 512" in logged[-1] and "4 episodes, success" in logged[-1]
    assert logged[-1].endswith(str(tmp_path / "eval.json"))
    assert len(list((tmp_path / "eval").glob("*.gif"))) == 2
    for name in ("config.yaml", "metrics.jsonl", "metrics.csv", "last.pt", "best.pt", "eval.json", "eval.csv"):
        assert (tmp_path / name).is_file(), name
    rows = read_jsonl(tmp_path / "metrics.jsonl")
    keys = set().union(*rows)
    for key in ("train/env_steps", "train/episodes", "train/loss", "train/success_rate", "eval/success_rate",
                "eval/collision_rate", "eval/timeout_rate", "time/env_steps_per_s", "time/updates_per_s"):
        assert key in keys, key
    assert all(k.split("/")[0] in ("train", "eval", "time") for k in keys)
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["episodes"] == 4 and summary["env_steps"] == state["env_steps"] == 512
    assert abs(summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"] - 1) < 1e-9
    assert "command" in summary and summary["wall_clock_s"] > 0
    machine = summary["machine"]  # what ran it besides the code
    assert machine["torch"] == torch.__version__.split("+")[0] and machine["threads"] == torch.get_num_threads() >= 1
    assert machine["torchrl"] and machine["cpu"] and machine["cpu_count"] >= 1
    csv_header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert set(csv_header) == keys
    # periodic evaluations at 256 and 512; best.pt is the first best of them
    assert sorted(p.name for p in (tmp_path / "eval").glob("*.json")) == ["step000000256.json", "step000000512.json"]
    best = load_checkpoint(tmp_path / "best.pt")
    evals = [r for r in rows if "eval/success_rate" in r]
    best_row = max(evals, key=lambda r: r["eval/success_rate"])  # max returns the first maximum
    assert best["loop"]["env_steps"] == best_row["train/env_steps"]


@pytest.mark.parametrize("save_buffer", [True, False])
def test_resume_after_interruption_continues_counters_and_metrics(tmp_path, linear_cfg, save_buffer):
    common = ["train.checkpoint_every=128", "logger.log_every=64", f"train.checkpoint_replay_buffer={save_buffer}"]
    _run(tmp_path / "full", linear_cfg, *common, "train.total_env_steps=512")
    # Interrupted run: stops after its checkpoint at 256 ...
    _run(tmp_path / "cut", linear_cfg, *common, "train.total_env_steps=256")
    # ... and, as a run killed between a log write and its next checkpoint would, left a row past it.
    with open(tmp_path / "cut" / "metrics.jsonl", "a") as handle:
        handle.write(json.dumps({"train/env_steps": 320, "train/updates": 999}) + "\n")
        handle.write('{"train/env_steps": 3')  # torn last line
    state = _run(tmp_path / "cut", linear_cfg, *common, "train.total_env_steps=512")
    assert _instances[-1].updates_done == state["updates"]

    full = read_jsonl(tmp_path / "full" / "metrics.jsonl")
    resumed = read_jsonl(tmp_path / "cut" / "metrics.jsonl")
    train_steps = lambda rows: [r["train/env_steps"] for r in rows if "train/episodes" in r]  # noqa: E731
    assert train_steps(resumed) == train_steps(full) == list(range(64, 513, 64))  # no gap, no duplicate
    assert [r["train/env_steps"] for r in resumed if "eval/episodes" in r] == [256, 512]
    assert 999 not in [r["train/updates"] for r in resumed]
    assert (tmp_path / "cut" / "metrics.csv").read_text().count("\n") == len(resumed) + 1
    ratio, prefill = linear_cfg["updates_per_env_step"], linear_cfg["prefill_steps"]
    if save_buffer:  # same data, same update schedule as the uninterrupted run
        assert [r["train/updates"] for r in resumed] == [r["train/updates"] for r in full]
        assert state["updates"] == round((512 - prefill) * ratio)
    else:  # refilled `prefill` steps before updating again, then the same ratio
        assert state["updates"] == round((256 - prefill) * ratio) + round((512 - 256 - prefill) * ratio)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["loop"]["env_steps"] == 512


def test_bad_or_foreign_checkpoint_is_a_clear_error(tmp_path, linear_cfg):
    _run(tmp_path, linear_cfg, "train.total_env_steps=128", "train.eval_every=0", "train.final_eval=false")
    with pytest.raises(CheckpointError, match=r"another config.*lr"):
        _run(tmp_path, linear_cfg, algo_extra={"lr": 0.01})
    with pytest.raises(CheckpointError, match="written by algo 'linear_steering', this command runs algo 'other'"):
        _run(tmp_path, linear_cfg, algo_extra={"name": "other"})
    with pytest.raises(CheckpointError, match="train.resume=false"):
        _run(tmp_path, linear_cfg, "train.resume=false")
    data = (tmp_path / "last.pt").read_bytes()
    (tmp_path / "last.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        _run(tmp_path, linear_cfg)
    torch.save({"something": 1}, tmp_path / "last.pt")
    with pytest.raises(CheckpointError, match="format"):
        _run(tmp_path, linear_cfg)


def test_linear_steering_learns_to_reach_goals(tmp_path, linear_cfg):
    # The loop really trains: the teacher-cloning policy reaches goals on stage 1 after a short run.
    _run(tmp_path, linear_cfg, "train.total_env_steps=1024", "env.max_steps=120", "train.eval_episodes=8",
         "train.eval_every=0", algo_extra={"updates_per_env_step": 0.5})
    trained = json.loads((tmp_path / "eval.json").read_text())
    _run(tmp_path / "untrained", linear_cfg, "train.total_env_steps=1024", "env.max_steps=120",
         "train.eval_episodes=8", "train.eval_every=0", algo_extra={"updates_per_env_step": 0.0})
    untrained = json.loads((tmp_path / "untrained" / "eval.json").read_text())
    assert trained["success_rate"] >= 0.75 > untrained["success_rate"], (trained, untrained)


def test_a_run_stopped_at_its_budget_before_the_final_evaluation_still_gets_it(tmp_path, linear_cfg):
    _run(tmp_path, linear_cfg, "train.total_env_steps=512")
    final = json.loads((tmp_path / "eval.json").read_text())
    rows = read_jsonl(tmp_path / "metrics.jsonl")
    # As if killed after the last checkpoint but before eval.json was written: the restart writes it from the
    # periodic evaluation of that same step, without a second metrics row for it.
    (tmp_path / "eval.json").unlink()
    (tmp_path / "eval.csv").unlink()
    _run(tmp_path, linear_cfg, "train.total_env_steps=512")
    again = json.loads((tmp_path / "eval.json").read_text())
    assert {k: v for k, v in again.items() if k != "command"} == {k: v for k, v in final.items() if k != "command"}
    assert (tmp_path / "eval.csv").is_file()
    assert read_jsonl(tmp_path / "metrics.jsonl") == rows
    # Restarted with a smaller budget than its checkpoint: a fresh final evaluation at the checkpoint's step.
    (tmp_path / "eval.json").unlink()
    (tmp_path / "eval" / "step000000512.json").unlink()
    _run(tmp_path, linear_cfg, "train.total_env_steps=300")
    assert json.loads((tmp_path / "eval.json").read_text())["env_steps"] == 512
