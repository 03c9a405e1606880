"""The best evaluation's policy beside the final one: published only where it beats the final evaluation, of the
same env step as that evaluation, and reproducing it through ``tb3nav-evaluate``'s code path."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import LINEAR_STEERING_CFG, compose_config, debug_overrides
from tb3nav.platform.loop import train
from tb3nav.platform.policy import evaluate_checkpoint
from tb3nav.platform.report import export_run
from tb3nav.recipes.best_policy import (
    BEST_EVAL,
    BEST_POLICY,
    best_evaluation,
    publish_best_policy,
    write_best_policy,
)

SUMMARY_KEYS = ("success_rate", "collision_rate", "timeout_rate", "mean_length", "mean_return")


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> tuple[Path, Path]:
    """A run with four periodic evaluations before its final one, exported: (run dir, results folder)."""
    root = tmp_path_factory.mktemp("best")
    run_dir = root / "run"
    train(compose_config(debug_overrides(run_dir, "seed=3", "train.eval_every=128", "train.eval_num_robots=3",
                                         "train.eval_episodes=7"), algo=LINEAR_STEERING_CFG))
    return run_dir, export_run(run_dir, root / "results")


def test_the_best_policy_reproduces_the_best_evaluation(finished_run):
    run_dir, out = finished_run
    best = best_evaluation(run_dir)
    policy = write_best_policy(run_dir, out, best)
    assert policy == out / BEST_POLICY and json.loads((out / BEST_EVAL).read_text())["env_steps"] == best["env_steps"]
    again = evaluate_checkpoint(policy, episodes=best["episodes"], out=out.parent / "again")
    assert again["env_steps"] == best["env_steps"]
    for key in SUMMARY_KEYS:
        assert again[key] == best[key], key
    periodic = json.loads((run_dir / "eval" / f"step{best['env_steps']:09d}.json").read_text())
    assert json.loads(Path(again["json"]).read_text())["per_episode"] == periodic["per_episode"]


def test_a_best_checkpoint_of_another_step_is_refused_and_leaves_nothing(finished_run):
    run_dir, out = finished_run
    wrong = {**best_evaluation(run_dir), "env_steps": 1}
    (out / BEST_POLICY).unlink(missing_ok=True)
    with pytest.raises(ValueError, match="best.pt is of env step"):
        write_best_policy(run_dir, out, wrong)
    assert not (out / BEST_POLICY).exists()


def test_published_only_where_the_best_beats_the_final(finished_run, tmp_path):
    run_dir, out = finished_run
    best = best_evaluation(run_dir)
    final = json.loads((run_dir / "eval.json").read_text())
    (out / BEST_POLICY).write_bytes(b"older")
    (out / BEST_EVAL).write_text("{}")
    if final["success_rate"] >= best["success_rate"]:  # the final one is the best: the older pair goes
        assert publish_best_policy(run_dir, out) is None
        assert not (out / BEST_POLICY).exists() and not (out / BEST_EVAL).exists()
    # A final evaluation below the best one (a run that peaked before its budget ended) publishes the pair.
    (run_dir / "eval.json").write_text(json.dumps({**final, "success_rate": best["success_rate"] - 0.01}))
    try:
        assert publish_best_policy(run_dir, out) == out / BEST_POLICY
        assert json.loads((out / BEST_EVAL).read_text())["success_rate"] == best["success_rate"]
    finally:
        (run_dir / "eval.json").write_text(json.dumps(final))


def test_the_best_evaluation_is_the_first_of_the_highest(tmp_path):
    (tmp_path / "eval").mkdir()
    for steps, rate in ((100, 0.2), (200, 0.7), (300, 0.7), (400, 0.5)):
        record = {"env_steps": steps, "success_rate": rate, "per_episode": [{"success": True}]}
        (tmp_path / "eval" / f"step{steps:09d}.json").write_text(json.dumps(record))
    best = best_evaluation(tmp_path)
    assert best == {"env_steps": 200, "success_rate": 0.7}
    assert best_evaluation(tmp_path / "none") is None


def test_the_fresh_evaluation_plays_other_episodes_of_the_picked_policy(finished_run):
    from tb3nav.platform.loop import EVAL_SEED_OFFSET
    from tb3nav.recipes.fresh_eval import FRESH_EVAL, FRESH_SEED_OFFSET, fresh_evaluation, fresh_success, picked_policy

    run_dir, out = finished_run
    (out / BEST_POLICY).unlink(missing_ok=True)
    exported = (out / "eval.json").read_text()
    final = json.loads(exported)
    (out / "eval.json").write_text(json.dumps({**final, "success_rate": 1.0}))  # the final evaluation is the best
    assert picked_policy(out) == out / "policy.pt" and fresh_success(out) is None
    summary = fresh_evaluation(out, episodes=7)
    record = json.loads((out / f"{FRESH_EVAL}.json").read_text())
    assert record["seed"] == summary["seed"] == 3 + FRESH_SEED_OFFSET != 3 + EVAL_SEED_OFFSET
    assert record["checkpoint"] == "policy.pt" and record["episodes"] == 7
    assert fresh_success(out) == record["success_rate"]
    periodic = json.loads((run_dir / "eval.json").read_text())["per_episode"]
    assert [e["end_step"] for e in record["per_episode"]] != [e["end_step"] for e in periodic]  # other episodes
    (out / "eval.json").write_text(json.dumps({**final, "success_rate": -1.0}))  # an earlier evaluation is the best
    assert picked_policy(out) is None and fresh_success(out) is None  # and its networks were not kept
    write_best_policy(run_dir, out, best_evaluation(run_dir))  # now they are: the picked one
    assert picked_policy(out) == out / BEST_POLICY and fresh_success(out) is None
    (out / "eval.json").write_text(exported)
