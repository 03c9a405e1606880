"""Shared fixtures of the platform tests, and a tiny test-only algorithm that learns for real.

:class:`LinearSteeringAlgorithm` clones a steering teacher (drive forward, turn toward the goal bearing) into a
linear policy by a real mean-squared-error loss on replayed observations. It is deterministic given the seeds,
has an optimiser, counters and an exploration noise drawn from torch's global RNG, so it exercises everything the
loop must checkpoint and restore, in milliseconds. Its builder, ``conftest:build_linear_steering``, is also
importable by subprocess runs with ``PYTHONPATH=tests``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping

import pytest
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, exploration_type

from benchmarks.error_cases import snapshot  # noqa: F401  (the tests compare trees before and after a command)
from tb3nav.platform.algorithm import Algorithm

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
if str(ROOT) not in sys.path:  # the developer tools under benchmarks/ (outside the wheel) are importable by tests
    sys.path.append(str(ROOT))


def random_body_velocities(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``(linear [n], angular [n])`` float64, uniform over the Burger's limits (0..0.22 m/s, +-2.84 rad/s)."""
    linear = torch.rand(n, generator=gen, dtype=torch.float64) * 0.22
    angular = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * 2.84
    return linear, angular

# Tests never reach the network and never pay for a wandb service unless a test asks for it.
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("RL_WARNINGS", "0")
torch.set_num_threads(1)

#: The test algorithm's config node (what a conf/algo/*.yaml would hold).
LINEAR_STEERING_CFG: dict[str, Any] = {
    "name": "linear_steering",
    "builder": "conftest:build_linear_steering",
    "lr": 0.05,
    "batch_size": 16,
    "replay_size": 4096,
    "prefill_steps": 32,
    "updates_per_env_step": 0.25,
    "noise_std": 0.2,
    "presets": {"debug": {"batch_size": 8}},
}


class _SquashedAction(nn.Module):
    """Linear layer -> (sigmoid, tanh): the env's action box [0, 1] x [-1, 1]."""

    def __init__(self, in_features: int):
        super().__init__()
        self.linear = nn.Linear(in_features, 2)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        z = self.linear(observation)
        return torch.stack([torch.sigmoid(z[..., 0]), torch.tanh(z[..., 1])], dim=-1)


class _GaussianExploration(TensorDictModuleBase):
    """Adds N(0, std) to ``action`` (clipped to the box) when the exploration type is RANDOM."""

    in_keys = ["action"]
    out_keys = ["action"]

    def __init__(self, std: float):
        super().__init__()
        self.std = std

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if exploration_type() == ExplorationType.RANDOM:
            action = td["action"] + self.std * torch.randn_like(td["action"])
            low = torch.tensor([0.0, -1.0])
            td["action"] = torch.maximum(torch.minimum(action, torch.ones(2)), low)
        return td


class LinearSteeringAlgorithm(Algorithm):
    """Behaviour cloning of a steering teacher by a linear policy (test-only; see the module docstring).

    Records ``collected``: ``(env_steps, updates done before this batch's updates)`` per ``on_collected`` call.
    """

    optimizer_state_keys = ("optimizer",)
    run_state_keys = ("updates",)

    def __init__(self, cfg: DictConfig, env, device: torch.device):
        obs_dim = env.observation_spec["observation"].shape[-1]
        self.beams = obs_dim - 4
        self.cfg = cfg
        self.net = _SquashedAction(obs_dim).to(device)
        self.actor = TensorDictModule(self.net, in_keys=["observation"], out_keys=["action"])
        self.explore = TensorDictSequential(self.actor, _GaussianExploration(cfg.noise_std))
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.updates_per_env_step = float(cfg.updates_per_env_step)
        self.prefill_steps = int(cfg.prefill_steps)
        self.updates_done = 0
        self.collected: list[tuple[int, int]] = []

    def make_replay_buffer(self):
        # ndim=2: the loop extends with [N, T] collector batches.
        return TensorDictReplayBuffer(storage=LazyTensorStorage(self.cfg.replay_size, ndim=2),
                                      batch_size=self.cfg.batch_size)

    @property
    def collect_policy(self):
        return self.explore

    @property
    def eval_policy(self):
        return self.actor

    def teacher(self, observation: torch.Tensor) -> torch.Tensor:
        bearing = observation[..., self.beams + 1]  # goal angle / pi (env.normalization=scaled)
        return torch.stack([torch.full_like(bearing, 0.8), (4.0 * bearing).clamp(-1, 1)], dim=-1)

    def on_collected(self, batch: TensorDictBase, env_steps: int) -> None:
        self.collected.append((env_steps, self.updates_done))

    def update(self, batch: TensorDictBase) -> Mapping[str, float]:
        observation = batch["observation"]
        loss = (self.net(observation) - self.teacher(observation)).pow(2).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.updates_done += 1
        return {"loss": loss.detach().item()}

    def state_dict(self) -> dict[str, Any]:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates_done}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates_done = state["updates"]

    def num_parameters(self) -> dict[str, int]:
        n = sum(p.numel() for p in self.net.parameters())
        return {"total": n, "policy": n}


def build_linear_steering(cfg: DictConfig, env, device: torch.device) -> LinearSteeringAlgorithm:
    return LinearSteeringAlgorithm(cfg, env, device)


# Subprocess runs resolve "conftest:build_linear_steering" through this module name.
sys.modules.setdefault("conftest", sys.modules[__name__])


def compose_config(overrides: list[str], algo: Mapping[str, Any] | None = None) -> DictConfig:
    """Compose the real config tree (``algo=sac`` as a placeholder when ``algo`` replaces the node)."""
    from hydra import compose, initialize_config_module

    from tb3nav.platform.config import register_configs

    register_configs()
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    if algo is not None:
        cfg.algo = OmegaConf.create(dict(algo))
    return cfg


def debug_overrides(run_dir: Path, *extra: str) -> list[str]:
    """The debug experiment in ``run_dir``, files-only logging, plus ``extra`` overrides."""
    return ["experiment=debug", f"run_dir={run_dir}", "logger=files", *extra]


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment of a CLI subprocess: the test algorithm importable, wandb off, one thread."""
    env = dict(os.environ)
    paths = [str(TESTS), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]]
    env.update(PYTHONPATH=os.pathsep.join(paths), WANDB_MODE="disabled", OMP_NUM_THREADS="1", RL_WARNINGS="0")
    env.update(extra)
    return env


@pytest.fixture
def linear_cfg() -> dict[str, Any]:
    return {**LINEAR_STEERING_CFG, "presets": dict(LINEAR_STEERING_CFG["presets"])}


@pytest.fixture
def cli(monkeypatch, capfd):
    """The recipe's ``main`` in this process (no interpreter start-up per case), with its argv, cwd, exit status
    and stderr as a subprocess would have them."""
    import importlib

    from hydra.core.global_hydra import GlobalHydra

    def run(recipe: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
        monkeypatch.chdir(cwd)
        monkeypatch.setattr(sys, "argv", [recipe, *args])
        GlobalHydra.instance().clear()
        capfd.readouterr()
        code = 0
        try:
            importlib.import_module(f"tb3nav.recipes.{recipe}").main()
        except SystemExit as stop:
            code = stop.code
        captured = capfd.readouterr()
        return subprocess.CompletedProcess(args, code, captured.out, captured.err)

    return run


def one_line_error(out: subprocess.CompletedProcess, expected: str) -> None:
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and lines == [f"error: {expected}"], (out.returncode, out.stderr[-3000:])
