# @package _global_
# The whole study from scratch (`make study`, issue 18): 360 beams, DreamerV3 (the dreamerv3_small preset) on all
# six stages with 3 seeds, SAC / TD3 / DDPG with 1 seed; 10 beams, all four algorithms with 1 seed. Each job is a
# chain (train.curriculum): stages 1, 2 and 3 alone, stages 4 -> 5 -> 6 one after another, 5 and 6 starting from the
# previous link's final checkpoint. Budget: 100k env steps per run (every algorithm), the issue's ceiling.
# Two jobs side by side (joblib), one torch thread each: the two cores of the reference machine.
runs_root: runs/study
results_root: results
jobs:
  - hydra/launcher=local
  - hydra.launcher.n_jobs=2
  - train.threads=1
  - logger.progress_bar=false
  - train.total_env_steps=100000
grids:
  dreamerv3_beams360:
    - algo=dreamerv3_small
    - env.beams=360
    - seed=0,1,2
    - train.curriculum=[1],[2],[3],[4,5,6]
  model_free_beams360:
    - algo=sac,td3,ddpg
    - env.beams=360
    - seed=0
    - train.curriculum=[1],[2],[3],[4,5,6]
  all_beams10:
    - algo=dreamerv3_small,sac,td3,ddpg
    - env.beams=10
    - seed=0
    - train.curriculum=[1],[2],[3],[4,5,6]
