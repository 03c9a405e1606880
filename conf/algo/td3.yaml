# TD3 (Fujimoto et al. 2018) with the study's hyperparameters: every value is the schema's default
# (tb3nav.modules.model_free.TD3Config, shared with DDPG, which is this algorithm with options: see ddpg.yaml).
defaults:
  - td3_schema
  - _self_
