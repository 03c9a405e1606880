# Config of `tb3nav-evaluate` (schema: tb3nav.recipes.evaluate.EvaluateConfig). No run directory, no log file:
# the outputs go next to the checkpoint.
defaults:
  - evaluate_schema
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
