# metrics.jsonl + metrics.csv in the run dir, and a wandb run (offline unless WANDB_MODE says otherwise): the
# schema's defaults.
defaults:
  - logger_schema
  - _self_
