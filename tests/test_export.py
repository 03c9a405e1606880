"""Exported policies (ONNX Runtime, TorchScript) and the small policy checkpoint, on debug checkpoints of all four
algorithms trained through the CLI once per module.

- parity: on 1,000 robot-steps recorded from the env under the eager policy, every file's action is within 1e-5 of
  the eager action (and the recurrent state within 1e-5 of the eager state);
- closed loop: the ONNX file drives the env for 100 episodes with the seed of an eager evaluation and gets its
  success rate, episode by episode;
- the policy checkpoint (``policy.pt``) acts exactly as its training checkpoint and stays under 20 MB.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModule

from tb3nav.platform.checkpoint import CheckpointError
from tb3nav.platform.deploy import StatelessPolicy, deployable_policy
from tb3nav.platform.evaluation import evaluate_policy
from tb3nav.platform.exported import (
    ExportedPolicy,
    PolicyController,
    action_differences,
    evaluate_exported,
    record_steps,
)
from tb3nav.platform.loop import seed_everything
from tb3nav.platform.policy import MAX_POLICY_BYTES, POLICY_NAME, file_sha256, restore_policy, save_policy
from tb3nav.recipes.export import ExportConfig, export

ROOT = Path(__file__).resolve().parents[1]
ALGOS = ("sac", "td3", "ddpg", "dreamerv3")
PARITY_STEPS = 1000
TOLERANCE = 1e-5
#: a debug run cut to what a checkpoint needs: no evaluation, one checkpoint at the end
TRAIN_OVERRIDES = ("experiment=debug", "logger=files", "train.total_env_steps=128", "train.eval_every=0",
                   "train.final_eval=false", "train.checkpoint_every=128")


def _cli(module: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "disabled", "PYTHONWARNINGS": "ignore"}
    done = subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    if check and done.returncode != 0:
        raise AssertionError(f"{module} {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return done


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """``{algo: run dir}`` of one debug training run per algorithm (tensor backend, 10 beams, 4 robots)."""
    root = tmp_path_factory.mktemp("runs")
    env = {**os.environ, "WANDB_MODE": "disabled", "PYTHONWARNINGS": "ignore"}
    # side by side: most of a debug run is the interpreter's start and imports
    runs = {algo: subprocess.Popen([sys.executable, "-m", "tb3nav.recipes.train", f"algo={algo}", f"runs_root={root}",
                                    *TRAIN_OVERRIDES], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, text=True) for algo in ALGOS}
    for algo, process in runs.items():
        _, stderr = process.communicate(timeout=900)
        assert process.returncode == 0, f"training {algo} failed:\n{stderr[-3000:]}"
    return {algo: next((root / algo).iterdir()) for algo in ALGOS}


@pytest.fixture(scope="module")
def exported(runs, tmp_path_factory) -> dict[str, dict]:
    """``{algo: export summary}``: policy.pt written from last.pt, then both formats exported from the run folder
    (which picks policy.pt), without the recipe's own parity pass (the tests below run it)."""
    root = tmp_path_factory.mktemp("exported")
    out = {}
    for algo, run_dir in runs.items():
        save_policy(run_dir / "last.pt")
        cfg = OmegaConf.structured(ExportConfig(checkpoint=str(run_dir), out=str(root / algo), parity_steps=0))
        out[algo] = export(cfg)
    return out


@pytest.mark.parametrize("algo", ALGOS)
def test_files_match_the_eager_policy_on_recorded_env_steps(algo, runs, exported):
    restored = restore_policy(runs[algo] / "last.pt", num_robots=20, seed=5)
    try:
        module = deployable_policy(restored.env, restored.algo.eval_policy)
        recorded = record_steps(restored.env, restored.algo.eval_policy, module, PARITY_STEPS, seed=11)
    finally:
        restored.env.close()
    assert recorded.action.shape == (PARITY_STEPS, 2)
    assert len({tuple(row) for row in recorded.action.tolist()}) > PARITY_STEPS // 4  # not one repeated action
    for name in ("onnx", "torchscript"):
        differences = action_differences(recorded, ExportedPolicy(exported[algo]["files"][name]))
        assert max(differences.values()) <= TOLERANCE, (name, differences)
    assert (recorded.next_state is not None) == (algo == "dreamerv3")


