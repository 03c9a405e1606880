"""The small policy checkpoint: the networks needed to act, without optimisers, target networks or replay.

A training checkpoint (``last.pt``, ``best.pt``) holds everything a run needs to resume: for DreamerV3's study
preset that is the decoder, the heads, the critic, their optimiser moments and every RNG. Acting needs only what
``Algorithm.eval_policy`` reads. ``policy.pt`` is one ``torch.save`` dict::

    format          POLICY_FORMAT
    algo_name       cfg.algo.name
    config          the run's resolved config (rebuilds the env and the algorithm through its builder)
    eval_policy     Algorithm.eval_policy.state_dict() (an nn.Module state dict: tensors only)
    env_transforms  the env transforms' state (e.g. an algorithm's observation normaliser)
    code            {"commit", "dirty"} of the code that wrote this file
    source          {"path", "sha256", "env_steps", "code"} of the training checkpoint it came from

:func:`restore_policy` reads either kind of file and returns the env and the algorithm, ready to act.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import TransformedEnv

from tb3nav.envs.render import save_gif
from tb3nav.platform.algorithm import Algorithm
from tb3nav.platform.checkpoint import CHECKPOINT_FORMAT, CheckpointError, atomic_torch_save, load_checkpoint
from tb3nav.platform.evaluation import evaluate_policy, write_evaluation
from tb3nav.platform.files import file_sha256
from tb3nav.platform.provenance import code_state
from tb3nav.platform.loop import (
    EVAL_SEED_OFFSET,
    build_algorithm,
    finish_env_stack,
    make_env_stack,
    resolve_device,
    restore_checkpoint,
    seed_everything,
)

__all__ = ["POLICY_FORMAT", "POLICY_NAME", "MAX_POLICY_BYTES", "RestoredPolicy", "file_sha256",
           "evaluate_checkpoint", "find_policy_source", "restore_policy", "save_policy"]

POLICY_FORMAT = "tb3nav-policy-v1"
#: The small checkpoint's file name inside a run or results folder.
POLICY_NAME = "policy.pt"
#: The budget of a policy file (issue 17: at most 20 MB); DreamerV3's study preset at 360 beams is about 9 MB.
MAX_POLICY_BYTES = 20 * 1024 * 1024
#: What a folder is searched for, in this order: a small policy, the best evaluation, the last checkpoint.
_SOURCES = (POLICY_NAME, "best.pt", "last.pt")


def find_policy_source(path: str | Path) -> Path:
    """``path`` itself if it is a file; in a run or results folder, its ``policy.pt``, else ``best.pt``, else
    ``last.pt``. A missing path is a :class:`CheckpointError` naming what was looked for."""
    path = Path(path)
    if path.is_dir():
        for name in _SOURCES:
            if (path / name).is_file():
                return path / name
        raise CheckpointError(f"checkpoint {str(path)!r}: the folder holds none of {', '.join(_SOURCES)}; "
                              "give a run directory, a results folder or a checkpoint file")
    return path  # a file, or a missing path that load_checkpoint reports


@dataclass
class RestoredPolicy:
    """What :func:`restore_policy` rebuilds: a fresh env stack with the algorithm's transforms, the algorithm (only
    its acting networks hold trained weights when read from a policy file), the run's config, the env seed and the
    file's metadata (``code``, ``source``; empty for a training checkpoint) and the env steps it was trained for."""

    cfg: DictConfig
    env: TransformedEnv
    algo: Algorithm
    seed: int
    path: Path
    metadata: dict[str, Any]
    env_steps: int


def _read(path: Path) -> dict[str, Any]:
    return load_checkpoint(path, formats=(POLICY_FORMAT, CHECKPOINT_FORMAT))


