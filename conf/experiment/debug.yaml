# @package _global_
# Everything tiny, so that a whole run (collection, updates, evaluation, checkpoints) takes seconds: for CI smoke
# tests and for trying a change. The algorithm's own `presets.debug` shrinks its networks and buffers.
runs_root: runs/debug
env:
  num_robots: 4
  backend: tensor  # the analytic backend: no PyBullet world to build
  max_steps: 40
train:
  total_env_steps: 512
  frames_per_batch: 32
  eval_every: 256
  eval_episodes: 4
  checkpoint_every: 256
  algo_preset: debug
  threads: 1
logger:
  log_every: 128
