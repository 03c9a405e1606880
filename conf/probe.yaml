# Config of `tb3nav-probe` (schema: tb3nav.recipes.probe_world_model.ProbeConfig). No run directory, no log file:
# the outputs go next to the checkpoint.
defaults:
  - probe_schema
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
