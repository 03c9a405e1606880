"""Component reuse: the algorithms' builders and the one training loop on an env that is not tb3nav's (gymnasium's
Pendulum through TorchRL's GymEnv), and the README's components example (docs/snippets/components.py) as written."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from torchrl.data import Categorical, Composite
from torchrl.envs import GymEnv, Transform, TransformedEnv

from tb3nav.modules.dreamer import DreamerV3, build_dreamerv3
from tb3nav.modules.model_free import SAC, build_sac
from tb3nav.platform.config import register_configs
from tb3nav.platform.evaluation import OUTCOMES
from tb3nav.platform.loop import make_env_stack, train

SNIPPET = Path(__file__).resolve().parents[1] / "docs" / "snippets" / "components.py"


class OutcomeFlags(Transform):
    """The per-step outcome flags the loop's episode statistics read (:data:`OUTCOMES`): an env without goals or
    collisions reports only ``timeout`` (= truncated)."""

    def _flags(self, tensordict, truncated=None):
        shape = (*tensordict.batch_size, 1)
        for key in OUTCOMES:
            flag = truncated if key == "timeout" and truncated is not None else torch.zeros(shape, dtype=torch.bool)
            tensordict.set(key, flag.clone())
        return tensordict

    def _step(self, tensordict, next_tensordict):
        return self._flags(next_tensordict, next_tensordict.get("truncated"))

    def _reset(self, tensordict, tensordict_reset):
        return self._flags(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in OUTCOMES:
            observation_spec[key] = Categorical(2, (*observation_spec.shape, 1), dtype=torch.bool)
        return observation_spec


def pendulum(options: dict, seed: int) -> TransformedEnv:
    """An ``env_factory`` for the loop: ``num_robots`` Pendulum-v1 copies in one gymnasium vector env."""
    env = GymEnv("Pendulum-v1", num_envs=int(options["num_robots"]))
    env.set_seed(seed)
    return TransformedEnv(env, OutcomeFlags())


def _cfg(algo: str, tmp_path: Path, *overrides: str):
    register_configs()
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        return compose(config_name="config", overrides=[
            f"algo={algo}", "experiment=debug", f"run_dir={tmp_path}", "logger.wandb=false", "env.num_robots=2",
            "train.eval_every=0", "train.final_eval=false", *overrides])


@pytest.mark.parametrize(("algo", "builder", "cls"),
                         [("sac", build_sac, SAC), ("dreamerv3", build_dreamerv3, DreamerV3)])
def test_builders_and_the_loop_run_on_gymnasium_pendulum(tmp_path, algo, builder, cls):
    cfg = _cfg(algo, tmp_path, "train.total_env_steps=448")
    env = make_env_stack(cfg.env, seed=0, env_factory=pendulum)
    built = builder(cfg.algo, env, "cpu")  # shapes from Pendulum's specs: observation [3], action [1] in [-2, 2]
    assert isinstance(built, cls) and built.action_dim == 1
    env.close()
    state = train(cfg, env_factory=pendulum)
    assert state["env_steps"] >= 448 and state["updates"] > 0 and state["episodes"] >= 2  # 200-step episodes
    assert (tmp_path / "last.pt").exists()
    row = [line for line in (tmp_path / "metrics.jsonl").read_text().splitlines() if '"train/updates"' in line][-1]
    assert "train/episode_return" in row and "NaN" not in row


def test_the_components_snippet_runs(capsys):
    runpy.run_path(str(SNIPPET), run_name="__main__")
    printed = capsys.readouterr().out
    assert "latent (8, 16)" in printed and "reconstruction (8, 5, 14)" in printed
    assert "imagined state (8, 16)" in printed


def test_the_readme_plain_ddpg_trains_through_the_loop(tmp_path):
    """docs/snippets/plain_ddpg.py (the README's "Add an algorithm") through tb3nav-train with its own config dir."""
    import json
    import subprocess
    import sys

    from conftest import ROOT, subprocess_env

    snippets = ROOT / "docs" / "snippets"
    cmd = [sys.executable, "-m", "tb3nav.recipes.train", f"hydra.searchpath=[file://{snippets / 'conf'}]",
           "algo=plain_ddpg", "experiment=debug", "train.algo_preset=null", "train.total_env_steps=1100",
           f"run_dir={tmp_path / 'run'}"]
    out = subprocess.run(cmd, cwd=ROOT, env=subprocess_env(PYTHONPATH=str(snippets)), capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert summary["episodes"] == 4 and summary["updates"] > 0
