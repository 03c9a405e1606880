hydra:
  run:
    dir: .
  sweep:
    dir: .
    subdir: .
  launcher:
    _target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
    n_jobs: 2
    backend: null
    prefer: processes
    require: null
    verbose: 0
    timeout: null
    pre_dispatch: 2*n_jobs
    batch_size: auto
    temp_folder: null
    max_nbytes: null
    mmap_mode: r
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    root: null
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '%(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks: {}
  output_subdir: null
  overrides:
    hydra:
    - hydra/launcher=local
    - hydra.mode=MULTIRUN
    task:
    - experiment=debug
    - train.total_env_steps=64
    - train.eval_every=0
    - train.eval_episodes=2
    - train.checkpoint_every=0
    - logger.progress_bar=false
    - runs_root=/tmp/pytest-of-root/pytest-32/test_sweep_again_skips_finishe0
    - algo=td3
    - seed=0
  job:
    name: train
    chdir: false
    override_dirname: algo=td3,experiment=debug,logger.progress_bar=false,runs_root=/tmp/pytest-of-root/pytest-32/test_sweep_again_skips_finishe0,seed=0,train.checkpoint_every=0,train.eval_episodes=2,train.eval_every=0,train.total_env_steps=64
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/wt/trial
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: tb3nav.conf
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      experiment: debug
      logger: wandb
      algo: td3
      env: stage1
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: stdout
      hydra/hydra_logging: none
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: local
      hydra/output: default
  verbose: false
env:
  stage: '1'
  num_robots: 4
  beams: 10
  beam_layout: uniform
  backend: tensor
  motion: kinematic
  physics_dt: 0.016666666666666666
  lidar_noise: true
  lidar_noise_std: 0.01
  max_linear_velocity: 0.22
  max_angular_velocity: 2.84
  normalization: scaled
  collision_check: clearance
  max_steps: 40
  timeout: truncate
  real_time: false
  ray_threads: 0
  device: cpu
algo:
  name: td3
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
  num_critics: 2
  loss_function: l2
  prefill_steps: 1000
  updates_per_env_step: 1.0
  actor_lr: 0.001
  critic_lr: 0.001
  tau: 0.005
  policy_noise: 0.2
  noise_clip: 0.5
  actor_delay: 2
  exploration:
    kind: gaussian
    sigma: 0.1
    ou_theta: 0.15
    ou_dt: 0.01
    annealing_steps: 0
    final_scale: 1.0
logger:
  wandb: true
  wandb_mode: offline
  project: tb3nav
  log_every: 128
  progress_bar: false
train:
  total_env_steps: 64
  frames_per_batch: 32
  eval_every: 0
  eval_episodes: 2
  eval_num_robots: null
  final_eval: true
  eval_gif: false
  eval_gif_frames: 300
  checkpoint_every: 0
  checkpoint_replay_buffer: true
  resume: true
  algo_preset: debug
  device: cpu
  threads: 1
seed: 0
runs_root: /tmp/pytest-of-root/pytest-32/test_sweep_again_skips_finishe0
run_name: ${algo.name}/stage${env.stage}-beams${env.beams}-seed${seed}
run_dir: ${runs_root}/${run_name}
