"""Warm start (`train.init_from`) and curriculum chains (`train.curriculum`) on DreamerV3 and TD3: a 2-link debug
chain (stage 4 -> 5), each link its own run starting from the previous link's final weights, exported like any run;
a run again skips finished links; a checkpoint in the run directory wins over init_from; a checkpoint of another
algorithm or other shapes is one line `error: train.init_from: ...`, exit 2, nothing written."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

from conftest import compose_config, one_line_error, snapshot
from tb3nav.platform.checkpoint import load_checkpoint
from tb3nav.platform.config import ConfigError
from tb3nav.platform.curriculum import curriculum_links, train_curriculum
from tb3nav.platform.files import file_sha256
from tb3nav.platform.loop import build_run, train
from tb3nav.platform.report import export_run
from tb3nav.platform.warm_start import warm_start

TINY = ["experiment=debug", "logger=files", "logger.progress_bar=false", "train.total_env_steps=128",
        "train.eval_every=0", "train.eval_episodes=2", "train.checkpoint_every=0"]


def _chain_cfg(root: Path, algo: str, *extra: str):
    return compose_config([*TINY, f"runs_root={root}", f"algo={algo}", "train.curriculum=[4,5]", *extra])


@pytest.fixture(scope="module", params=["td3", "dreamerv3"])
def chain(request, tmp_path_factory) -> tuple[str, Path, Path, Path]:
    """A finished 2-link chain (stage 4 -> 5) of the debug preset: ``(algo, root, link 1 dir, link 2 dir)``."""
    algo, root = request.param, tmp_path_factory.mktemp(f"chain-{request.param}")
    train_curriculum(_chain_cfg(root, algo))
    return algo, root, root / algo / "stage4-beams10-seed0", root / algo / "stage5-beams10-seed0"


def _same(a: Any, b: Any) -> bool:
    """Equal nested state dicts (tensors compared by value)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape \
            and torch.equal(a.cpu(), b.cpu())
    if isinstance(a, dict) and isinstance(b, dict):
        return set(a) == set(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)  # nan == nan


def test_each_link_is_its_own_run_started_from_the_previous_links_final_checkpoint(chain, tmp_path):
    algo, _, first, second = chain
    link = load_checkpoint(second / "last.pt")
    assert link["loop"]["env_steps"] == 128, "the link's counters are its own, not the source's continued"
    assert link["config"]["env"]["stage"] == "5" and link["config"]["train"]["init_from"] == str(first)
    recorded = json.loads((second / "eval.json").read_text())["init_from"]
    assert recorded["path"] == str(first / "last.pt") and recorded["sha256"] == file_sha256(first / "last.pt")
    assert (recorded["stage"], recorded["env_steps"], recorded["optimizers"]) == ("4", 128, False)
    assert "init_from" not in json.loads((first / "eval.json").read_text())
    exported = export_run(second, tmp_path / "results")
    assert exported == tmp_path / "results" / algo / "stage5-beams10-seed0"
    assert json.loads((exported / "eval.json").read_text())["init_from"] == recorded


def test_a_chain_run_again_skips_its_finished_links(chain, caplog):
    algo, root, first, second = chain
    before = snapshot(root)
    with caplog.at_level("INFO"):
        train_curriculum(_chain_cfg(root, algo))
    assert caplog.text.count("already finished") == 2
    assert snapshot(root) == before


@pytest.mark.parametrize("optimizers", [False, True])
def test_a_warm_started_run_starts_with_the_sources_weights(chain, tmp_path, optimizers):
    algo, _, first, _ = chain
    cfg = compose_config([*TINY, f"algo={algo}", "env=stage5", f"run_dir={tmp_path / 'run'}"])
    run = build_run(curriculum_links(cfg)[0])
    try:
        fresh = copy.deepcopy(run.algo.state_dict())
        warm_start(run.algo, run.env, first, algo_name=run.cfg.algo.name, optimizers=optimizers)
        source, now = load_checkpoint(first / "last.pt")["algorithm"], run.algo.state_dict()
    finally:
        run.close()
    own = set(run.algo.run_state_keys) | (set() if optimizers else set(run.algo.optimizer_state_keys))
    assert own & set(now), "the algorithm declares which state is its own"
    for key in now:
        expected = fresh[key] if key in own else source[key]
        assert _same(now[key], expected), f"{key}: not the {'fresh' if key in own else 'source'} state"
    assert not _same(now["loss"], fresh["loss"]), "the source's networks differ from a fresh build"


def test_a_checkpoint_in_the_run_directory_wins_over_init_from(chain, tmp_path):
    algo, root, _, second = chain
    if algo != "td3":
        pytest.skip("the resume path does not depend on the algorithm; one is enough")
    run_dir = tmp_path / "link"
    shutil.copytree(second, run_dir)
    cfg = compose_config([*TINY, f"algo={algo}", "env=stage5", f"run_dir={run_dir}", "train.total_env_steps=192",
                          f"train.init_from={tmp_path / 'gone'}"])
    state = train(cfg)
    assert state["env_steps"] == 192 and state["init_from"]["path"] == str(root / algo / "stage4-beams10-seed0"
                                                                           / "last.pt")


@pytest.mark.parametrize("case", ["beams", "algo", "missing", "empty_dir"])
def test_a_source_that_does_not_fit_is_one_line_and_writes_nothing(chain, cli, tmp_path, case):
    algo, _, first, _ = chain
    if algo != "td3" and case in ("missing", "empty_dir"):
        pytest.skip("path errors do not depend on the algorithm")
    (tmp_path / "empty").mkdir()
    source = {"missing": tmp_path / "nope.pt", "empty_dir": tmp_path / "empty"}.get(case, first)
    run_algo = "sac" if case == "algo" else algo
    beams = "360" if case == "beams" else "10"
    runs_root = tmp_path / "runs"
    out = cli("train", *TINY, f"algo={run_algo}", f"env.beams={beams}", "env=stage5", f"runs_root={runs_root}",
              f"train.init_from={source}", cwd=tmp_path)
    expected = {
        "missing": f"train.init_from: checkpoint {source}: no such file; give the path of a last.pt or best.pt "
                   "written by tb3nav-train",
        "empty_dir": f"train.init_from: {source} holds no last.pt; give the run directory of a finished run, or a "
                     "checkpoint file",
        "algo": f"train.init_from: {first / 'last.pt'} was written by algo {algo!r}, this run is algo 'sac'; give a "
                f"checkpoint of algo sac, or algo={algo}",
    }
    if case == "beams":
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1, out.stderr[-3000:]
        assert lines[0].startswith(f"error: train.init_from: {first / 'last.pt'} does not fit this run (")
        assert lines[0].endswith("; give a checkpoint of the same algorithm, beam count and network sizes")
    else:
        one_line_error(out, expected[case])
    assert not runs_root.exists(), "a refused warm start wrote something"


def test_a_chain_with_repeated_stages_or_one_run_dir_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"train.curriculum: \['4', '4'\] is not allowed; give distinct stages"):
        curriculum_links(compose_config([*TINY, "algo=td3", "train.curriculum=[4,4]"]))
    with pytest.raises(ConfigError, match="train.curriculum: the links .* share run_dir"):
        curriculum_links(compose_config([*TINY, "algo=td3", "train.curriculum=[4,5]", f"run_dir={tmp_path}"]))
    with pytest.raises(ConfigError, match="train.curriculum: .* a chain runs through"):
        train(compose_config([*TINY, "algo=td3", "train.curriculum=[4,5]", f"runs_root={tmp_path}"]))
