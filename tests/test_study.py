"""`make study` / `make study-quick` (tb3nav.recipes.study): the grids of conf/study_grid/ cover what issue 18 asks
(48 cells, three DreamerV3 seeds at 360 beams, at most 100k env steps, stages 5 and 6 inside the 4 -> 5 -> 6 chain,
two joblib jobs of one thread), every grid composes into valid runs, a chain's finished link outlives a lost
runs_root through its results folder, and the launcher, the curriculum, the export and the report compose end to
end (a one-chain grid, `slow`)."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from conftest import compose_config
from tb3nav.platform.curriculum import curriculum_links, train_curriculum
from tb3nav.platform.files import file_sha256
from tb3nav.platform.report import export_run
from tb3nav.recipes.report import ACTION_PROBE
from tb3nav.recipes.study import (StudyRunConfig, chained_stages, finished_runs, publish_links, restore_links,
                                  run_study)

STUDY_ROWS = {"dreamerv3_small": "DreamerV3", "dreamerv3": "DreamerV3", "sac": "SAC", "td3": "TD3", "ddpg": "DDPG"}


def _study_config(grid: str, *overrides: str) -> StudyRunConfig:
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        return OmegaConf.to_object(compose("study_run", overrides=[f"study_grid={grid}", *overrides]))


def _jobs(options: StudyRunConfig, grid: str) -> list[list[str]]:
    """Every job of one grid: its overrides, one value per key (the product a basic sweeper launches)."""
    parsed = OverridesParser.create().parse_overrides([*options.jobs, *options.grids[grid]])
    choices = [[f"{o.get_key_element()}={value}" for value in o.sweep_string_iterator()] if o.is_sweep_override()
               else [f"{o.get_key_element()}={o.get_value_element_as_str()}"] for o in parsed]
    return [list(job) for job in itertools.product(*choices)]


def _runs(options: StudyRunConfig) -> list[dict]:
    """``{row, beams, stage, seed, budget, chain}`` of every run of every grid (a chain: one run per link)."""
    runs = []
    for grid in options.grids:
        for job in _jobs(options, grid):
            values = dict(item.split("=", 1) for item in job if not item.startswith("hydra"))
            chain = [int(s) for s in values["train.curriculum"].strip("[]").split(",")]
            for stage in chain:
                runs.append({"row": STUDY_ROWS[values["algo"]], "beams": int(values.get("env.beams", 10)),
                             "stage": stage, "seed": int(values.get("seed", 0)), "chain": chain,
                             "budget": int(values["train.total_env_steps"])})
    return runs


def test_the_full_grid_is_the_studys_table_at_its_budget():
    options = _study_config("full")
    assert {"hydra/launcher=local", "hydra.launcher.n_jobs=2", "train.threads=1"} <= set(options.jobs)
    runs = _runs(options)
    cells = {(r["row"], r["beams"], r["stage"]) for r in runs}
    assert cells == {(row, beams, stage) for row in ("DDPG", "SAC", "TD3", "DreamerV3") for beams in (10, 360)
                     for stage in range(1, 7)}
    for stage in range(1, 7):
        assert {r["seed"] for r in runs if (r["row"], r["beams"], r["stage"]) == ("DreamerV3", 360, stage)} \
            == {0, 1, 2}
    assert max(r["budget"] for r in runs) <= 100_000
    assert all(r["chain"] == [4, 5, 6] for r in runs if r["stage"] >= 4), "stages 5 and 6 continue the chain"
    assert len(runs) == len({(r["row"], r["beams"], r["stage"], r["seed"]) for r in runs}), "a run twice"


def test_hydra_deletion_leaves_one_grid_of_the_full_study():
    # docs/training.md: `make study ARGS="'~grids.model_free' ..."` trains DreamerV3's long runs only
    options = _study_config("full", "~grids.model_free", "~grids.dreamerv3_beams10", "~grids.dreamerv3_beams360_s1")
    assert list(options.grids) == ["dreamerv3_beams360_long"]
    runs = _runs(options)
    assert [(r["stage"], r["seed"]) for r in runs] == [(stage, seed) for seed in (0, 1, 2) for stage in (4, 5, 6)] \
        + [(3, 0), (3, 1), (3, 2), (2, 0), (2, 1), (2, 2)]  # the chains first: the two workers end together
    assert {(r["row"], r["beams"], r["budget"]) for r in runs} == {("DreamerV3", 360, 100_000)}


def test_the_quick_grid_is_two_stages_two_algorithms_two_seeds_under_runs():
    options = _study_config("quick")
    runs = _runs(options)
    assert {r["row"] for r in runs} == {"TD3", "DreamerV3"} and {r["seed"] for r in runs} == {0, 1}
    assert {r["stage"] for r in runs} == {4, 5} and all(r["chain"] == [4, 5] for r in runs)
    assert Path(options.runs_root).parts[0] == "runs" and Path(options.results_root).parts[0] == "runs"
    assert {"docs_dir=null", "readme=null"} <= set(options.report)


@pytest.mark.parametrize("grid", ["full", "quick"])
def test_every_grid_composes_into_valid_runs(grid):
    options = _study_config(grid)
    for name in options.grids:
        jobs = _jobs(options, name)
        for job in (jobs[0], jobs[-1]):  # the first and last of the product: every key's first and last value
            links = curriculum_links(compose_config([item for item in job if not item.startswith("hydra")]))
            assert [link.train.init_from is not None for link in links] == [False] + [True] * (len(links) - 1)


def test_the_chained_stages_are_every_link_but_a_chains_last():
    assert chained_stages(_study_config("full")) == {4, 5}
    assert chained_stages(_study_config("quick")) == {4}


def test_a_lost_runs_root_gives_back_the_finished_link_and_the_next_link_starts_from_the_same_checkpoint(tmp_path):
    options = StudyRunConfig(runs_root=str(tmp_path / "runs"), results_root=str(tmp_path / "results"),
                             grids={"tiny": ["algo=td3", "train.curriculum=[4,5]"]})
    overrides = ["experiment=debug", "logger=files", "logger.progress_bar=false", "train.total_env_steps=128",
                 "train.eval_every=0", "train.eval_episodes=2", "train.checkpoint_every=0", "algo=td3",
                 "train.curriculum=[4,5]", f"runs_root={options.runs_root}"]
    first, second = (tmp_path / "runs" / "td3" / f"stage{stage}-beams10-seed0" for stage in (4, 5))
    train_curriculum(compose_config(overrides))
    runs = finished_runs(options.runs_root)
    assert publish_links(options, runs) == [], "nothing is published before the export made the results folders"
    for run_dir in runs:
        export_run(run_dir, options.results_root)
    published = tmp_path / "results" / "td3" / "stage4-beams10-seed0" / "last.pt"
    assert publish_links(options, runs) == [published], "the last link starts no other: not published"
    assert file_sha256(published) == file_sha256(first / "last.pt") and publish_links(options, runs) == []
    before = json.loads((second / "eval.json").read_text())

    shutil.rmtree(options.runs_root)  # the machine is lost; the results tree was committed
    assert restore_links(options) == [first] and restore_links(options) == []
    assert finished_runs(options.runs_root) == [], "a given-back link is not exported again"
    train_curriculum(compose_config(overrides))
    assert file_sha256(first / "last.pt") == file_sha256(published), "link 1 trained again"
    after = json.loads((second / "eval.json").read_text())
    assert after["init_from"]["sha256"] == before["init_from"]["sha256"] == file_sha256(published)
    assert after["per_episode"] == before["per_episode"], "link 2 is the run it was"

    stale = json.loads((published.parent / "eval.json").read_text()) | {"code_commit": "0" * 40}
    (published.parent / "eval.json").write_text(json.dumps(stale))
    shutil.rmtree(options.runs_root)
    assert restore_links(options) == [], "a link of other code is trained again, not given back"


@pytest.mark.slow
def test_the_study_path_trains_a_chain_through_joblib_then_exports_and_reports(tmp_path):
    quick = _study_config("quick")
    tiny = {"train.total_env_steps": "64", "train.eval_every": "0", "train.eval_episodes": "2"}
    jobs = [f"{key}={tiny[key]}" if key in tiny else item for item in quick.jobs for key in [item.split("=")[0]]]
    options = StudyRunConfig(runs_root=str(tmp_path / "runs"), results_root=str(tmp_path / "results"), jobs=jobs,
                             grids={"tiny": ["algo=td3", "train.curriculum=[4,5]"]}, report=quick.report)
    assert run_study(options) == 0
    assert [p.name for p in finished_runs(tmp_path / "runs")] == ["stage4-beams10-seed0", "stage5-beams10-seed0"]
    results = tmp_path / "results" / "td3"
    link = json.loads((results / "stage5-beams10-seed0" / "eval.json").read_text())
    assert link["init_from"]["path"] == str(tmp_path / "runs" / "td3" / "stage4-beams10-seed0" / "last.pt")
    assert (results / "stage5-beams10-seed0" / "policy.pt").is_file()
    assert [p.parent.name for p in results.glob("*/last.pt")] == ["stage4-beams10-seed0"], "link 1 published"
    probe = json.loads((results / "stage5-beams10-seed0" / ACTION_PROBE).read_text())  # the report probed its policy
    assert probe["algo"] == "td3" and probe["samples"] == 64 * 8
    assert probe["policy_sha256"] == file_sha256(results / "stage5-beams10-seed0" / "policy.pt")
    cells = json.loads((tmp_path / "results" / "study" / "table.json").read_text())
    filled = {(c["algo"], c["stage"]) for c in cells if c["seeds"]}
    assert filled == {("TD3", 4), ("TD3", 5)}
    # train=false lands what is finished (export, the link's checkpoint, report) and trains nothing
    (results / "stage4-beams10-seed0" / "last.pt").unlink()
    options.train, options.jobs = False, [item.replace("=64", "=128") for item in jobs]
    assert run_study(options) == 0
    assert (results / "stage4-beams10-seed0" / "last.pt").is_file(), "link 1 published again"
    assert json.loads((results / "stage5-beams10-seed0" / "eval.json").read_text())["env_steps"] == link["env_steps"]


def test_the_readme_states_the_full_grids_budgets():
    # The README's sentence on budgets is typed by hand: it must say what conf/study_grid/full.yaml runs.
    runs = _runs(_study_config("full"))  # every seed's run, so that no seed's budget hides behind another's
    assert {r["budget"] for r in runs if r["row"] != "DreamerV3"} == {20_000}
    long = {(r["row"], r["beams"], r["stage"]) for r in runs if r["budget"] == 100_000}
    assert long == {("DreamerV3", 360, stage) for stage in range(2, 7)}
    assert {r["budget"] for r in runs if r["row"] == "DreamerV3" and (r["row"], r["beams"], r["stage"]) not in long} \
        == {30_000}
    readme = " ".join((Path(__file__).parents[1] / "README.md").read_text().split())
    assert ("Budgets, in env steps per run: SAC, TD3 and DDPG 20,000; DreamerV3 30,000, and 100,000 on stages 2 to 6 "
            "at 360 beams") in readme
