# The issue-12 factorial: which factor makes IQL-CA separate from BC and IQL-SO (validation tasks only).
#   python recipes/factorial.py                       # every cell in order; rerun after a kill: it resumes
#   python recipes/factorial.py cells=rl_natural      # some cells only
#   python recipes/factorial.py summary_only=true     # rebuild results/factorial/summary.md from what is there
# Each cell trains `methods` x `seeds` with recipes/compare.py (mode=train, the `budget` preset plus the
# cell's `train` overrides), evaluates every final actor on the validation tasks of `rooms` (`tasks` per
# room, one trial), runs the critic diagnostics and the paired per-task differences.  `reuse` takes a
# method's validation episodes from another cell whose runs are identical for that method (BC does not
# read rewards or the temperature).  No evaluation trial is ever run here.
budget: session
seeds: [0, 1, 2]
rooms: [SEnv1, SEnv2, SEnv3]
tasks: 100
workers: 2
out: results/factorial
cells:
  demo_noise_natural:
    description: DAgger demonstrator sampling its TanhNormal (noise_scale 0.424), natural failures only
    dataset: data/SEnv1_200k_own
    methods: [bc, iql_so, iql_ca]
    run_root: runs/compare_factorial_demo_noise_natural_56edcc34  # trained before this driver existed
  rl_natural:
    description: SAC policy sampling its TanhNormal (noise_scale 6), natural failures only
    dataset: data/SEnv1_200k_rl
    methods: [bc, iql_so, iql_ca]
  demo_noise_natural_t10:
    description: as demo_noise_natural, temperature 10
    dataset: data/SEnv1_200k_own
    methods: [iql_so, iql_ca]
    train: {temperature: 10.0}
    reuse: {bc: demo_noise_natural}
  demo_noise_natural_r10:
    description: as demo_noise_natural, rewards x10
    dataset: data/SEnv1_200k_own
    methods: [iql_so, iql_ca]
    train: {reward_scale: 10.0}
    reuse: {bc: demo_noise_natural}
  demo_noise_natural_t10_r10:
    description: as demo_noise_natural, temperature 10 and rewards x10
    dataset: data/SEnv1_200k_own
    methods: [iql_so, iql_ca]
    train: {temperature: 10.0, reward_scale: 10.0}
    reuse: {bc: demo_noise_natural}
  # A second sample of the demonstrator's noisy data: data/SEnv1_200k_own (2026-12-15) was collected under an
  # AVX-512 CPU's own kernels, which an AVX2 machine cannot reproduce, so the temperature-3 cells run on a
  # new collection under the kernel pin (same command, rows reproducible on any x86-64 CPU) with their own
  # temperature-1 baseline, and temperature 10 again as a replication of demo_noise_natural_t10 on new rows.
  # They train in float32: the `session` preset's bf16 needs a CPU with native bfloat16, the AVX2 machine that
  # collected this sample has none.
  #   python recipes/collect.py out=data/SEnv1_200k_own_pinned workers=1 calibration=results/datasets/calibration_demonstrator.json
  demo_noise_natural_pinned:
    description: as demo_noise_natural, on the second sample data/SEnv1_200k_own_pinned
    dataset: data/SEnv1_200k_own_pinned
    methods: [bc, iql_so, iql_ca]
    train: {precision: fp32}
  demo_noise_natural_t3:
    description: as demo_noise_natural_pinned, temperature 3
    dataset: data/SEnv1_200k_own_pinned
    methods: [iql_so, iql_ca]
    train: {temperature: 3.0, precision: fp32}
    reuse: {bc: demo_noise_natural_pinned}
  demo_noise_natural_t3_r10:
    description: as demo_noise_natural_pinned, temperature 3 and rewards x10
    dataset: data/SEnv1_200k_own_pinned
    methods: [iql_so, iql_ca]
    train: {temperature: 3.0, reward_scale: 10.0, precision: fp32}
    reuse: {bc: demo_noise_natural_pinned}
  demo_noise_natural_t10_pinned:
    description: as demo_noise_natural_pinned, temperature 10 (demo_noise_natural_t10 again on the second sample)
    dataset: data/SEnv1_200k_own_pinned
    methods: [iql_so, iql_ca]
    train: {temperature: 10.0, precision: fp32}
    reuse: {bc: demo_noise_natural_pinned}
  demo_noise_injected:
    description: DAgger demonstrator sampling its TanhNormal plus near-miss injection
    # collected by: python recipes/collect.py out=data/SEnv1_200k_own_injected inject=near_miss workers=1
    #               calibration=results/datasets/calibration_demonstrator.json
    # (the own cells' data/SEnv1_200k_own: results/datasets/SEnv1_200k_own/command.txt)
    dataset: data/SEnv1_200k_own_injected
    methods: [bc, iql_so, iql_ca]
    train: {precision: fp32}  # collected and trained on the AVX2 machine, as the pinned cells