@pytest.mark.parametrize("algo", ALGOS)
def test_onnx_file_drives_the_env_to_the_eager_success_rate(algo, runs, exported):
    """100 episodes (5 for each of 20 robots); the eager policy is evaluated after the same seed_everything, so both
    draw the same episodes (and DreamerV3 the same latent uniforms)."""
    seed, robots, episodes = 123, 20, 100
    restored = restore_policy(runs[algo] / POLICY_NAME, num_robots=robots, seed=seed)
    try:
        seed_everything(seed)
        eager = evaluate_policy(restored.env, restored.algo.eval_policy, episodes)
    finally:
        restored.env.close()
    onnx = evaluate_exported(exported[algo]["files"]["onnx"], episodes=episodes, num_robots=robots, seed=seed)
    assert onnx.summary()["success_rate"] == eager.summary()["success_rate"]
    assert [(e.robot, e.outcome, e.length) for e in onnx.episodes] == [
        (e.robot, e.outcome, e.length) for e in eager.episodes]


@pytest.mark.parametrize("algo", ALGOS)
def test_policy_file_acts_as_its_training_checkpoint(algo, runs):
    run_dir = runs[algo]
    policy_path = run_dir / POLICY_NAME
    record = torch.load(policy_path, weights_only=False)
    assert policy_path.stat().st_size < MAX_POLICY_BYTES
    assert not any("optim" in key or "target" in key for key in record["eval_policy"])
    assert record["source"]["sha256"] == file_sha256(run_dir / "last.pt")
    assert set(record["code"]) == {"commit", "dirty"}
    assert record["config"]["algo"]["name"] == algo
    results = []
    for path in (run_dir / "last.pt", policy_path):
        restored = restore_policy(path, num_robots=4, seed=7)
        try:
            seed_everything(7)
            result = evaluate_policy(restored.env, restored.algo.eval_policy, 8)
        finally:
            restored.env.close()
        results.append([(e.robot, e.outcome, e.length, e.episode_return) for e in result.episodes])
    assert results[0] == results[1]


def test_manifest_describes_the_trained_env(runs, exported):
    manifest = json.loads(Path(exported["dreamerv3"]["files"]["manifest"]).read_text())
    restored = restore_policy(runs["dreamerv3"], num_robots=1)
    try:
        base = restored.env.base_env
        assert manifest["lidar"]["angles_rad"] == base.beam_angles.tolist()
        assert manifest["lidar"]["beams"] == base.config.beams == 10
        assert manifest["speeds"]["max_linear_velocity"] == pytest.approx(base.config.max_linear_velocity)
        assert manifest["speeds"]["max_angular_velocity"] == pytest.approx(base.config.max_angular_velocity)
        assert manifest["normalization"]["mode"] == base.config.normalization
        assert manifest["normalization"]["goal_distance_scale"] == pytest.approx(base.stage.diagonal)
    finally:
        restored.env.close()
    assert manifest["source"]["sha256"] == file_sha256(runs["dreamerv3"] / POLICY_NAME)
    assert manifest["source"]["training_checkpoint"]["sha256"] == file_sha256(runs["dreamerv3"] / "last.pt")
    recurrent = manifest["recurrent"]
    assert list(recurrent["state_layout"]) == ["state", "belief", "previous_action"]
    assert recurrent["state_size"] == recurrent["state_layout"]["previous_action"][1]
    assert recurrent["noise_size"] > 0
    assert [spec["name"] for spec in manifest["inputs"]] == ["ranges", "goal", "prev_action", "is_init", "state",
                                                             "noise"]
    assert json.loads(Path(exported["td3"]["files"]["manifest"]).read_text())["recurrent"] is None


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_unreadable_ranges_read_as_range_max(fmt, exported):
    runner = ExportedPolicy(exported["sac"]["files"][fmt])
    far = runner.manifest["lidar"]["range_max"]
    goal, prev = np.array([[1.0, 0.5]] * 3), np.zeros((3, 2))
    ranges = np.full((3, 10), 1.0)
    ranges[0, :3], ranges[1, :3], ranges[2, :3] = math.inf, math.nan, far
    out = runner(ranges=ranges, goal=goal, prev_action=prev)
    np.testing.assert_array_equal(out["action"][0], out["action"][2])
    np.testing.assert_array_equal(out["action"][1], out["action"][2])
    box = runner.manifest["action"]
    assert (out["action"] >= np.array(box["low"])).all() and (out["action"] <= np.array(box["high"])).all()
    speeds = runner.manifest["speeds"]
    scale = np.array([speeds["max_linear_velocity"], speeds["max_angular_velocity"]])
    np.testing.assert_allclose(out["velocity"], out["action"] * scale, rtol=1e-6)


