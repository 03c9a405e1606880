# @package _global_
# The whole study from scratch (`make study`, issue 18): 360 beams, DreamerV3 (the dreamerv3_small preset) on all
# six stages with 3 seeds, SAC / TD3 / DDPG with 1 seed; 10 beams, all four algorithms with 1 seed. Each job is a
# chain (train.curriculum): stages 1, 2 and 3 alone, stages 4 -> 5 -> 6 one after another, 5 and 6 starting from the
# previous link's final checkpoint (each link has the whole budget). In each grid the chains come first, so that
# the two workers end together.
# Two jobs side by side (joblib), one torch thread each: the two cores of the reference machine.
#
# Budgets per run, sized to what two CPU cores give (results/bench_learner.json), far below the study's (model-free
# 97k-1.48M env steps, DreamerV3 161k-535k):
#   SAC, TD3, DDPG                          20,000 env steps
#   DreamerV3, 10 beams; 360 beams S1       30,000 env steps  (one update every 8 env steps)
#   DreamerV3, 360 beams S2-6              100,000 env steps  (the issue's cap: at 30k none was at 90 %)
# train.total_env_steps is outside the run's config hash, so a finished run whose budget is raised resumes from its
# last checkpoint and goes on as a run of the larger budget would have.
# The measured wall clock per run: docs/training.md, "The study".
# The grids run in this order: DreamerV3's long runs at 360 beams (the study's headline row, the longest jobs),
# DreamerV3 at 360 beams on S1, at 10 beams, then the model-free rows.
runs_root: runs/study
results_root: results
jobs:
  - hydra/launcher=local
  - hydra.launcher.n_jobs=2
  - train.threads=1
  - logger.progress_bar=false
grids:
  dreamerv3_beams360_long:
    - train.curriculum=[4,5,6],[3],[2]
    - seed=0,1,2
    - algo=dreamerv3_small
    - env.beams=360
    - train.total_env_steps=100000
  dreamerv3_beams360_s1:
    - train.curriculum=[1]
    - algo=dreamerv3_small
    - env.beams=360
    - seed=0,1,2
    - train.total_env_steps=30000
  dreamerv3_beams10:
    - train.curriculum=[4,5,6],[1],[2],[3]
    - algo=dreamerv3_small
    - env.beams=10
    - seed=0
    - train.total_env_steps=30000
  model_free:
    - train.curriculum=[4,5,6],[1],[2],[3]
    - algo=sac,td3,ddpg
    - env.beams=10,360
    - seed=0
    - train.total_env_steps=20000
