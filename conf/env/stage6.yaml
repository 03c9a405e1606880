# Stage 6 of the study (layout in tb3nav/envs/assets/stages.json); every option: tb3nav.envs.nav_env.NavEnvConfig.
defaults:
  - nav_env_schema
  - _self_

stage: "6"
