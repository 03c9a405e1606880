# DDPG (Lillicrap et al. 2016) = TD3 with options: one critic, no target-policy smoothing, actor delay 1, OU noise,
# DDPG's actor learning rate and tau. Same schema and class as td3.yaml (tb3nav.modules.model_free.TD3Config / TD3);
# only what differs from TD3's defaults is here.
defaults:
  - ddpg_schema
  - _self_

name: ddpg
actor_lr: 1.0e-4
tau: 0.001
num_critics: 1
policy_noise: 0.0
noise_clip: 0.0
actor_delay: 1
exploration:
  kind: ou     # Ornstein-Uhlenbeck, reset at episode start (needs is_init: the algorithm adds InitTracker)
  sigma: 0.2   # Lillicrap et al. 2016: theta 0.15 (the schema's default), sigma 0.2
