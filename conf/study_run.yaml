# Config of `python -m tb3nav.recipes.study` (schema: tb3nav.recipes.study.StudyRunConfig): the study's grid
# (conf/study_grid/: full for `make study`, quick for `make study-quick`), run through a Hydra launcher, then the
# export of the finished runs and the report. It writes no run directory or log of its own.
defaults:
  - study_run_schema
  - study_grid: full
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
