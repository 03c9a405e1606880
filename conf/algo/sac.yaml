# Soft Actor-Critic (v2, auto-tuned alpha) with the study's hyperparameters: every value is the schema's default
# (tb3nav.modules.model_free.SACConfig; its `presets.debug` shrinks the networks and the buffer for CI).
defaults:
  - sac_schema
  - _self_