def test_tanh_normalisation_is_inside_the_file(runs, tmp_path):
    """The same TD3 weights on an env that normalises with tanh: the file carries that pipeline."""
    restored = restore_policy(runs["td3"] / "last.pt", num_robots=4, seed=2, env_overrides={"normalization": "tanh"})
    try:
        module = deployable_policy(restored.env, restored.algo.eval_policy)
        assert module.pipeline.tanh
        from tb3nav.platform.exported import export_files

        files = export_files(module, tmp_path / "tanh", ("onnx",), {"algo": "td3", "inputs": [
            {"name": n, "dtype": "float32"} for n in module.input_names], "outputs": list(module.output_names),
            "recurrent": None})
        recorded = record_steps(restored.env, restored.algo.eval_policy, module, 200)
    finally:
        restored.env.close()
    assert action_differences(recorded, ExportedPolicy(files["onnx"]))["action"] <= TOLERANCE


def test_a_policy_sampling_outside_torch_rand_is_refused(runs):
    restored = restore_policy(runs["td3"] / "last.pt", num_robots=1)
    try:
        noisy = TensorDictModule(lambda obs: torch.randn_like(obs[..., :2]), ["observation"], ["action"])
        with pytest.raises(RuntimeError, match="randn_like"):
            deployable_policy(restored.env, noisy)
        unknown = TensorDictModule(lambda obs, h: obs[..., :2], ["observation", "hidden"], ["action"])
        with pytest.raises(ValueError, match="hidden"):
            deployable_policy(restored.env, unknown)
        module = deployable_policy(restored.env, restored.algo.eval_policy)
        assert isinstance(module, StatelessPolicy) and module.noise_width == 0
    finally:
        restored.env.close()


def test_cli_exports_a_run_and_records_parity(runs, tmp_path):
    out = tmp_path / "cli" / "td3"
    done = _cli("tb3nav.recipes.export", f"checkpoint={runs['td3']}", "format=onnx", f"out={out}",
                "parity_steps=100")
    summary = json.loads(done.stdout[done.stdout.index("{"):])
    assert summary["parity"]["onnx"]["action"] <= TOLERANCE
    assert sorted(p.name for p in out.parent.iterdir()) == ["td3.json", "td3.onnx"]
    assert json.loads((out.parent / "td3.json").read_text())["parity"]["steps"] == 100


@pytest.mark.parametrize("args, message", [
    (("format=tflite",), "error: format: 'tflite' is not one of 'onnx', 'torchscript', 'both'"),
    (("parity_steps=-1",), "error: parity_steps: must be >= 0"),
    (("checkpoint_is=missing",), None),
])
def test_cli_errors_are_one_line_and_write_nothing(args, message, runs, tmp_path):
    out = tmp_path / "never"
    done = _cli("tb3nav.recipes.export", f"checkpoint={runs['td3']}", f"out={out / 'p'}", *args, check=False)
    assert done.returncode != 0
    if message is not None:
        assert done.returncode == 2
        assert done.stderr.strip().splitlines() == [done.stderr.strip()]
        assert done.stderr.startswith(message)
    assert not out.exists()


