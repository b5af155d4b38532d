# The paper's protocol: 200k transitions (9:1) in SEnv1, 300k updates, 5 seeds, 3 x 50 tasks per room.
# Data: the chosen dataset is the RL data policy's (results/factorial: better for every method on validation
# tasks): dataset=data/SEnv1_200k_rl, collected by results/datasets/SEnv1_200k_rl/command.txt. Without
# dataset= the `collect` section below collects with that command's settings (the RL policy at its calibrated
# noise, one worker) into data/compare_full_...; whether its rows equal data/SEnv1_200k_rl's shows in the
# dataset fingerprint that every published actor records (a differing collection trains its runs again).
# Selection rule and cost: each run's snapshots at 50k, 100k, ..., 300k updates (6 candidates) on SEnv1's 100
# validation tasks (one trial): 6 x 20 runs x 100 = 12,000 episodes, written to summary.json as
# selection_episodes (every 10k snapshot instead, select_every=0: 30 x 20 x 100 = 60,000 episodes).
description: >-
  The paper's protocol (Table II and text): 200k transitions, success:collision 9:1, 300k updates
  (1000 per epoch, snapshot every 10 epochs), 5 training seeds, checkpoints selected on 100 SEnv1
  validation tasks among each run's snapshots every 50k updates (6 per run), 3 evaluation trials x 50
  tasks per room.
seeds: [0, 1, 2, 3, 4]
collect:
  total: 200000
  policy: results/rl_policy/rl_policy.pt
  calibration: results/datasets/calibration_rl_policy.json   # its chosen noise (noise=sample, noise_scale 6)
  num_envs: 8
  segment: 20000
  workers: 1
train:
  steps: 300000
  steps_per_epoch: 1000
  checkpoint_every: 10
  log_every: 1000
  num_threads: 2
  precision: fp32      # every run in float32, whatever machine trains it: the protocol is trained method by
                        # method over several sittings (README), and bf16 on one machine but not another would
                        # confound the methods (train.precision=auto: bf16 where native, 2.4x faster, results/full_timing)
  compile: true         # ~25 s to build on 2 cores; 1.3-1.8x faster (bench/train_throughput.py)
select: validation
select_rooms: [SEnv1]
select_tasks: 100
select_every: 50000    # candidates: every 50k updates (the last one included), not every 10k snapshot
eval:
  rooms: [SEnv1, SEnv2, SEnv3]
  trials: 3
  tasks: 50
  workers: 2
sweep:
  ratios: [0.0, 0.005, 0.015, 0.05, natural]
  rooms: [SEnv1, SEnv2, SEnv3]
  tasks: 100
