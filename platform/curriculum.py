"""A curriculum: a chain of stages that one command (one job of a sweep) trains one after another.

``train.curriculum=[4,5,6]`` turns one config into three *links*. Link ``k`` is the same config with
``env.stage`` set to its stage and ``train.curriculum`` cleared, so it lives in its own run directory
(``runs/<algo>/stage5-beams360-seed0``, ...), exactly where a plain run of that stage would, and ``export_run``
exports it like any other run. Every link after the first starts from the previous link's final checkpoint
(``train.init_from=<previous run_dir>``); the first one keeps the job's own ``train.init_from``, if any.

The order holds under any Hydra launcher (joblib, submitit): a chain is one job, and its links run in that job's
process one after another. Run again, the chain skips its finished links (the loop's "already finished" check),
resumes a killed one from its own ``last.pt`` (which wins over ``init_from``), then goes on. In a sweep::

    tb3nav-train -m hydra/launcher=local algo=td3,sac 'train.curriculum=[1],[2],[3],[4,5,6]' train.threads=1
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig
from torchrl.envs import EnvBase

from tb3nav.platform.config import ConfigError, TrainConfig, as_schema, validate_run
from tb3nav.platform.loop import train

__all__ = ["curriculum_links", "train_curriculum"]

log = logging.getLogger(__name__)


def curriculum_links(cfg: DictConfig) -> list[DictConfig]:
    """The validated config of every link of ``cfg.train.curriculum`` (``[cfg]`` itself when it is null). Links
    whose run directories coincide (a ``run_dir`` without the stage in it) are refused."""
    as_schema(cfg.train, TrainConfig, "train")  # the chain itself (its links clear train.curriculum)
    stages = cfg.train.curriculum
    if not stages:
        return [validate_run(cfg)]
    links: list[DictConfig] = []
    for stage in stages:
        link = copy.deepcopy(cfg)
        link.train.curriculum = None
        link.env.stage = stage
        if links:
            link.train.init_from = str(links[-1].run_dir)
        links.append(validate_run(link))
    run_dirs = [str(link.run_dir) for link in links]
    if len(set(run_dirs)) < len(run_dirs):
        raise ConfigError(f"train.curriculum: the links {list(stages)} share run_dir {run_dirs[0]!r}; leave run_dir "
                          "to its default, or put ${env.stage} in it")
    return links


def train_curriculum(cfg: DictConfig, env_factory: Callable[..., EnvBase] | None = None) -> list[dict[str, Any]]:
    """Train every link of ``cfg``'s chain in order (see the module docstring); returns each link's final loop state
    (:func:`tb3nav.platform.loop.train`). Every link's config is checked before the first one starts."""
    links = curriculum_links(cfg)
    results = []
    for number, link in enumerate(links, 1):
        if len(links) > 1:
            log.info("curriculum link %d/%d: stage %s in %s%s", number, len(links), link.env.stage,
                     Path(link.run_dir), f", from {link.train.init_from}" if link.train.init_from else "")
        results.append(train(link, env_factory))
    return results
