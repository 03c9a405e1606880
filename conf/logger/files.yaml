# metrics.jsonl + metrics.csv in the run dir only (no wandb).
defaults:
  - logger_schema
  - _self_

wandb: false
