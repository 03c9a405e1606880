env:
  stage: '3'
  num_robots: 8
  beams: 360
  beam_layout: uniform
  backend: pybullet
  motion: kinematic
  physics_dt: 0.016666666666666666
  lidar_noise: true
  lidar_noise_std: 0.01
  max_linear_velocity: 0.22
  max_angular_velocity: 2.84
  normalization: scaled
  collision_check: clearance
  max_steps: null
  timeout: truncate
  real_time: false
  ray_threads: 0
  device: cpu
algo:
  name: ddpg
  builder: tb3nav.modules.model_free:build_td3
  presets:
    debug:
      actor_hidden:
      - 32
      - 32
      critic_hidden:
      - 32
      - 32
      batch_size: 32
      replay_size: 2000
      prefill_steps: 64
  actor_hidden:
  - 400
  - 300
  critic_hidden:
  - 400
  - 300
  gamma: 0.99
  batch_size: 128
  replay_size: 100000
  num_critics: 1
  loss_function: l2
  prefill_steps: 1000
  updates_per_env_step: 1.0
  compile_loss: false
  actor_lr: 0.0001
  critic_lr: 0.001
  tau: 0.001
  policy_noise: 0.0
  noise_clip: 0.0
  actor_delay: 1
  exploration:
    kind: ou
    sigma: 0.2
    ou_theta: 0.15
    ou_dt: 0.01
    annealing_steps: 0
    final_scale: 1.0
logger:
  wandb: true
  wandb_mode: offline
  project: tb3nav
  log_every: 1000
  progress_bar: false
train:
  total_env_steps: 20000
  frames_per_batch: 64
  eval_every: 5000
  eval_episodes: 100
  eval_num_robots: null
  final_eval: true
  eval_gif: false
  eval_gif_frames: 300
  checkpoint_every: 5000
  checkpoint_replay_buffer: true
  resume: true
  algo_preset: null
  device: cpu
  threads: 1
  init_from: null
  init_optimizers: false
  init_normalizers: false
  curriculum: null
seed: 0
runs_root: runs/study
run_name: ddpg/stage3-beams360-seed0
run_dir: runs/study/ddpg/stage3-beams360-seed0