def test_a_missing_checkpoint_is_one_error_line(tmp_path):
    """What the CLI prints after ``error: `` (its printing is checked above)."""
    cfg = OmegaConf.structured(ExportConfig(checkpoint=str(tmp_path / "nothing"), out=str(tmp_path / "x")))
    with pytest.raises(CheckpointError, match="no such file") as error:
        export(cfg)
    assert str(error.value) == (f"checkpoint {tmp_path / 'nothing'}: no such file; give the path of a last.pt or "
                                "best.pt written by tb3nav-train")
    with pytest.raises(CheckpointError, match="none of policy.pt, best.pt, last.pt"):
        restore_policy(tmp_path)
    assert sorted(tmp_path.iterdir()) == []


def test_policy_controller_keeps_what_the_policy_needs_between_steps(exported):
    """The controller of docs/deploy.md's node against explicit calls of the file: the first step is an episode
    start with zero state and previous action, later steps carry both, reset() starts over."""
    path = exported["dreamerv3"]["files"]["onnx"]
    controller, runner = PolicyController(path), ExportedPolicy(path)
    gen = torch.Generator().manual_seed(4)
    scans = [torch.rand(1, 10, generator=gen) * 3.5 for _ in range(3)]
    goals = [torch.tensor([[1.0 + k, 0.3 * k]]) for k in range(3)]
    state, prev = runner.initial_state(1), np.zeros((1, 2), np.float32)
    for k, first in enumerate((True, False, True)):
        if k == 2:
            controller.reset()
            state, prev = runner.initial_state(1), np.zeros((1, 2), np.float32)
        torch.manual_seed(k)
        velocity = controller.step(scans[k], goals[k])
        torch.manual_seed(k)
        noise = torch.rand(1, runner.recurrent["noise_size"])
        out = runner(ranges=scans[k], goal=goals[k], prev_action=prev, is_init=[[first]], state=state, noise=noise)
        np.testing.assert_array_equal(velocity, out["velocity"])
        state, prev = out["next_state"], out["action"]
        np.testing.assert_array_equal(controller.prev_action.numpy(), prev)


def test_the_ros2_node_of_the_deploy_page_is_the_snippet_and_imports_what_tb3nav_has():
    """docs/deploy.md shows docs/snippets/ros2_node.py verbatim; the tb3nav names it imports exist (ROS 2 itself does
    not install here, so the node is not run)."""
    import ast
    import importlib

    snippet = (ROOT / "docs" / "snippets" / "ros2_node.py").read_text()
    assert f"```python\n{snippet}```" in (ROOT / "docs" / "deploy.md").read_text()
    imports = [node for node in ast.walk(ast.parse(snippet)) if isinstance(node, ast.ImportFrom)]
    ours = [(node.module, alias.name) for node in imports if node.module.startswith("tb3nav") for alias in node.names]
    assert len(ours) == 3
    for module, name in ours:
        assert hasattr(importlib.import_module(module), name), (module, name)


def test_published_exports_follow_their_folders_policy(runs, exported, tmp_path):  # exported: the policy.pt files
    """A published folder is exported and its ONNX file evaluated once; a new policy.pt (the cell trained again)
    exports it again, and a folder without a policy is skipped."""
    from tb3nav.recipes.published_exports import export_is_current, publish_exports

    folder = tmp_path / "td3" / "cell"
    folder.mkdir(parents=True)
    shutil.copy(runs["td3"] / POLICY_NAME, folder / POLICY_NAME)
    assert publish_exports(tmp_path, ["td3/cell", "sac/none"], episodes=3) == [folder]
    manifest = json.loads((folder / "exported" / "policy.json").read_text())
    assert manifest["source"]["sha256"] == file_sha256(folder / POLICY_NAME) and export_is_current(folder)
    assert json.loads((folder / "exported" / "evaluate_policy.json").read_text())["episodes"] == 3
    assert {p.name for p in (folder / "exported").iterdir()} >= {"policy.onnx", "policy.ts", "policy.json"}
    assert publish_exports(tmp_path, ["td3/cell"], episodes=3) == []  # current: nothing to do
    shutil.copy(runs["ddpg"] / POLICY_NAME, folder / POLICY_NAME)  # another policy in the same folder
    assert not export_is_current(folder)
    assert publish_exports(tmp_path, ["td3/cell"], episodes=3) == [folder] and export_is_current(folder)
