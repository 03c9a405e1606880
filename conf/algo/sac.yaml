# Soft Actor-Critic (v2, auto-tuned alpha) with the study's hyperparameters. Schema: tb3nav.modules.model_free.SACConfig.
defaults:
  - sac_schema
  - _self_

name: sac
builder: "tb3nav.modules.model_free:build_sac"
actor_hidden: [400, 300]
critic_hidden: [400, 300]
actor_lr: 3.0e-4
critic_lr: 3.0e-4
alpha_lr: 3.0e-4
gamma: 0.99
tau: 0.001
batch_size: 128
replay_size: 100000
reward_scale: 2.0          # Haarnoja et al. 2018a sec. 5.2; applied to the sampled batch copy in update()
alpha_init: 1.0
fixed_alpha: false
target_entropy: null       # null = -|A| (Haarnoja et al. 2018b)
actor_scale_lb: 0.1
num_critics: 2
loss_function: l2
prefill_steps: 1000        # uniformly random env steps before the first update (~8 batches of 128)
updates_per_env_step: 1.0

presets:
  debug:
    actor_hidden: [32, 32]
    critic_hidden: [32, 32]
    batch_size: 32
    replay_size: 2000
    prefill_steps: 64