def restore_policy(path: str | Path, *, num_robots: int | None = None, seed: int | None = None,
                   env_overrides: Mapping[str, Any] | None = None, device: str = "cpu") -> RestoredPolicy:
    """Rebuild the env and the algorithm of a policy file, a training checkpoint, or a folder holding either (see
    :func:`find_policy_source`). ``seed`` defaults to the training seed + ``EVAL_SEED_OFFSET`` and ``num_robots`` to
    ``train.eval_num_robots`` (the training run's evaluation episodes); ``env_overrides`` change the training env's
    options. The caller closes ``env``."""
    path = find_policy_source(path)
    state = _read(path)
    if num_robots is None:  # the training run's evaluation env: its episodes are what eval.json counted
        num_robots = OmegaConf.select(OmegaConf.create(state["config"]), "train.eval_num_robots", default=None)
    if state["format"] == CHECKPOINT_FORMAT:
        run = restore_checkpoint(path, num_robots=num_robots, seed=seed, env_overrides=env_overrides, device=device)
        return RestoredPolicy(run.cfg, run.env, run.algo, run.seed, path, {}, int(run.state["loop"]["env_steps"]))
    cfg = OmegaConf.create(state["config"])
    if env_overrides:
        cfg.env = OmegaConf.merge(cfg.env, dict(env_overrides))
    seed = cfg.seed + EVAL_SEED_OFFSET if seed is None else seed
    seed_everything(seed)
    env = make_env_stack(cfg.env, seed=seed, num_robots=num_robots)
    algo = build_algorithm(cfg.algo, env, resolve_device(device))
    finish_env_stack(env, algo)
    try:
        algo.eval_policy.load_state_dict(state["eval_policy"])
        env.transform.load_state_dict(state["env_transforms"])
    except Exception as error:
        env.close()
        raise CheckpointError(f"policy {str(path)!r} does not fit its algorithm {cfg.algo.name!r}: {error}") from error
    return RestoredPolicy(cfg, env, algo, seed, path, {"code": state["code"], "source": state["source"]},
                          int(state["source"]["env_steps"]))


def save_policy(checkpoint: str | Path, out: str | Path | None = None) -> Path:
    """Write the small policy checkpoint of a training checkpoint (or of a run folder's ``best.pt``/``last.pt``)
    to ``out`` (default: ``policy.pt`` next to it). Returns the path written; nothing is written on an error."""
    source = find_policy_source(checkpoint)
    state = _read(source)
    if state["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {str(source)!r} is already a policy file; give a last.pt or best.pt")
    restored = restore_checkpoint(source, num_robots=1)
    try:
        policy_state = {key: value.detach().cpu().clone()
                        for key, value in restored.algo.eval_policy.state_dict().items()}
        record = {
            "format": POLICY_FORMAT,
            "algo_name": state["algo_name"],
            "config": state["config"],
            "eval_policy": policy_state,
            "env_transforms": state["env_transforms"],
            "code": code_state(),
            "source": {"path": str(source), "sha256": file_sha256(source),
                       "env_steps": int(state["loop"]["env_steps"]), "code": state.get("code")},
        }
    finally:
        restored.env.close()
    out = Path(out) if out is not None else source.with_name(POLICY_NAME)
    size = sum(t.numel() * t.element_size() for t in policy_state.values())
    if size > MAX_POLICY_BYTES:
        raise CheckpointError(f"policy of {str(source)!r}: {size / 2**20:.1f} MB of weights is over the "
                              f"{MAX_POLICY_BYTES / 2**20:.0f} MB budget of a policy file")
    atomic_torch_save(record, out)
    return out


def evaluate_checkpoint(
    checkpoint: str | Path,
    *,
    episodes: int = 100,
    num_robots: int | None = None,
    seed: int | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
    out: str | Path | None = None,
    gif: bool = False,
    gif_frames: int = 300,
) -> dict[str, Any]:
    """Evaluate the deterministic policy of a training checkpoint, a policy file (:func:`save_policy`) or a run or
    results folder holding either (:func:`find_policy_source`) on ``episodes`` episodes.

    Writes ``<out>.csv`` (one row per episode) and ``<out>.json`` (summary, per-episode list); ``out`` defaults to
    ``<checkpoint dir>/evaluate_<checkpoint name>``. ``env_overrides`` change the training env's options (e.g.
    another ``stage``); ``seed`` defaults to the training seed + :data:`EVAL_SEED_OFFSET` (the episodes the
    periodic evaluation used). Returns the summary plus ``checkpoint``, ``env_steps`` and the output paths.
    (An exported ``.onnx`` / ``.ts`` file: :func:`tb3nav.platform.exported.evaluate_exported`.)
    """
    restored = restore_policy(checkpoint, num_robots=num_robots, seed=seed, env_overrides=env_overrides, device=device)
    path, cfg, env, algo, seed = restored.path, restored.cfg, restored.env, restored.algo, restored.seed
    frames: list[np.ndarray] | None = [] if gif else None
    try:
        result = evaluate_policy(env, algo.eval_policy, episodes, frames=frames, max_frames=gif_frames, seed=seed)
    finally:
        env.close()
    extra = {"checkpoint": str(path), "env_steps": restored.env_steps, "seed": seed,
             "env": OmegaConf.to_container(cfg.env, resolve=True)}
    stem, summary = write_evaluation(result, path, out, extra)
    if frames:
        summary["gif"] = str(save_gif(frames, stem.with_suffix(".gif")))
    return summary
