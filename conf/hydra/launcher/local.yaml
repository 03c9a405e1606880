# @package hydra.launcher
# A sweep on this machine: joblib runs the sweep's jobs side by side, one per core (give each train.threads=1).
#   tb3nav-train -m hydra/launcher=local algo=td3,sac env=stage1,stage2 seed=0,1,2 train.threads=1
defaults:
  - joblib
n_jobs: 2
