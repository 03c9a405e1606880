# The study the report compares with: "World Models for Autonomous Navigation of Terrestrial Robots from LIDAR
# observations" (DreamerV3 vs SAC / DDPG / TD3, six stages, 10 and 360 beams, 100 test episodes per cell, one seed
# per cell). Schema: tb3nav.platform.report.StudyConfig. Its budgets: the model-free agents 5,001 episodes
# (97k-1.48M env steps); DreamerV3 at 360 beams 161k-535k env steps per stage.
algorithms:            # table row -> the tb3nav algo configs that run it
  DDPG: [ddpg]
  SAC: [sac]
  TD3: [td3]
  DreamerV3: [dreamerv3, dreamerv3_small]
best_of_evaluations: [DreamerV3]   # the study reports DreamerV3's best periodic evaluation, the others' final one
success:               # beams -> row -> success (%) on stages 1..6
  10:
    DDPG: [100, 77, 99, 89, 90, 71]
    SAC: [99, 89, 96, 95, 84, 56]
    TD3: [100, 85, 100, 94, 93, 75]
    DreamerV3: [100, 99, 99, 96, 87, 80]
  360:
    DDPG: [96, 12, 100, 10, 4, 0]
    SAC: [100, 80, 100, 54, 79, 92]
    TD3: [18, 17, 7, 19, 4, 1]
    DreamerV3: [100, 100, 100, 100, 100, 100]
