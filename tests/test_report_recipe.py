"""The report recipe: table files, figures, generated docs pages and the README region, from a synthetic tree."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
from hydra import compose, initialize_config_module

from test_platform_report import write_run
from tb3nav.platform.benchmark_page import BenchmarkTable, records_markdown
from tb3nav.platform.files import file_sha256
from tb3nav.platform.study_pages import README_END, README_START, rewrite_region
from tb3nav.recipes.report import ACTION_PROBE, COMPARISON_END, COMPARISON_START, comparison_paragraphs, report

README = f"# title\n\nintro\n\n{README_START}\nold table\n{README_END}\n\n## after\n"


def report_config(tmp_path: Path, *overrides: str):
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        return compose(config_name="report", overrides=[
            f"results_root={tmp_path / 'results'}", f"docs_dir={tmp_path / 'docs'}",
            f"readme={tmp_path / 'README.md'}", "resamples=500", *overrides])


def test_rewrite_region_is_idempotent_and_keeps_the_rest():
    once = rewrite_region(README, "| a | b |")
    assert once == rewrite_region(once, "| a | b |")
    assert "old table" not in once and once.startswith("# title\n\nintro\n\n") and once.endswith("## after\n")
    assert once.count(README_START) == 1 and once.count(README_END) == 1


def test_report_writes_every_output_from_a_results_tree(tmp_path):
    (tmp_path / "README.md").write_text(README)
    for seed in range(3):
        write_run(tmp_path / "results", "dreamerv3_small", 1, 360, seed, [(5000, 0.5), (10000, 1.0)])
    write_run(tmp_path / "results", "td3", 4, 10, 0, [(5000, 0.2), (10000, 0.4)])
    (tmp_path / "results" / "bench_learner.json").write_text(json.dumps([{"algo": "sac", "updates_per_s": 60.5}]))
    cfg = report_config(tmp_path)
    cells = report(cfg)
    table = json.loads((tmp_path / "results" / "study" / "table.json").read_text())
    assert len(table) == len(cells) == 48 and sum(c["seeds"] > 0 for c in table) == 2
    dreamer = next(c for c in table if c["algo"] == "DreamerV3" and c["beams"] == 360 and c["stage"] == 1)
    assert dreamer["seeds"] == 3 and dreamer["success_mean"] == 1.0 and dreamer["stale"] is True
    assert dreamer["study_success"] == 1.0 and dreamer["preset"] == "dreamerv3_small"
    for name in ("table.csv", "table.md", "curves-beams10.png", "curves-beams360.png"):
        assert (tmp_path / "results" / "study" / name).is_file(), name
    assert (tmp_path / "results" / "study" / "curves-beams360.png").read_bytes()[:4] == b"\x89PNG"
    results_md = (tmp_path / "docs" / "results.md").read_text()
    assert "100 [100, 100] n=3 · 100 †" in results_md and "curves-beams360.png" in results_md
    benchmarks = (tmp_path / "docs" / "benchmarks.md").read_text()
    assert "| sac | 60.5 |" in benchmarks and "Not measured yet (`make bench-env`)" in benchmarks
    readme = (tmp_path / "README.md").read_text()
    assert "old table" not in readme and "| DreamerV3 (best evaluation) |" in readme
    report(cfg)
    assert (tmp_path / "README.md").read_text() == readme  # the same tree gives the same README


def test_the_comparison_paragraphs_name_each_row_against_the_study(tmp_path):
    (tmp_path / "README.md").write_text(README + f"\n{COMPARISON_START}\nold text\n{COMPARISON_END}\n")
    for seed in range(3):
        write_run(tmp_path / "results", "dreamerv3_small", 1, 360, seed, [(5000, 0.5), (10000, 1.0)])
    write_run(tmp_path / "results", "td3", 4, 10, 0, [(5000, 0.2), (10000, 0.4)])  # the study: 94 %
    write_run(tmp_path / "results", "td3", 5, 10, 0, [(5000, 0.9), (10000, 0.88)])  # the study: 93 %
    # S5's action probe found every action on a bound at most steps; S4's, at fewer than half
    for stage, share in ((4, 0.4), (5, 0.6)):
        folder = tmp_path / "results" / "td3" / f"stage{stage}-beams10-seed0"
        (folder / "policy.pt").write_bytes(f"td3 s{stage}".encode())
        (folder / ACTION_PROBE).write_text(json.dumps({"share_all_on_bounds": share,
                                                       "policy_sha256": file_sha256(folder / "policy.pt")}))
    cells = report(report_config(tmp_path))
    text = comparison_paragraphs(cells)
    ten, three_sixty = text.split("\n\n")
    assert ten.startswith("**10 beams, against the study.**") and three_sixty.startswith("**360 beams")
    assert "TD3 (final evaluation, 1 seed): 64 % against the study's 94 % over 2 of 6 stages; below it on S4 " \
           "(40 vs 94); within 10 points on 1; still rising at the budget on S4; actions saturated on the action " \
           f"bounds ({ACTION_PROBE}) on S5; stale (†): S4, S5." in ten
    assert "DDPG: no runs yet." in ten and "SAC: no runs yet." in three_sixty
    assert "DreamerV3 (best evaluation, 3 seeds): 100 % against the study's 100 % over 1 of 6 stages; within 10 " \
           "points on 1; the study's figure inside our 95 % interval on 1 of 1; stale (†): S1." in three_sixty
    readme = (tmp_path / "README.md").read_text()
    assert "old text" not in readme and text in readme


def test_report_refuses_a_readme_without_markers_and_writes_nothing(tmp_path):
    (tmp_path / "README.md").write_text("# no markers\n")
    write_run(tmp_path / "results", "sac", 1, 10, 0, [(5000, 1.0)])
    with pytest.raises(ValueError, match="readme: .* has no <!-- results:start -->"):
        report(report_config(tmp_path))
    assert not (tmp_path / "results" / "study").exists() and not (tmp_path / "docs").exists()


@pytest.mark.parametrize("content, expected", [
    (None, "Not measured yet (`make x`)."),
    ("{not json", "is not valid JSON"),
    ('"a string"', "holds no records"),
    ('{"records": [{"n": 1, "rate": 2.5}, {"n": 2, "rate": 3.5}]}', "| 2 | 3.5 |"),
    ('{"n": 1, "nested": {"a": 1}}', "| 1 |"),
    ('{"seconds": 8, "stages": [{"n": 1, "d": {"rate": 0.5}}]}', "| 1 | 0.5 |"),
])
def test_benchmark_pages_tolerate_missing_and_other_shapes(tmp_path, content, expected):
    path = tmp_path / "bench.json"
    if content is not None:
        path.write_text(content)
    assert expected in records_markdown(path, BenchmarkTable(file="bench.json", title="x", command="make x",
                                                             columns=["n", "rate", "d.rate"]))


def test_the_action_probe_is_redone_when_the_policy_is_another(tmp_path, monkeypatch):
    # A run exported again (trained on to a larger budget, or the same cell made again by newer code at the same env
    # steps) brings a new policy.pt; a probe names the sha256 of the policy it rolled out, so the old one goes.
    import tb3nav.recipes.report as report_recipe

    probed = []
    monkeypatch.setattr(report_recipe, "probe_actions", lambda policy, out: probed.append(Path(out).parent.name))
    folders = {}
    for name, probed_policy in (("current", b"policy"), ("replaced", b"the policy before"), ("none", None)):
        folder = folders[name] = tmp_path / name
        folder.mkdir()
        (folder / "policy.pt").write_bytes(probed_policy or b"")
        if probed_policy is not None:
            (folder / ACTION_PROBE).write_text(json.dumps({"policy_sha256": file_sha256(folder / "policy.pt"),
                                                           "share_all_on_bounds": 1.0}))
        (folder / "policy.pt").write_bytes(b"policy")

    cell = SimpleNamespace(folders=[str(folders["replaced"])])
    assert not report_recipe.saturated(cell)  # a probe of another policy does not count
    report_recipe.probe_missing_actions([SimpleNamespace(folders=[str(f) for f in folders.values()])])
    assert sorted(probed) == ["none", "replaced"]

def test_a_best_of_row_gives_its_picked_policies_on_fresh_episodes(tmp_path, monkeypatch):
    # The DreamerV3 row (the study's best-of rule) names the mean of fresh_eval.json beside the best-of figure; the
    # report writes the missing ones of best-of cells only, and a fresh evaluation of a replaced policy goes.
    import tb3nav.recipes.report as report_recipe
    from tb3nav.recipes.fresh_eval import FRESH_EVAL, picked_policy

    (tmp_path / "README.md").write_text(README + f"\n{COMPARISON_START}\n{COMPARISON_END}\n")
    curves = [[(5000, 0.9), (10000, 0.8)], [(5000, 0.7), (10000, 0.9)]]
    folders = [write_run(tmp_path / "results", "dreamerv3_small", 2, 360, seed, curve)
               for seed, curve in enumerate(curves)]
    model_free = write_run(tmp_path / "results", "td3", 2, 360, 0, [(5000, 0.2)])
    # exported before best_policy.pt was: its best evaluation's networks are gone, so nothing is picked
    legacy = write_run(tmp_path / "results", "dreamerv3_small", 3, 360, 0, [(5000, 0.9), (10000, 0.5)])
    for folder in (*folders, model_free, legacy):
        (folder / "policy.pt").write_bytes(folder.name.encode())
    (folders[0] / "best_policy.pt").write_bytes(b"the best evaluation's policy")  # picked over policy.pt

    evaluated = []

    def fake_fresh(folder, episodes=100):
        picked = picked_policy(folder)
        rate = {0: 0.7, 1: 0.6}[int(folder.name[-1])]
        (folder / f"{FRESH_EVAL}.json").write_text(json.dumps(
            {"success_rate": rate, "checkpoint": picked.name, "policy_sha256": file_sha256(picked)}))
        evaluated.append(folder.name)

    monkeypatch.setattr(report_recipe, "fresh_evaluation", fake_fresh)
    cfg = report_config(tmp_path)
    report(cfg)
    assert evaluated == ["stage2-beams360-seed0", "stage2-beams360-seed1"]  # not TD3's (the final-rule row)
    readme = (tmp_path / "README.md").read_text()
    assert ("the study's figure inside our 95 % interval on 0 of 1; the picked policies on fresh episodes "
            f"({FRESH_EVAL}.json): 65 % over 1 stage (S2 65)") in readme
    assert not (legacy / f"{FRESH_EVAL}.json").exists()
    report(cfg)
    assert len(evaluated) == 2  # both are of their present policies
    (folders[1] / "policy.pt").write_bytes(b"trained on")
    report(cfg)
    assert evaluated[2:] == ["stage2-beams360-seed1"]
