# Config of `tb3nav-probe-actions` (schema: tb3nav.recipes.probe_actions.ActionProbeConfig). No run directory,
# no log file: the outputs go next to the policy file.
defaults:
  - probe_actions_schema
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
