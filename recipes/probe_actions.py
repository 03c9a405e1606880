"""Probe what a policy does with its actions: their spread and how often they sit on the action box's bounds.

    python -m tb3nav.recipes.probe_actions policy=results/td3/stage1-beams360-seed0
    tb3nav-probe-actions policy=runs/sac/stage2-beams10-seed0/last.pt steps=128 num_robots=8

Rolls the policy's deterministic mode (``Algorithm.eval_policy``, what ``eval.json`` measured) out in a fresh env of
its run and prints, as JSON, per action dimension (the TurtleBot's ``[v, w]``: index 0 linear, 1 angular) its
bounds from the env's action spec, mean, standard deviation, minimum, maximum and the share of steps within
``tolerance`` of each bound, plus the share of steps with every dimension on a bound, and the policy file's sha256
(which policy the probe describes). A deterministic actor whose tanh output has saturated acts as a constant: a
standard deviation near 0 with ``v`` on its lower bound is a robot that turns on the spot until every episode times
out. Written to ``actions_<file stem>.json`` next to the policy file (``out=...`` to change).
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
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tb3nav.platform.cli import check_overrides, user_errors
from tb3nav.platform.config import as_schema, require, require_int
from tb3nav.platform.files import atomic_write_text, file_sha256
from tb3nav.platform.policy import restore_policy


@dataclass
class ActionProbeConfig:
    """Options of ``tb3nav-probe-actions``.

    Attributes:
        policy: a ``policy.pt``, a training checkpoint, or a run / results folder holding one.
        steps: env steps per robot.
        num_robots: robots of the probing env.
        seed: env seed (``None``: the run's evaluation seed).
        tolerance: distance to a bound, as a share of the dimension's range, that counts as on the bound.
        device: device of the policy.
        out: output JSON path (``None``: ``<policy dir>/actions_<file stem>.json``).
    """

    policy: str = MISSING
    steps: int = 64
    num_robots: int = 8
    seed: Optional[int] = None
    tolerance: float = 1e-3
    device: str = "cpu"
    out: Optional[str] = None

    def validate(self) -> "ActionProbeConfig":
        for name in ("steps", "num_robots"):
            require_int(name, getattr(self, name), 1)
        require(0.0 < self.tolerance < 0.5, "tolerance", self.tolerance, "allowed values are 0 < tolerance < 0.5")
        return self


ConfigStore.instance().store(name="probe_actions_schema", node=ActionProbeConfig)


def action_statistics(actions: torch.Tensor, low: torch.Tensor, high: torch.Tensor, tolerance: float) -> dict:
    """Statistics of ``actions`` ``[..., A]`` against the box ``[low, high]`` ``[A]`` (see the module docstring)."""
    flat = actions.reshape(-1, actions.shape[-1]).double()
    low, high = low.double(), high.double()
    margin = tolerance * (high - low)
    at_low, at_high = flat <= low + margin, flat >= high - margin
    dims = [{"index": i, "low": low[i].item(), "high": high[i].item(), "mean": flat[:, i].mean().item(),
             "std": flat[:, i].std(correction=0).item(), "min": flat[:, i].min().item(),
             "max": flat[:, i].max().item(), "share_at_low": at_low[:, i].double().mean().item(),
             "share_at_high": at_high[:, i].double().mean().item()} for i in range(flat.shape[-1])]
    on_bound = (at_low | at_high).all(-1)
    return {"samples": flat.shape[0], "dims": dims, "share_all_on_bounds": on_bound.double().mean().item()}


def probe_actions(policy: str | Path, *, steps: int = 64, num_robots: int = 8, seed: int | None = None,
                  tolerance: float = 1e-3, device: str = "cpu", out: str | Path | None = None) -> dict:
    """Run the probe (see the module docstring); returns the report and writes it as JSON."""
    as_schema(ActionProbeConfig(policy=str(policy), steps=steps, num_robots=num_robots, seed=seed,
                                tolerance=tolerance, device=device, out=None if out is None else str(out)),
              ActionProbeConfig)
    restored = restore_policy(policy, num_robots=num_robots, seed=seed, device=device)
    env = restored.env
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            rollout = env.rollout(steps, restored.algo.eval_policy, break_when_any_done=False)
        spec = env.full_action_spec[env.action_key]
        # The spec's bounds are per robot ([N, A]); every robot shares the same box.
        stats = action_statistics(rollout[env.action_key], spec.space.low[0], spec.space.high[0], tolerance)
    finally:
        env.close()
    out_path = Path(out) if out is not None else restored.path.parent / f"actions_{restored.path.stem}.json"
    report = {"policy": str(restored.path), "policy_sha256": file_sha256(restored.path),
              "algo": restored.cfg.algo.name, "env_steps": restored.env_steps,
              "seed": restored.seed, "steps": steps, "num_robots": num_robots, "tolerance": tolerance, **stats}
    atomic_write_text(out_path, json.dumps(report, indent=1) + "\n")
    report["json"] = str(out_path)
    return report


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="probe_actions")
@user_errors
def _probe(cfg: DictConfig) -> None:
    report = probe_actions(cfg.policy, steps=cfg.steps, num_robots=cfg.num_robots, seed=cfg.seed,
                           tolerance=cfg.tolerance, device=cfg.device, out=cfg.out)
    print(json.dumps(report, indent=1))


def main() -> None:
    """Console entry point (``tb3nav-probe-actions``)."""
    check_overrides("probe_actions")
    _probe()


if __name__ == "__main__":
    main()
