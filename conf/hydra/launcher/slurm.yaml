# @package hydra.launcher
# A sweep on a SLURM cluster through submitit: one job per run, one CPU-bound learner each.
#   tb3nav-train -m hydra/launcher=slurm hydra.launcher.partition=<yours> algo=td3 env=stage1,stage2 seed=0,1,2
defaults:
  - submitit_slurm
cpus_per_task: 2
mem_gb: 8
timeout_min: 720
