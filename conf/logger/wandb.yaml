# metrics.jsonl + metrics.csv in the run dir, and a wandb run (offline unless WANDB_MODE says otherwise).
defaults:
  - logger_schema
  - _self_

wandb: true
wandb_mode: offline
