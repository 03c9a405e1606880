"""Exporting a finished run to results/, the study's cells over seeds, staleness by code commit."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import yaml

from conftest import LINEAR_STEERING_CFG, compose_config, debug_overrides
from tb3nav.platform.loop import train
from tb3nav.platform.provenance import code_state, continued_code_state
from tb3nav.platform.report import (
    Cell,
    StudyConfig,
    bootstrap_ci,
    build_cells,
    collect_runs,
    export_run,
    first_reaching,
    mean_curve,
    read_run,
    stale_reason,
)
from tb3nav.platform.study_tables import cell_text, reach_table, success_table

STUDY = StudyConfig(
    algorithms={"SAC": ["sac"], "DreamerV3": ["dreamerv3", "dreamerv3_small"]},
    best_of_evaluations=["DreamerV3"],
    success={10: {"SAC": [99, 89, 96], "DreamerV3": [100, 99, 99]},
             360: {"SAC": [100, 80, 100], "DreamerV3": [100, 100, 100]}},
)


def write_run(root: Path, preset: str, stage: int, beams: int, seed: int, curve: list[tuple[int, float]], *,
              folder: str | None = None, exported_at: str | None = None, **summary) -> Path:
    """A results folder as export_run leaves it: eval.json, metrics.jsonl (evaluation rows), config.yaml."""
    out = root / (folder or preset) / f"stage{stage}-beams{beams}-seed{seed}"
    out.mkdir(parents=True)
    rows = [{"train/env_steps": step, "eval/success_rate": rate} for step, rate in curve]
    (out / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    record = {"success_rate": curve[-1][1], "env_steps": curve[-1][0], "episodes": 100, **summary}
    if exported_at:
        record["exported_at"] = exported_at
    (out / "eval.json").write_text(json.dumps(record))
    config = {"env": {"stage": str(stage), "beams": beams}, "algo": {"name": preset}, "seed": seed}
    (out / "config.yaml").write_text(yaml.safe_dump(config))
    return out


def git(repo: Path, *args: str) -> str:
    done = subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                          capture_output=True, text=True, check=True)
    return done.stdout.strip()


@pytest.fixture
def code_repo(tmp_path) -> Path:
    """A git repository with envs/, modules/, platform/ and a docs file, one commit."""
    repo = tmp_path / "repo"
    for name in ("envs/env.py", "modules/net.py", "platform/loop.py", "docs/notes.md"):
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        (repo / name).write_text("v1\n")
    git(repo, "init", "-q")
    git(repo, "add", ".")
    git(repo, "commit", "-qm", "first")
    return repo


# ----------------------------------------------------------------------------------------------------- export


def test_export_run_writes_the_results_folder_with_its_code_commit(tmp_path, code_repo):
    run_dir = tmp_path / "run"
    train(compose_config(debug_overrides(run_dir, "seed=5", "train.eval_every=128"), algo=LINEAR_STEERING_CFG))
    recorded = json.loads((run_dir / "eval.json").read_text())
    assert recorded["code_commit"] == code_state()["commit"]  # the checkout the run ran in, from its start
    # A run that recorded no code (made before the loop recorded it) gets the exporting checkout's.
    for key in ("code_commit", "code_dirty"):
        recorded.pop(key)
    (run_dir / "eval.json").write_text(json.dumps(recorded))
    out = export_run(run_dir, tmp_path / "results", repo=code_repo)
    assert out == tmp_path / "results" / "linear_steering" / "stage1-beams10-seed5"
    for name in ("metrics.jsonl", "eval.json", "eval.csv", "config.yaml", "curve.png"):
        assert (out / name).is_file(), name
    assert (out / "curve.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "eval.json").read_text())
    assert 0 <= summary["success_rate"] <= 1 and summary["episodes"] == 4 and summary["env_steps"] == 512
    assert summary["wall_clock_s"] > 0 and summary["command"]
    assert summary["code_commit"] == git(code_repo, "rev-parse", "HEAD") and summary["code_dirty"] is False
    record = read_run(out, code_repo)
    assert (record.preset, record.stage, record.beams, record.seed) == ("linear_steering", 1, 10, 5)
    assert record.stale is None and record.final_success == summary["success_rate"]


def test_code_state_sees_uncommitted_code_but_not_results(code_repo):
    (code_repo / "results").mkdir()
    (code_repo / "results" / "x.json").write_text("{}")
    assert code_state(code_repo) == {"commit": git(code_repo, "rev-parse", "HEAD"), "dirty": False}
    (code_repo / "modules" / "net.py").write_text("v2\n")
    assert code_state(code_repo)["dirty"] is True
    assert code_state(code_repo, paths=("docs",))["dirty"] is False  # the folders are the caller's
    assert code_state(code_repo.parent) == {"commit": None, "dirty": None}  # not a repository


def test_a_run_resumed_on_other_code_is_marked_dirty(code_repo):
    started = continued_code_state({}, code_repo)
    assert started == {"commit": git(code_repo, "rev-parse", "HEAD"), "dirty": False}
    assert continued_code_state(started, code_repo) == started
    (code_repo / "docs" / "notes.md").write_text("v2\n")
    git(code_repo, "commit", "-qam", "docs only")
    assert continued_code_state(started, code_repo) == started  # docs decide no number
    (code_repo / "modules" / "net.py").write_text("v2\n")
    assert continued_code_state(started, code_repo) == {**started, "dirty": True}  # uncommitted
    git(code_repo, "commit", "-qam", "module change")
    marked = continued_code_state(started, code_repo)
    assert marked == {**started, "dirty": True}
    assert continued_code_state(marked, code_repo) == marked  # once dirty, always dirty


def test_stale_when_code_changed_since_the_commit(code_repo):
    first = git(code_repo, "rev-parse", "HEAD")
    assert stale_reason(first, False, code_repo) is None
    (code_repo / "docs" / "notes.md").write_text("v2\n")
    git(code_repo, "commit", "-qam", "docs only")
    assert stale_reason(first, False, code_repo) is None  # docs decide no number
    (code_repo / "envs" / "env.py").write_text("v2\n")
    git(code_repo, "commit", "-qam", "env change")
    assert "changed since" in stale_reason(first, False, code_repo)
    head = git(code_repo, "rev-parse", "HEAD")
    assert stale_reason(head, False, code_repo) is None
    assert "uncommitted" in stale_reason(head, True, code_repo)
    assert stale_reason(None, None, code_repo) == "no code commit recorded"
    assert "not in this repository" in stale_reason("0" * 40, False, code_repo)


def test_first_reaching_finds_the_first_evaluation_at_target():
    rows = [{"train/env_steps": 1, "eval/success_rate": 0.5}, {"train/env_steps": 2, "train/success_rate": 1.0},
            {"train/env_steps": 3, "eval/success_rate": 0.96}, {"train/env_steps": 4, "eval/success_rate": 1.0}]
    assert first_reaching(rows, 0.9)["train/env_steps"] == 3
    assert first_reaching(rows[:2], 0.9) is None


# -------------------------------------------------------------------------------------------------- bootstrap


def test_bootstrap_of_a_constant_has_zero_width():
    mean, low, high = bootstrap_ci([0.7, 0.7, 0.7, 0.7])
    assert mean == pytest.approx(0.7) and high - low == pytest.approx(0.0, abs=1e-7)


def test_bootstrap_narrows_with_more_seeds_and_covers_the_mean():
    widths = []
    for repeats in (2, 8, 32):
        mean, low, high = bootstrap_ci([0.2, 0.9, 0.5] * repeats, resamples=4000)
        assert low <= mean <= high
        widths.append(high - low)
    assert widths[0] > widths[1] > widths[2] > 0


def test_bootstrap_is_reproducible_by_seed():
    values = [0.1, 0.5, 0.55, 0.9, 1.0]
    assert bootstrap_ci(values, seed=3) == bootstrap_ci(values, seed=3)
    assert bootstrap_ci(values, seed=3) != bootstrap_ci(values, seed=4)
    assert bootstrap_ci([0.4]) == (0.4, None, None) and bootstrap_ci([]) == (None, None, None)


# ------------------------------------------------------------------------------------------------------ cells


def test_cells_from_a_results_tree(tmp_path):
    root = tmp_path / "results"
    for seed, final in enumerate((0.8, 1.0, 0.9)):
        write_run(root, "sac", 2, 360, seed, [(5000, 0.3), (10000, 0.95), (15000, final)])
    # the same seed twice: the newer export counts, the older one is superseded (another preset folder)
    write_run(root, "dreamerv3_small", 1, 10, 0, [(5000, 0.1), (10000, 0.2)], exported_at="2026-01-01T00:00:00Z")
    write_run(root, "dreamerv3_small", 1, 10, 0, [(5000, 0.6), (10000, 1.0), (15000, 0.9)], folder="dreamerv3",
              exported_at="2026-02-01T00:00:00Z")
    write_run(root, "ppo", 1, 10, 0, [(5000, 1.0)])  # not a study algorithm: left out
    (root / "sac" / "variants" / "stage1-beams10-seed0").mkdir(parents=True)  # deeper folders are not cells
    cells = {(c.algo, c.beams, c.stage): c for c in build_cells(collect_runs(root), STUDY, resamples=2000)}
    assert len(cells) == 2 * 2 * 3 and cells[("SAC", 10, 1)].seeds == 0
    assert cells[("SAC", 10, 1)].success_mean is None and cells[("SAC", 10, 1)].study_success == 0.99
    sac = cells[("SAC", 360, 2)]
    assert sac.seeds == 3 and sac.preset == "sac" and sac.success_mean == pytest.approx(0.9)
    assert 0.8 <= sac.ci_low < 0.9 < sac.ci_high <= 1.0
    assert sac.best_success_mean == pytest.approx((0.95 + 1.0 + 0.95) / 3)
    assert sac.reached == 3 and sac.steps_to_reach_mean == 10000 and sac.env_steps == 15000
    assert sac.study_success == 0.8 and sac.study_rule == "final" and sac.stale and sac.stale_seeds == 3
    dreamer = cells[("DreamerV3", 10, 1)]
    assert dreamer.seeds == 1 and dreamer.preset == "dreamerv3_small" and dreamer.study_rule == "best"
    assert dreamer.success_mean == 0.9 and dreamer.best_success_mean == 1.0 and dreamer.ci_low is None
    assert dreamer.folders[0].endswith("dreamerv3/stage1-beams10-seed0") and len(dreamer.superseded) == 1
    assert set(dreamer.to_dict()) >= {"algo", "preset", "beams", "stage", "seeds", "success_mean", "ci_low",
                                      "ci_high", "env_steps", "study_success", "stale"}


def test_mean_curve_averages_the_seeds_where_they_overlap(tmp_path):
    root = tmp_path / "results"
    write_run(root, "sac", 1, 10, 0, [(0, 0.0), (100, 1.0)])
    write_run(root, "sac", 1, 10, 1, [(0, 0.0), (50, 0.0), (100, 0.5)])
    write_run(root, "sac", 1, 10, 2, [(0, 1.0), (50, 1.0)])
    curve = mean_curve(collect_runs(root), resamples=500)
    assert curve["env_steps"] == [0, 50, 100] and curve["seeds"] == [3, 3, 2]
    assert curve["mean"] == pytest.approx([1 / 3, 0.5, 0.75])
    assert all(low <= mean <= high for mean, low, high in zip(curve["mean"], curve["ci_low"], curve["ci_high"]))


# ----------------------------------------------------------------------------------------------------- tables


def cell(stage: int, seeds: int, **fields) -> Cell:
    values = dict(algo="SAC", preset="sac" if seeds else None, beams=10, stage=stage, seeds=seeds,
                  success_mean=None, ci_low=None, ci_high=None, best_success_mean=None, best_ci_low=None,
                  best_ci_high=None, env_steps=None, steps_to_reach_mean=None, reached=0, study_success=0.99,
                  study_rule="final", stale=False, stale_seeds=0)
    return Cell(**{**values, **fields})


def test_tables_show_ours_the_study_s_and_the_mean_over_stages_with_runs():
    cells = [cell(1, 3, success_mean=0.85, ci_low=0.62, ci_high=1.0, best_success_mean=1.0, stale=True,
                  reached=2, steps_to_reach_mean=12345.4),
             cell(2, 1, success_mean=0.5, study_success=0.89),
             cell(3, 0, study_success=0.96)]
    assert cell_text(cells[0], "final") == "85 [62, 100] n=3 · 99 †"
    assert cell_text(cells[0], "best") == "100 n=3 · 99 †" and cell_text(cells[2], "final") == "– · 96"
    lines = success_table(cells, 10, "final").splitlines()
    assert lines[0] == "| algo | S1 | S2 | S3 | mean |" and len(lines) == 3
    assert lines[2].startswith("| SAC (`sac`) | 85 [62, 100] n=3") and lines[2].endswith("| 68 (2 of 3 stages) · 94 |")
    assert reach_table(cells, 10, 0.9).splitlines()[2] == "| SAC | 12,345 (2/3) | never (0/1) | – |"
    assert success_table(cells, 360, "final").splitlines()[0] == "| algo | mean |"  # no row at that beam count


def test_a_results_folder_holds_a_policy_that_reproduces_its_evaluation(tmp_path, code_repo):
    from tb3nav.platform.policy import evaluate_checkpoint

    run_dir = tmp_path / "run"
    # Periodic evaluations before the final one (on the same evaluation env), with fewer robots than training.
    train(compose_config(debug_overrides(run_dir, "seed=3", "train.eval_every=128", "train.eval_num_robots=3",
                                         "train.eval_episodes=7"), algo=LINEAR_STEERING_CFG))
    assert len(list((run_dir / "eval").glob("step*.json"))) == 4
    out = export_run(run_dir, tmp_path / "results", repo=code_repo)
    summary = json.loads((out / "eval.json").read_text())
    again = evaluate_checkpoint(out / "policy.pt", episodes=summary["episodes"], out=tmp_path / "again")
    assert again["env_steps"] == summary["env_steps"]
    for key in ("success_rate", "collision_rate", "timeout_rate", "mean_length", "mean_return"):
        assert again[key] == summary[key], key
    episodes = json.loads((run_dir / "eval.json").read_text())["per_episode"]
    assert json.loads(Path(again["json"]).read_text())["per_episode"] == episodes
