# make demo: the whole pipeline in a few minutes on a 2-core machine (numbers mean nothing at this size).
description: >-
  Smoke-size run of the paper's experiment: 3k transitions (9:1) collected with the PlannerExpert
  in SEnv1, 300 updates per method, 1 seed, final checkpoints, 3 trials x 10 tasks per room.
seeds: [0]
collect:
  total: 3000
  policy: expert        # reproducible from a clean clone (no demonstrator checkpoint needed)
  num_envs: 8
  segment: 1600
  inject: near_miss     # the clean PlannerExpert never collides: D_col comes from near-miss branches
  noise: none           # its clean (deterministic) actions, as before issue 12
  p_arm: 0.5            # start with more near-miss branches: the 10% collision rows come in fewer segments
train:
  steps: 300
  steps_per_epoch: 100
  checkpoint_every: 1
  log_every: 100
select: final
eval:
  rooms: [SEnv1, SEnv2, SEnv3]
  trials: 3
  tasks: 10
sweep:
  ratios: [0.0, 0.005, 0.015, 0.05, natural]
  rooms: [SEnv1]
  tasks: 10
