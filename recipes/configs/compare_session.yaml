# What one sitting (1-2 h) of the 2-core machine allows.  Costs measured here (Dec 2026, while other
# jobs kept the load average at 4-6, i.e. ~2-3x slower than an idle machine):
#   make demo (budget=demo): 5.6 min wall; collection 3k rows = 6.2k env frames in 135 s (46 frames/s,
#     PlannerExpert, 8 robots), 4 x 300 updates in 57 s (IQL ~18-25 updates/s incl. set-up; BC ~100/s),
#     evaluation of 4 policies x 90 episodes in 113 s;
#   LiDAR: 14.7 us per ray (30 m rays) under that load, 2-3 us idle; 1080 rays per robot-step;
#   the Evaluator skips finished robots (no policy call, zero command, no rays): 2.3-3x faster.
# Estimate for this preset on an idle machine: collection ~10-15 min (~40k frames; reuse a dataset
# with dataset=... to skip it), training 9 IQL runs x 10k updates: ~16 min at the stock ~95/s one by one,
# less with train.engine=stack (default: all runs side by side; make demo's 4 x 300 took 20 s under load),
# evaluation 12 policies x 450 episodes (~60-100 steps each) ~25-40 min: about 1-1.2 h (x2-3 under load).
description: >-
  One sitting: 20k transitions (9:1) from the data policy (LiDAR demonstrator if its checkpoint
  exists, else the planner), 10k updates per run, 3 seeds, final checkpoints, the full 3 x 50
  evaluation tasks per room.
seeds: [0, 1, 2]
collect:
  total: 20000
  policy: auto
  num_envs: 8
  segment: 4000
train:
  steps: 10000
  steps_per_epoch: 1000
  checkpoint_every: 2
  log_every: 500
  num_threads: 2
select: final
eval:
  rooms: [SEnv1, SEnv2, SEnv3]
  trials: 3
  tasks: 50
sweep:
  ratios: [0.0, 0.005, 0.015, 0.05, natural]
  rooms: [SEnv1, SEnv2, SEnv3]
  tasks: 30
