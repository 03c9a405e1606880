"""Train one algorithm on the navigation env through the shared loop (:func:`tb3nav.platform.loop.train`).

    python -m tb3nav.recipes.train algo=sac env=stage1 env.beams=10 seed=0
    tb3nav-train algo=dreamerv3_small env=stage1 env.beams=360
    python -m tb3nav.recipes.train algo=td3 experiment=debug            # a whole run in seconds
    python -m tb3nav.recipes.train algo=sac experiment=paper            # the study code's 0.1 m/s, 0.2 rad/s
    tb3nav-train algo=sac env=stage5 train.init_from=runs/sac/stage4-beams10-seed0   # warm start
    tb3nav-train algo=sac 'train.curriculum=[4,5,6]'                    # a chain: stage 4, then 5, then 6

The run directory is ``runs/<algo>/stage<k>-beams<b>-seed<s>`` (``run_dir=...`` to change it); running the same
command again resumes it from its last checkpoint (a chain: each link in its own directory, see
:mod:`tb3nav.platform.curriculum`). ``--cfg job`` prints the composed config. A user error (a config
value, a checkpoint, a run directory in use, ...) prints one line and exits with status 2, writing nothing.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from tb3nav.platform.cli import check_overrides, user_errors
from tb3nav.platform.config import register_configs
from tb3nav.platform.curriculum import train_curriculum


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="config")
@user_errors
def _train(cfg: DictConfig) -> None:
    train_curriculum(cfg)


def main() -> None:
    """Console entry point (``tb3nav-train``)."""
    register_configs()
    check_overrides("config")
    _train()


if __name__ == "__main__":
    main()
