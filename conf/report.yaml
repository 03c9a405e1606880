# Config of `python -m tb3nav.recipes.report` (schema: tb3nav.recipes.report.ReportConfig). No run directory,
# no log file.
defaults:
  - report_schema
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
