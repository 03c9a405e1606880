"""``benchmarks.rerun_agreement`` on a small git repository: a results folder committed three times (the same
run by other code, the same run with a changed evaluation, and a run of another config)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import yaml

from benchmarks.rerun_agreement import config_differences, pairs


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def _commit(repo: Path, message: str) -> str:
    _git(repo, "add", "-A")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", message)
    return _git(repo, "rev-parse", "HEAD")


def _version(repo: Path, code: str, csv: str, config: dict, env_steps: int = 100, start: str | None = None) -> str:
    """Commit a version of ``results/td3/stage1-beams10-seed0`` made by code commit ``code``."""
    folder = repo / "results/td3/stage1-beams10-seed0"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "eval.csv").write_text(csv)
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    summary = {"code_commit": code, "success_rate": csv.count("success") / 2, "env_steps": env_steps, "episodes": 2,
               "init_from": start and {"sha256": start}}
    (folder / "eval.json").write_text(json.dumps(summary))
    return _commit(repo, f"results on {code[:7]}")


def _code(repo: Path, text: str) -> str:
    (repo / "platform").mkdir(exist_ok=True)
    (repo / "platform/loop.py").write_text(text)
    return _commit(repo, "code")


CONFIG = {"seed": 0, "algo": {"name": "td3", "tau": 0.005}, "train": {"total_env_steps": 100, "threads": 1}}


def test_config_differences_ignore_the_keys_outside_the_hash():
    raised = {**CONFIG, "train": {"total_env_steps": 500, "threads": 1}}
    assert config_differences(CONFIG, raised) == []
    assert config_differences(CONFIG, {**CONFIG, "algo": {"name": "td3", "tau": 0.01}}) == ["algo.tau"]
    assert config_differences(CONFIG, {**CONFIG, "added": 1}) == ["added"]


def test_pairs_compare_each_earlier_code_commit_of_the_same_config_and_budget(tmp_path):
    repo = tmp_path
    _git(repo, "init", "-q")
    same, changed, other_config, other_budget, head = (_code(repo, text) for text in "abcde")
    csv = "robot,outcome\n0,success\n1,timeout\n"
    _version(repo, same, csv.replace("timeout", "success"), CONFIG)  # an older version of that code: not compared
    _version(repo, same, csv, CONFIG)
    _version(repo, changed, csv.replace("timeout", "success"), CONFIG, start="a chain link's checkpoint")
    _version(repo, other_config, csv, {**CONFIG, "algo": {"name": "td3", "tau": 0.01}})
    _version(repo, other_budget, csv, CONFIG, env_steps=50)
    _version(repo, head, csv, CONFIG)

    records, not_comparable = pairs("results", repo)

    assert not_comparable == 2
    assert [(r["old_code_commit"], r["eval_csv_identical"]) for r in records] == [(changed[:7], False),
                                                                                  (same[:7], True)]
    assert records[1] == {"folder": "td3/stage1-beams10-seed0", "old_code_commit": same[:7],
                          "new_code_commit": head[:7], "code_files_changed": 1, "old_success": 0.5,
                          "new_success": 0.5, "env_steps": 100, "episodes": 2, "same_start": True,
                          "eval_csv_identical": True}
    assert (records[0]["old_success"], records[0]["same_start"]) == (1.0, False)
