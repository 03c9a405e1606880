"""Evaluation: exactly N completed episodes of a policy across a batched env, without bias toward short episodes.

Each robot gets a quota (``N // R`` episodes, plus one for the first ``N % R`` robots) and only its first
``quota`` episode ends are counted; a robot that has met its quota keeps driving but is ignored. Taking the first
N episode ends overall instead would over-count short episodes (collisions), since robots that crash early finish
more episodes in the same time.

Outcome of an episode: ``success``, ``collision`` or ``timeout``, from the env's per-step flags at its last step
(``other`` if none is set, which the navigation env never does).

Example::

    env = make_eval_env(cfg.env, seed=1, transforms=algo.env_transforms())
    result = evaluate_policy(env, algo.eval_policy, episodes=100)
    result.summary()["success_rate"]
    result.write(run_dir / "eval")     # eval.csv (one row per episode) and eval.json (summary + episodes)
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tb3nav.platform.files import atomic_write_text

__all__ = ["EpisodeRecord", "EvaluationResult", "robot_quotas", "evaluate_policy", "write_evaluation",
           "OUTCOMES"]

#: Outcome flags written by the env at the step that ends an episode, in precedence order.
OUTCOMES = ("success", "collision", "timeout")


@dataclass
class EpisodeRecord:
    """One completed evaluation episode."""

    robot: int
    outcome: str
    length: int
    episode_return: float
    end_step: int  # env.step() call (of the evaluation) at which it ended


@dataclass
class EvaluationResult:
    """The counted episodes of one evaluation, in the order they ended."""

    episodes: list[EpisodeRecord] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """``episodes``, ``success_rate``, ``collision_rate``, ``timeout_rate``, ``mean_steps_success`` (``None``
        without a success), ``mean_length``, ``mean_return``."""
        n = len(self.episodes)
        if n == 0:
            raise ValueError("no episodes were evaluated")
        outcomes = [e.outcome for e in self.episodes]
        success_lengths = [e.length for e in self.episodes if e.outcome == "success"]
        return {
            "episodes": n,
            "success_rate": outcomes.count("success") / n,
            "collision_rate": outcomes.count("collision") / n,
            "timeout_rate": outcomes.count("timeout") / n,
            "mean_steps_success": float(np.mean(success_lengths)) if success_lengths else None,
            "mean_length": float(np.mean([e.length for e in self.episodes])),
            "mean_return": float(np.mean([e.episode_return for e in self.episodes])),
        }

    def write(self, path_stem: str | os.PathLike, extra: dict[str, Any] | None = None) -> tuple[Path, Path]:
        """Write ``<stem>.csv`` (one row per episode) and ``<stem>.json`` (summary, ``extra``, episodes)."""
        stem = Path(path_stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        csv_path, json_path = stem.with_suffix(".csv"), stem.with_suffix(".json")
        rows = [asdict(e) for e in self.episodes]
        table = io.StringIO()
        writer = csv.DictWriter(table, fieldnames=list(EpisodeRecord.__dataclass_fields__))
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(csv_path, table.getvalue())
        atomic_write_text(json_path, json.dumps({**self.summary(), **(extra or {}), "per_episode": rows}, indent=1))
        return csv_path, json_path


def write_evaluation(result: EvaluationResult, source: Path, out: str | os.PathLike | None,
                     extra: dict[str, Any]) -> tuple[Path, dict[str, Any]]:
    """Write an evaluation of the policy file ``source`` as ``<out>.csv`` and ``<out>.json`` (default ``out``:
    ``evaluate_<source name>`` next to it); returns the stem and the summary with ``extra`` and both paths, as
    ``tb3nav-evaluate`` prints it."""
    stem = Path(out) if out else source.with_name(f"evaluate_{source.stem}")
    csv_path, json_path = result.write(stem, extra=extra)
    return stem, {**result.summary(), **extra, "csv": str(csv_path), "json": str(json_path)}


def robot_quotas(episodes: int, num_robots: int) -> list[int]:
    """Episodes each robot contributes: ``episodes // R`` each, one more for the first ``episodes % R`` robots."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r} must be >= 1")
    base, extra = divmod(episodes, num_robots)
    return [base + (1 if robot < extra else 0) for robot in range(num_robots)]


def _outcome(next_td, robot: int) -> str:
    for key in OUTCOMES:
        if bool(next_td[key][robot].item()):
            return key
    return "other"


@torch.no_grad()
def evaluate_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    episodes: int,
    *,
    frames: list[np.ndarray] | None = None,
    max_frames: int = 300,
    max_env_steps: int | None = None,
    seed: int | None = None,
) -> EvaluationResult:
    """Run ``policy`` deterministically on ``env`` until exactly ``episodes`` episodes are counted.

    Args:
        env: a batched env ``[R]`` whose ``next`` holds ``done``, the :data:`OUTCOMES` flags, ``episode_reward``
            (``RewardSum``) and ``step_count`` (``StepCounter``); see :func:`tb3nav.platform.loop.make_env_stack`.
            It is reset first.
        policy: run under ``ExplorationType.DETERMINISTIC``.
        episodes: episodes to count, split over robots by :func:`robot_quotas`.
        frames: if given, ``env.render()`` frames are appended (up to ``max_frames``) for a GIF.
        max_env_steps: ``env.step`` calls after which a RuntimeError is raised (``None``: no limit).
        seed: if given, torch's global generator, which a policy's own draws use (DreamerV3's latent samples), is
            seeded with it for the evaluation and restored afterwards: the evaluation is then a function of the
            env's seed and this one alone, wherever it runs (a training run's final evaluation, tb3nav-evaluate on
            its policy), and the caller's random stream goes on as if it had not run.
    """
    if seed is None:
        return _count_episodes(env, policy, episodes, frames, max_frames, max_env_steps)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return _count_episodes(env, policy, episodes, frames, max_frames, max_env_steps)


def _count_episodes(env: EnvBase, policy: TensorDictModuleBase, episodes: int, frames: list[np.ndarray] | None,
                    max_frames: int, max_env_steps: int | None) -> EvaluationResult:
    num_robots = env.batch_size[0]
    quotas = robot_quotas(episodes, num_robots)
    counted = [0] * num_robots
    result = EvaluationResult()
    td = env.reset()
    _capture(env, frames, max_frames)
    step = 0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while any(c < q for c, q in zip(counted, quotas)):
            if max_env_steps is not None and step >= max_env_steps:
                raise RuntimeError(f"evaluation did not finish {episodes} episodes within {max_env_steps} env steps")
            td, td_next = env.step_and_maybe_reset(policy(td))
            step += 1
            _capture(env, frames, max_frames)
            _record_finished(td["next"], step, counted, quotas, result)
            td = td_next
    return result


def _capture(env: EnvBase, frames: list[np.ndarray] | None, max_frames: int) -> None:
    """Append ``env.render()`` to ``frames`` while it holds fewer than ``max_frames`` (nothing without a list)."""
    if frames is not None and len(frames) < max_frames:
        frames.append(env.render())


def _record_finished(nxt, step: int, counted: list[int], quotas: list[int], result: EvaluationResult) -> None:
    """Add to ``result`` the episodes that ended at ``step`` on robots that have not met their quota yet."""
    for robot in nxt["done"].reshape(len(counted)).nonzero().flatten().tolist():
        if counted[robot] >= quotas[robot]:
            continue
        counted[robot] += 1
        result.episodes.append(
            EpisodeRecord(
                robot=robot,
                outcome=_outcome(nxt, robot),
                length=int(nxt["step_count"][robot].item()),
                episode_return=float(nxt["episode_reward"][robot].item()),
                end_step=step,
            )
        )
