"""Probe a DreamerV3 checkpoint's world model: how much of the LIDAR, the goal and the previous action its latent keeps.

    python -m tb3nav.recipes.probe_world_model checkpoint=runs/dreamerv3_small/stage1-beams360-seed0/last.pt
    tb3nav-probe checkpoint=.../best.pt num_robots=16 steps=128 policy=eval

Rolls the checkpoint's policy out in a fresh env (``policy=collect``: the exploring policy whose data the replay
holds; ``eval``: its mode), runs the world model's posterior over those sequences and prints, as JSON, the decoder's
R^2 per part of the observation (``lidar``, ``goal_distance``, ``goal_angle``, ``prev_action``; widths from the env's
specs) and the posterior-prior KL in nats. Written to ``probe_<checkpoint name>.json`` next to the checkpoint
(``out=...`` to change). An actor that sees only the latent cannot steer to a goal the latent does not hold: a goal
R^2 near 0 explains a policy that avoids walls but times out.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import hydra
import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

from tb3nav.platform.checkpoint import CheckpointError
from tb3nav.platform.cli import check_overrides, user_errors
from tb3nav.platform.config import as_schema, require, require_int
from tb3nav.platform.files import atomic_write_text
from tb3nav.platform.loop import restore_checkpoint

POLICIES = ("collect", "eval")


@dataclass
class ProbeConfig:
    """Options of ``tb3nav-probe``.

    Attributes:
        checkpoint: a ``last.pt`` / ``best.pt`` of a DreamerV3 run.
        steps: env steps per robot in the probed sequences.
        num_robots: robots of the probing env (sequences = robots).
        seed: env seed (``None``: the run's evaluation seed).
        policy: ``collect`` (exploring, what the replay holds) or ``eval`` (the policy's mode).
        device: device of the model.
        out: output JSON path (``None``: ``<checkpoint dir>/probe_<checkpoint name>.json``).
    """

    checkpoint: str = MISSING
    steps: int = 64
    num_robots: int = 16
    seed: Optional[int] = None
    policy: str = "collect"
    device: str = "cpu"
    out: Optional[str] = None

    def validate(self) -> "ProbeConfig":
        require(self.policy in POLICIES, "policy", self.policy, f"allowed values are {', '.join(POLICIES)}")
        for name in ("steps", "num_robots"):
            require_int(name, getattr(self, name), 2)
        return self


ConfigStore.instance().store(name="probe_schema", node=ProbeConfig)


def observation_parts(env) -> dict[str, slice]:
    """Slices of ``observation`` per part, from the env's ``observation_slices``, the goal split into its
    ``[distance, angle]``."""
    parts = {}
    for key, part in env.observation_slices.items():
        if key == "goal":
            parts["goal_distance"] = slice(part.start, part.start + 1)
            parts["goal_angle"] = slice(part.start + 1, part.start + 2)
        else:
            parts[key] = part
    return parts


def probe(checkpoint: str | Path, *, steps: int = 64, num_robots: int = 16, seed: int | None = None,
          policy: str = "collect", device: str = "cpu", out: str | Path | None = None) -> dict:
    """Run the probe (see the module docstring); returns the report and writes it as JSON."""
    as_schema(ProbeConfig(checkpoint=str(checkpoint), steps=steps, num_robots=num_robots, seed=seed, policy=policy,
                          device=device, out=None if out is None else str(out)), ProbeConfig)
    restored = restore_checkpoint(checkpoint, num_robots=num_robots, seed=seed, device=device)
    env, algo = restored.env, restored.algo
    try:
        if not hasattr(algo, "probe_world_model"):
            raise CheckpointError(f"checkpoint {checkpoint}: algorithm {restored.cfg.algo.name!r} has no world model "
                                  "to probe; give a DreamerV3 checkpoint")
        actor = algo.collect_policy if policy == "collect" else algo.eval_policy
        with torch.no_grad():
            sequences = env.rollout(steps, actor, break_when_any_done=False)
        report = algo.probe_world_model(sequences, observation_parts(env))
    finally:
        env.close()
    path = Path(checkpoint)
    out_path = Path(out) if out is not None else path.parent / f"probe_{path.stem}.json"
    report = {"checkpoint": str(path), "env_steps": restored.state["loop"]["env_steps"],
              "updates": restored.state["loop"].get("updates"), "policy": policy, "seed": restored.seed, **report}
    atomic_write_text(out_path, json.dumps(report, indent=1) + "\n")
    report["json"] = str(out_path)
    return report


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="probe")
@user_errors
def _probe(cfg: DictConfig) -> None:
    report = probe(cfg.checkpoint, steps=cfg.steps, num_robots=cfg.num_robots, seed=cfg.seed, policy=cfg.policy,
                   device=cfg.device, out=cfg.out)
    print(json.dumps(report, indent=1))


def main() -> None:
    """Console entry point (``tb3nav-probe``)."""
    check_overrides("probe")
    _probe()


if __name__ == "__main__":
    main()
