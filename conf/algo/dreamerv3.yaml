# DreamerV3 with an MLP (VAE-style) LIDAR encoder, the study's preset: every value but the actor's distribution is
# the schema's default (tb3nav.modules.dreamer.DreamerV3Config), plus a `debug` preset that shrinks everything for
# CI. Evaluation every 5,000 env steps on 100 episodes with the policy's mode is an *experiment* setting
# (conf/experiment/), not an algorithm field.
defaults:
  - dreamerv3_schema
  - _self_

# DreamerV3's continuous actor (danijar/dreamerv3 nets.py, Dist): a normal around tanh(mean), here truncated to the
# action box. The schema's default, tanh_normal, squashes the sample instead (its entropy has no floor: an actor
# that saturates stops exploring, docs/training.md) and is what runs made before this field still load with.
policy_dist: trunc_normal
# torch.compile of the three losses' forwards (tb3nav.modules.compiled: cached on disk, eager with one warning where
# no compiler works): faster updates for a one-off compile per thread count (results/bench_learner_compile_losses.json,
# results/bench_train.json, docs/training.md).
compile_losses: true

presets:
  debug:  # a world model and a replay small enough for a whole CI run in seconds (train.algo_preset=debug)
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
    compile_losses: false  # a cold compile takes minutes: CI runs the eager path
