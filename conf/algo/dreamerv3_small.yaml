# DreamerV3 for CPU work: the study's preset with smaller networks, for a budget of ~1,000-3,000 updates instead of
# DreamerV3's 10^5-10^6 (a 2-core CPU gives about one update per second: results/bench_learner.json). The choices
# below and the runs behind them: results/dreamerv3/variants/README.md.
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
# Learning rates near DreamerV2's DMC setting (Hafner et al. 2021: model 3e-4, actor and critic 8e-5) instead of
# V3's 1e-4 / 3e-5, which assume 10^5+ updates; no warm-up (V3's 1,000 updates would span the whole CPU run).
model_lr: 3.0e-4
actor_lr: 1.0e-4
critic_lr: 1.0e-4
lr_warmup_steps: 0
# 16 x 32 slices (V3: 16 x 64): half the cost per update, twice the updates for the same replayed transitions; 32
# steps still cover a goal approach with the 15-step imagination.
seq_len: 32
# 64 replayed steps per env step = one 16 x 32 update every 8 env steps (V3: 512, one update per 2 steps).
train_ratio: 64
replay_capacity: 200000
# A quarter of each batch's slices around a stored goal reward (SequenceReplayBuffer): the +100 events are too rare
# early on for the reward head to learn from uniform slices within ~1,000 updates.
reward_replay_fraction: 0.25
# The goal's 2 values x 100 against the 360 scan values in the decoder loss, so that the latent keeps the goal
# (tb3nav-probe measures it: the goal-angle R^2 of the latent).
reco_part_weights:
  goal: 100.0
