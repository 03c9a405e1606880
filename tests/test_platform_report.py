"""Exporting a finished run to results/ and the results table."""

from __future__ import annotations

import json

from conftest import LINEAR_STEERING_CFG, compose_config, debug_overrides
from tb3nav.platform.loop import train
from tb3nav.platform.report import export_run, first_reaching, results_table


def test_export_run_writes_the_results_folder_and_table(tmp_path):
    run_dir = tmp_path / "run"
    train(compose_config(debug_overrides(run_dir, "seed=5", "train.eval_every=128"), algo=LINEAR_STEERING_CFG))
    out = export_run(run_dir, tmp_path / "results")
    assert out == tmp_path / "results" / "linear_steering" / "stage1-beams10-seed5"
    for name in ("metrics.jsonl", "eval.json", "eval.csv", "config.yaml", "curve.png"):
        assert (out / name).is_file(), name
    assert (out / "curve.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "eval.json").read_text())
    assert 0 <= summary["success_rate"] <= 1 and summary["episodes"] == 4 and summary["env_steps"] == 512
    assert summary["wall_clock_s"] > 0 and summary["command"]
    table = results_table(tmp_path / "results")
    assert table.splitlines()[2].startswith("| linear_steering | stage1-beams10-seed5 |")


def test_first_reaching_finds_the_first_evaluation_at_target():
    rows = [{"train/env_steps": 1, "eval/success_rate": 0.5}, {"train/env_steps": 2, "train/success_rate": 1.0},
            {"train/env_steps": 3, "eval/success_rate": 0.96}, {"train/env_steps": 4, "eval/success_rate": 1.0}]
    assert first_reaching(rows)["train/env_steps"] == 3
    assert first_reaching(rows[:2]) is None
