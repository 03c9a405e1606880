# DreamerV3 with an MLP (VAE-style) LIDAR encoder: the study's preset (tb3nav.modules.dreamer.DreamerV3Config).
# Evaluation every 5,000 env steps on 100 episodes with the policy's mode is an *experiment* setting
# (conf/experiment/), not an algorithm field.
defaults:
  - dreamerv3_schema
  - _self_

name: dreamerv3
builder: tb3nav.modules.dreamer:build_dreamerv3
observation_key: observation

# world model (danijar/dreamerv3 names): deterministic 256, hidden 256, stochastic 16 x 16, 8 GRU blocks
deter: 256
hidden: 256
stoch: 16
classes: 16
num_blocks: 8
dynamics_layers: 1
prior_layers: 2
posterior_layers: 1
encoder_layers: 5
encoder_units: 512
decoder_layers: 5
decoder_units: 512
head_layers: 2          # reward and continuation heads
head_units: 256
num_bins: 255
unimix: 0.01
norm_eps: 1.0e-4

# actor-critic in imagination
actor_layers: 2
actor_units: 256
critic_layers: 2
critic_units: 256
policy_min_std: 0.1
policy_max_std: 1.0
imagination_horizon: 15
discount: 0.997          # continuation target scale; lambda-returns use gamma=1 (TorchRL recipe)
lmbda: 0.95
entropy_bonus: 3.0e-4
use_reinforce: true      # false: dynamics (reparameterised) gradients
return_norm_rate: 0.01
return_norm_low_quantile: 0.05
return_norm_high_quantile: 0.95
return_norm_min_scale: 1.0
slow_critic_regularization: 1.0
slow_critic_tau: 0.02

# world-model loss
free_bits: 1.0
lambda_dynamic: 1.0
lambda_representation: 0.1
lambda_reco: 1.0
reco_part_weights: {}     # e.g. {goal: 100}: extra decoder weight on a part of the observation (PartWeightedModelLoss)
lambda_reward: 1.0
lambda_continue: 1.0
replay_value_loss_weight: 0.3

# optimiser (DreamerV3Optimizer: AGC 0.3, LaProp-style RMS, momentum)
model_lr: 1.0e-4
actor_lr: 3.0e-5
critic_lr: 3.0e-5
agc: 0.3
optimizer_eps: 1.0e-20
lr_warmup_steps: 1000

# replay: 16 slices x 64 steps per update; 512 replayed steps per env step = 0.5 updates per env step
batch_size: 16
seq_len: 64
train_ratio: 512
replay_capacity: 500000
prefill_steps: 500
reward_replay_fraction: 0.0   # >0: that share of the slices is drawn around stored goal rewards (not in the study)

# execution (compile / CUDA graph: TorchRL's DreamerV3OptimizationStepper; cudagraph needs CUDA)
compile_train_step: false
cudagraph: false
rssm_scan_unroll: 8
mixed_precision: false

presets:
  debug:
    deter: 16
    hidden: 16
    stoch: 4
    classes: 4
    encoder_layers: 1
    encoder_units: 32
    decoder_layers: 1
    decoder_units: 32
    head_layers: 1
    head_units: 16
    actor_layers: 1
    actor_units: 16
    critic_layers: 1
    critic_units: 16
    imagination_horizon: 4
    batch_size: 4
    seq_len: 8
    train_ratio: 8
    replay_capacity: 4096
    prefill_steps: 16
    lr_warmup_steps: 0
