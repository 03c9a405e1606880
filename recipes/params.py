"""Print the trainable-parameter count of an algorithm for an env as JSON: total and per part.

    python -m tb3nav.recipes.params algo=sac env.beams=10
    tb3nav-params algo=dreamerv3 env.beams=360
    -> {"algo": "dreamerv3", "beams": 360, "total": ..., "encoder": ..., ...}

Takes the same overrides as ``tb3nav-train`` (``train.algo_preset=debug`` counts the debug preset). Nothing is
written: the config is composed with Hydra's compose API, without a run directory.
"""

from __future__ import annotations

import json
import sys

import torch
from hydra import compose, initialize_config_module
from omegaconf import DictConfig

from tb3nav.platform.cli import user_errors
from tb3nav.platform.config import register_configs, validate_run
from tb3nav.platform.loop import build_algorithm, finish_env_stack, make_env_stack


def count_parameters(cfg: DictConfig, overrides: list[str] | None = None) -> dict:
    """``{"algo", "beams", "total", <part>: n, ...}`` from ``Algorithm.num_parameters()`` (one robot's env);
    ``overrides``: the command line ``cfg`` was composed with (its ``algo.`` fields win over an algo preset)."""
    cfg = validate_run(cfg, overrides or [])
    env = make_env_stack(cfg.env, seed=cfg.seed, num_robots=1)
    try:
        algo = build_algorithm(cfg.algo, env, torch.device("cpu"))
        finish_env_stack(env, algo)
        counts = dict(algo.num_parameters())
    finally:
        env.close()
    if "total" not in counts:
        raise ValueError(f"algo {cfg.algo.name!r}: num_parameters() must return a 'total' entry, got {sorted(counts)}")
    return {"algo": cfg.algo.name, "beams": cfg.env.beams, **counts}


@user_errors
def main(argv: list[str] | None = None) -> None:
    """Console entry point (``tb3nav-params``): Hydra overrides as arguments."""
    register_configs()
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        overrides = list(sys.argv[1:] if argv is None else argv)
        cfg = compose(config_name="config", overrides=overrides)
    print(json.dumps(count_parameters(cfg, overrides)))


if __name__ == "__main__":
    main()
