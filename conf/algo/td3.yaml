# TD3 (Fujimoto et al. 2018) with the study's hyperparameters. Schema: tb3nav.modules.model_free.TD3Config
# (shared with DDPG, which is this algorithm with options: see ddpg.yaml).
defaults:
  - td3_schema
  - _self_

name: td3
builder: "tb3nav.modules.model_free:build_td3"
actor_hidden: [400, 300]
critic_hidden: [400, 300]
actor_lr: 1.0e-3
critic_lr: 1.0e-3
gamma: 0.99
tau: 0.005
batch_size: 128
replay_size: 100000
num_critics: 2             # clipped double-Q
policy_noise: 0.2          # target-policy smoothing std
noise_clip: 0.5
actor_delay: 2             # critic updates per actor + target update
exploration:
  kind: gaussian
  sigma: 0.1               # N(0, 0.1^2) in action units, projected onto the action bounds
  annealing_steps: 0       # constant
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
