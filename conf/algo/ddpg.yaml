# DDPG (Lillicrap et al. 2016) = TD3 with options: one critic, no target-policy smoothing, actor delay 1, OU noise,
# DDPG learning rates and tau. Same schema and class as td3.yaml (tb3nav.modules.model_free.TD3Config / TD3).
defaults:
  - ddpg_schema
  - _self_

name: ddpg
builder: "tb3nav.modules.model_free:build_td3"
actor_hidden: [400, 300]
critic_hidden: [400, 300]
actor_lr: 1.0e-4
critic_lr: 1.0e-3
gamma: 0.99
tau: 0.001
batch_size: 128
replay_size: 100000
num_critics: 1
policy_noise: 0.0
noise_clip: 0.0
actor_delay: 1
exploration:
  kind: ou                 # Ornstein-Uhlenbeck, reset at episode start (needs is_init: the algorithm adds InitTracker)
  sigma: 0.2               # Lillicrap et al. 2016: theta 0.15, sigma 0.2
  ou_theta: 0.15
  ou_dt: 0.01
  annealing_steps: 0
  final_scale: 1.0
loss_function: l2
prefill_steps: 1000
updates_per_env_step: 1.0

presets:
  debug:
    actor_hidden: [32, 32]
    critic_hidden: [32, 32]
    batch_size: 32
    replay_size: 2000
    prefill_steps: 64
