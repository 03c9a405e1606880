# DreamerV3 with an MLP (VAE-style) LIDAR encoder, the study's preset: every value is the schema's default
# (tb3nav.modules.dreamer.DreamerV3Config; its `presets.debug` shrinks everything for CI). Evaluation every 5,000 env
# steps on 100 episodes with the policy's mode is an *experiment* setting (conf/experiment/), not an algorithm field.
defaults:
  - dreamerv3_schema
  - _self_
