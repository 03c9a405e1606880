# Config of `python -m tb3nav.recipes.report` (schema: tb3nav.recipes.report.ReportConfig). No run directory,
# no log file.
defaults:
  - report_schema
  - study: paper
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: none
  - _self_

# The benchmark records docs/benchmarks.md shows (each file: a list of flat records; missing files are listed as
# not measured). `columns`: those shown when present; empty: every scalar field that varies between records.
benchmarks:
  - file: bench_env.json
    title: Env throughput
    command: make bench-env
    columns: [backend, motion, stage, beams, robots, processes, mode, scan_kernel, robot_steps_per_s, scan_ms,
              motion_ms, load_avg_1min, code_commit, timestamp]
  - file: bench_learner.json
    title: Learner speed
    command: make bench-learner
    columns: [algo, preset, beams, device, threads, s_per_update, updates_per_s, replayed_transitions_per_s,
              flops_per_update, roofline_ratio, sb3_updates_per_s, vs_sb3, trainable_parameters, load_average_1min,
              timestamp]
  - file: backend_agreement.json
    title: Tensor against PyBullet LIDAR (360 beams, random free poses, noise off)
    command: make agreement
    columns: [stage, rays, pybullet_vs_tensor.max_m, pybullet_vs_tensor.p99_9_m, pybullet_vs_tensor.head_on_max_m,
              pybullet_vs_tensor.edge_rays, pybullet_vs_tensor.miss_mismatches, tensor_vs_exact.max_m,
              pybullet_vs_exact.max_m]
  - file: bench_policy.json
    title: Policy latency
  - file: rerun_agreement.json
    title: Cells trained again on later code (per-episode evaluation against the earlier run's)
    command: make rerun-agreement
    columns: [folder, old_code_commit, new_code_commit, code_files_changed, old_success, new_success, env_steps,
              same_start, eval_csv_identical]

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
