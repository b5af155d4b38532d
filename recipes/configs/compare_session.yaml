# What one sitting (about an hour) of the shared 2-core machine allows, measured costs:
#   LiDAR step ~3 ms per robot (1080 rays), planner expert ~2-3 ms per robot-step, stock IQL ~95 updates/s.
#   collection 30k rows ~10-15 min (reuse a dataset with dataset=... to skip it),
#   training 4 methods x 3 seeds x 10k updates ~25 min (single thread: others share the cores),
#   evaluation 12 policies x 3 rooms x 3 x 50 tasks (<= 200 steps) ~20-30 min.
description: >-
  One sitting: 30k transitions (9:1) from the data policy (demonstrator if present, else the
  planner), 10k updates per run, 3 seeds, final checkpoints, the full 3 x 50 evaluation tasks per room.
seeds: [0, 1, 2]
collect:
  total: 30000
  policy: auto
  num_envs: 8
  segment: 5000
train:
  steps: 10000
  steps_per_epoch: 1000
  checkpoint_every: 2
  log_every: 500
select: final
eval:
  rooms: [SEnv1, SEnv2, SEnv3]
  trials: 3
  tasks: 50
sweep:
  ratios: [0.0, 0.005, 0.015, 0.05, natural]
  rooms: [SEnv1, SEnv2, SEnv3]
  tasks: 30
