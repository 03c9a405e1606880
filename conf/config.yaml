# Root of the tb3nav config tree (schema: tb3nav.platform.config.RunConfig).
#   python -m tb3nav.recipes.train algo=sac env=stage1 env.beams=10 seed=0
#   python -m tb3nav.recipes.train algo=td3 experiment=debug          # a whole run in seconds
# Groups: env/ (one file per stage), algo/ (one per algorithm), logger/, experiment/ (# @package _global_ presets).
defaults:
  - run_schema
  - env: stage1
  - algo: td3  # the default recipe (`make train`): the algorithm that learns stage 1 fastest on a CPU (results/td3/)
  - logger: wandb
  - _self_
  - experiment: null  # after _self_: an experiment preset overrides this file's values (e.g. the budget below)
  - override hydra/job_logging: stdout  # the loop itself writes <run_dir>/train.log, once the run has started
  - override hydra/hydra_logging: none

# Hydra writes nothing of its own: a command whose config is invalid, or whose run directory is in use, must leave
# no trace, so the run directory and its record (config.yaml, train.log) are written by the loop once the run starts.
hydra:
  run:
    dir: .
  sweep:  # a multirun's own record (multirun.yaml, submitit's job files) goes under runs_root, never the cwd
    dir: ${runs_root}/multirun
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false  # paths stay relative to where the command ran; assets are read through importlib.resources

# The default recipe's budget (minutes on a CPU; results/td3/stage1-beams10-seed0 for the figures). Any run can set
# its own, e.g. train.total_env_steps=100000.
train:
  total_env_steps: 20000
