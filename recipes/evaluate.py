"""Evaluate a trained policy's deterministic actions on N episodes (100 by default).

    python -m tb3nav.recipes.evaluate checkpoint=runs/sac/stage1-beams10-seed0/best.pt
    tb3nav-evaluate checkpoint=.../last.pt episodes=200 num_robots=16 gif=true
    tb3nav-evaluate checkpoint=.../best.pt +env.stage=2            # another stage, same policy
    tb3nav-evaluate checkpoint=results/td3/stage1-beams10-seed0     # a results folder's policy.pt
    tb3nav-evaluate checkpoint=exported/td3-stage1.onnx              # an exported file, through ONNX Runtime

Writes ``evaluate_<checkpoint>.csv`` (outcome and length of each episode) and ``.json`` (success, collision and
timeout rates, mean steps of successful episodes) next to the checkpoint (``out=...`` to change), and prints the
summary as JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from tb3nav.platform.cli import check_overrides, user_errors
from tb3nav.platform.config import as_schema, require, require_int
from tb3nav.platform.evaluation import write_evaluation
from tb3nav.platform.exported import FORMATS, evaluate_exported
from tb3nav.platform.policy import evaluate_checkpoint


@dataclass
class EvaluateConfig:
    """Options of ``tb3nav-evaluate``.

    Attributes:
        checkpoint: a ``last.pt`` / ``best.pt`` written by ``tb3nav-train``, a ``policy.pt``, a run or results
            folder holding one, or a file written by ``tb3nav-export`` (``.onnx``, ``.ts``).
        episodes: completed episodes to count (split evenly over the robots; see tb3nav.platform.evaluation).
        num_robots: robots of the evaluation env (``None``: as in the training run's evaluations).
        seed: env seed (``None``: the training run's evaluation seed).
        env: env options replacing the training ones (``+env.stage=2``).
        device: device of the policy.
        out: output path stem (``None``: ``<checkpoint dir>/evaluate_<checkpoint name>``).
        gif: also save a GIF of the first ``gif_frames`` frames (robot 0's view).
    """

    checkpoint: str = MISSING
    episodes: int = 100
    num_robots: Optional[int] = None
    seed: Optional[int] = None
    env: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"
    out: Optional[str] = None
    gif: bool = False
    gif_frames: int = 300

    def validate(self) -> "EvaluateConfig":
        require_int("episodes", self.episodes, 1)
        require_int("gif_frames", self.gif_frames, 1)
        if self.num_robots is not None:
            require_int("num_robots", self.num_robots, 1)
        return self


ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="evaluate")
@user_errors
def _evaluate(cfg: DictConfig) -> None:
    as_schema(cfg, EvaluateConfig)
    env = OmegaConf.to_container(cfg.env)
    if Path(cfg.checkpoint).suffix in FORMATS.values():
        summary = _evaluate_exported_file(cfg, env)
    else:
        summary = evaluate_checkpoint(cfg.checkpoint, episodes=cfg.episodes, num_robots=cfg.num_robots, seed=cfg.seed,
                                      env_overrides=env, device=cfg.device, out=cfg.out, gif=cfg.gif,
                                      gif_frames=cfg.gif_frames)
    print(json.dumps(summary, indent=1))


def _evaluate_exported_file(cfg: DictConfig, env: dict[str, Any]) -> dict[str, Any]:
    path = Path(cfg.checkpoint)
    require(path.is_file(), "checkpoint", str(path), "no such file; give a file written by tb3nav-export")
    result = evaluate_exported(path, episodes=cfg.episodes, num_robots=cfg.num_robots, seed=cfg.seed,
                               env_overrides=env)
    return write_evaluation(result, path, cfg.out, {"checkpoint": str(path), "seed": cfg.seed})[1]


def main() -> None:
    """Console entry point (``tb3nav-evaluate``)."""
    check_overrides("evaluate")
    _evaluate()


if __name__ == "__main__":
    main()
