"""Warm start (``train.init_from``): a fresh run takes another run's networks, and on request its optimisers
(``train.init_optimizers``) and its env normalisers (``train.init_normalizers``). The replay buffer, the loop's
counters, the algorithm's own counters (:attr:`Algorithm.run_state_keys`) and the RNGs stay the new run's.

The source is a run directory (its ``last.pt``: the final state of a finished run) or a checkpoint file written by
tb3nav-train, of the same algorithm (``algo.name``) and the same parameter shapes (``Algorithm.load_state_dict``
checks them). Anything else is a :class:`ConfigError` ``train.init_from: ...; ...``, raised before the run writes
anything. :func:`warm_start` returns the source's provenance, which the loop keeps in its state and writes into every
evaluation record (``eval.json``), so a results folder shows where its run started.

Example::

    run = build_run(cfg)
    provenance = warm_start(run.algo, run.env, "runs/td3/stage4-beams10-seed0", algo_name="td3")
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torchrl.envs import TransformedEnv

from tb3nav.platform.algorithm import Algorithm
from tb3nav.platform.checkpoint import CheckpointError, load_checkpoint
from tb3nav.platform.cli import one_line
from tb3nav.platform.config import ConfigError
from tb3nav.platform.files import file_sha256

__all__ = ["init_source", "warm_start"]


def init_source(path: str | os.PathLike) -> Path:
    """The checkpoint ``train.init_from`` names: a run directory's ``last.pt``, or the file itself."""
    path = Path(path)
    if path.is_dir():
        if not (path / "last.pt").is_file():
            raise ConfigError(f"train.init_from: {path} holds no last.pt; give the run directory of a finished run, "
                              "or a checkpoint file")
        return path / "last.pt"
    return path


def warm_start(algo: Algorithm, env: TransformedEnv, source: str | os.PathLike, *, algo_name: str,
               optimizers: bool = False, normalizers: bool = False) -> dict[str, Any]:
    """Load the networks of ``source`` (see the module docstring) into ``algo`` and, with ``normalizers``, its env
    transforms' state into ``env``; returns ``{path, sha256, env_steps, stage, beams, optimizers, normalizers}``."""
    path = init_source(source)
    try:
        state = load_checkpoint(path)
    except CheckpointError as error:
        raise ConfigError(f"train.init_from: {error}") from error
    if state["algo_name"] != algo_name:
        raise ConfigError(f"train.init_from: {path} was written by algo {state['algo_name']!r}, this run is algo "
                          f"{algo_name!r}; give a checkpoint of algo {algo_name}, or algo={state['algo_name']}")
    try:
        algo.load_warm_start(state["algorithm"], optimizers=optimizers)
        if normalizers:
            env.transform.load_state_dict(state["env_transforms"])
    except Exception as error:
        raise ConfigError(f"train.init_from: {path} does not fit this run ({one_line(error)[:200]}); give a "
                          "checkpoint of the same algorithm, beam count and network sizes") from error
    env_cfg = state["config"].get("env", {})
    return {"path": str(path), "sha256": file_sha256(path), "env_steps": int(state["loop"]["env_steps"]),
            "stage": env_cfg.get("stage"), "beams": env_cfg.get("beams"), "optimizers": optimizers,
            "normalizers": normalizers}
