# Root of the tb3nav config tree (schema: tb3nav.platform.config.RunConfig).
#   python -m tb3nav.recipes.train algo=sac env=stage1 env.beams=10 seed=0
#   python -m tb3nav.recipes.train algo=td3 experiment=debug          # a whole run in seconds
# Groups: env/ (one file per stage), algo/ (one per algorithm), logger/, experiment/ (# @package _global_ presets).
defaults:
  - run_schema
  - env: stage1
  - algo: sac
  - logger: wandb
  - experiment: null
  - _self_

hydra:
  run:
    dir: ${run_dir}
  sweep:
    dir: ${runs_root}/multirun
    subdir: ${hydra.job.num}
  job:
    chdir: false  # paths stay relative to where the command ran; assets are read through importlib.resources
