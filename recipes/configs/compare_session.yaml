# What one sitting (about 1.5 h) of the 2-core machine allows, with the paper's dataset.
#   python recipes/compare.py budget=session dataset=data/SEnv1_200k
# Costs measured here (idle 2-core machine, Dec 2026):
#   data: recipes/collect.py's default 200k rows (the demonstrator's own stochastic episodes, 9:1, no
#     injection) took 1122 s with one worker (results/datasets/SEnv1_200k_own/); pass dataset=<folder>
#     to reuse a collection (else it is collected into data/compare_...); results/session/ used the
#     former default, data/SEnv1_200k (deterministic mean actions + near-miss injection, ~31 min, 2 workers);
#   BC alone on those rows: 67 / 82 / 84 % success on SEnv1's 100 validation tasks after
#     10k / 20k / 40k updates on the former dataset (data policy: 89 %), so 30k updates make a credible
#     baseline;
#   training: 15 IQL runs side by side (bf16, torch.compile) + 5 BC runs side by side;
#   evaluation: every final actor once on 3 x 50 tasks of each room, two policies at a time.
description: >-
  One sitting: the paper's 200k-transition SEnv1 dataset (9:1, LiDAR demonstrator), 30k updates per
  run (the paper: 300k), 5 seeds, final checkpoints (no selection), the full 3 x 50 evaluation tasks
  per room.
seeds: [0, 1, 2, 3, 4]
collect:
  total: 200000
  policy: auto
  num_envs: 8
  segment: 20000
  workers: 2
train:
  steps: 30000
  steps_per_epoch: 1000
  checkpoint_every: 10
  log_every: 1000
  num_threads: 2
  precision: bf16
  compile: true
select: final
eval:
  rooms: [SEnv1, SEnv2, SEnv3]
  trials: 3
  tasks: 50
  workers: 2
sweep:
  ratios: [0.0, 0.005, 0.015, 0.05, natural]
  rooms: [SEnv1]
  tasks: 100
  seeds: [0, 1]
