# Root of the tb3nav config tree (schema: tb3nav.platform.config.RunConfig).
#   python -m tb3nav.recipes.train algo=sac env=stage1 env.beams=10 seed=0
#   python -m tb3nav.recipes.train algo=td3 experiment=debug          # a whole run in seconds
# Groups: env/ (one file per stage), algo/ (one per algorithm), logger/, experiment/ (# @package _global_ presets).
defaults:
  - run_schema
  - env: stage1
  - algo: td3  # the default recipe (`make train`): TD3 reached 100 % on stage 1 / 10 beams by 10k env steps here
  - logger: wandb
  - _self_
  - experiment: null  # after _self_: an experiment preset overrides this file's values (e.g. the budget below)

hydra:
  run:
    dir: ${run_dir}
  sweep:
    dir: ${runs_root}/multirun
    subdir: ${hydra.job.num}
  job:
    chdir: false  # paths stay relative to where the command ran; assets are read through importlib.resources

# The default recipe's budget: about 6 minutes on 2 CPU cores (results/td3/stage1-beams10-seed0). Any run can set
# its own, e.g. train.total_env_steps=100000.
train:
  total_env_steps: 20000
