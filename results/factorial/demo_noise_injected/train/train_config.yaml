name: factorial/demo_noise_injected/train
budget: session
mode: train
description: 'One sitting: the paper''s 200k-transition SEnv1 dataset (9:1, LiDAR
  demonstrator), 30k updates per run (the paper: 300k), 5 seeds, final checkpoints
  (no selection), the full 3 x 50 evaluation tasks per room.'
dataset: data/SEnv1_200k_own_injected
data_dir: ''
run_root: runs/factorial/demo_noise_injected
demonstrator:
- results/demonstrator/demonstrator.pt
- runs/demonstrator/demonstrator.pt
methods:
- bc
- iql_so
- iql_ca
seeds:
- 0
- 1
- 2
robot: turtlebot
collect:
  scenario: SEnv1
  total: 200000
  exp_ratio: 0.9
  policy: auto
  seed: 0
  workers: 2
  num_envs: 8
  frames_per_batch: 25
  segment: 20000
  p_arm: 0.2
  inject: none
  noise: sample
  noise_scale: 0.424
  noise_std:
  - 0.05
  - 0.3
  noise_corr: 0.8
  calibration: ''
  progress: true
train:
  steps: 30000
  steps_per_epoch: 1000
  checkpoint_every: 10
  log_every: 1000
  batch_size: 256
  ratio: 0.015
  temperature: 1.0
  reward_scale: 1.0
  crash_oversample: 1
  hidden:
  - 256
  - 256
  num_threads: 2
  engine: stack
  precision: fp32
  compile: true
  progress: false
  logger: csv
  device: cpu
select: final
select_rooms:
- SEnv1
select_tasks: 20
select_every: 0
eval:
  rooms:
  - SEnv1
  - SEnv2
  - SEnv3
  trials: 3
  tasks: 50
  max_steps: 0
  workers: 2
figure_room: SEnv3
n_boot: 4000
sweep:
  ratios:
  - 0.0
  - 0.005
  - 0.015
  - 0.05
  - natural
  rooms:
  - SEnv1
  tasks: 100
  seeds:
  - 0
  - 1
launcher: local
ray:
  address: ''
  num_cpus: 0
  max_retries: 3
