# DreamerV3 for CPU work: the study's preset with smaller networks and a CPU-sized train ratio
# (32 replayed steps per env step = 1 update of 16 x 64 every 32 env steps; shared/notes/performance.md).
defaults:
  - dreamerv3
  - _self_

name: dreamerv3_small
deter: 128
hidden: 128
stoch: 8
classes: 8
encoder_layers: 3
encoder_units: 256
decoder_layers: 3
decoder_units: 256
head_layers: 2
head_units: 128
actor_layers: 2
actor_units: 128
critic_layers: 2
critic_units: 128
train_ratio: 32
replay_capacity: 200000
