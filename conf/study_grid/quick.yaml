# @package _global_
# `make study-quick`: the study's whole path (launcher, curriculum, export, report) on a debug grid in minutes:
# TD3 and DreamerV3, seeds 0 and 1, the chain stage 4 -> 5 (stage 5 starts from stage 4's final checkpoint), 256
# env steps per run. Everything goes under runs/study-quick; the committed results/, docs/ and README are untouched.
runs_root: runs/study-quick
results_root: ${runs_root}/results
jobs:
  - hydra/launcher=local
  - hydra.launcher.n_jobs=2
  - train.threads=1
  - logger.progress_bar=false
  - experiment=debug
  - logger=files
  - train.total_env_steps=256
  - train.eval_every=128
  - train.eval_episodes=4
  - train.checkpoint_every=0
grids:
  quick:
    - algo=td3,dreamerv3
    - seed=0,1
    - train.curriculum=[4,5]
report:
  - docs_dir=null
  - readme=null
