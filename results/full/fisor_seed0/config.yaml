name: full
budget: full
mode: compare
description: 'The paper''s protocol (Table II and text): 200k transitions, success:collision
  9:1, 300k updates (1000 per epoch, snapshot every 10 epochs), 5 training seeds,
  checkpoints selected on 100 SEnv1 validation tasks among each run''s snapshots every
  50k updates (6 per run), 3 evaluation trials x 50 tasks per room.'
dataset: data/SEnv1_200k_rl
data_dir: ''
run_root: ''
demonstrator:
- results/demonstrator/demonstrator.pt
- runs/demonstrator/demonstrator.pt
methods:
- bc
- iql_ca
- fisor
seeds:
- 0
robot: turtlebot
collect: 'not used: dataset=data/SEnv1_200k_rl was given (its metadata.json records
  how it was collected)'
train:
  steps: 300000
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
select: validation
select_rooms:
- SEnv1
select_tasks: 100
select_every: 50000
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
  - SEnv2
  - SEnv3
  tasks: 100
  seeds: []
launcher: local
ray:
  address: ''
  num_cpus: 0
  max_retries: 3
