# @package _global_
# The study code's robot and observation (its turtle_env/turtle.py), where it differs from the Burger defaults:
env:
  max_linear_velocity: 0.1   # m/s at action[0] = 1 (Burger: 0.22)
  max_angular_velocity: 0.2  # rad/s at action[1] = ±1 (Burger: 2.84)
  beam_layout: paper         # for 10 beams, the code's indices 0, 39, ..., 351
  normalization: tanh        # tanh of the raw ranges, distance, angle and action
  collision_check: paper     # minimum observed beam under 0.2 m, plus body contact
  # The study also ended episodes at the timeout as terminal; that is `env.timeout=terminate` (not set here: a
  # timeout is a truncation, and value targets must bootstrap through it).
