# A medium simulated benchmark (issue 10): Tables I and II and Fig. 5 for VOT-MaxViT and
# VOT-MaxViT-2 (finding iv compares them), tiny preset, 256 training and 48 test recordings
# per subset, 160 steps per model: sized for 2 hours on 2 cores (about 12 minutes of
# simulation, then about 10 training videos a second). A second sweep process on the same
# 2 cores does not help: one tiny step already keeps them busy (measured: 4.9 videos/s
# each for two processes side by side).
#   python -m vot_jax.sweep sweeps/sim_benchmark.yaml
# The recipe is bench/learning.py's (bench/RESULTS.md, "Does VOT learn at small scale?"):
# at 128-384 steps those runs were at 0.98-1.09 of the train-mean constant, so expect cells
# near their constants, not the paper's skill.
name: sim_benchmark
data:
  builder: cloudgripper_push
  data_dir: ../runs/data_sim_benchmark
  simulate:
    subsets: all
    train: 256
    test: 48
    seed: 1
    top_size: [128, 72]
    bottom_size: [160, 120]
    workers: 2
models:
  preset: tiny
  variants:
    maxvit: {lr: 2.0e-3}
    maxvit2: {lr: 2.0e-3}
training:
  epochs: 5  # 32 steps of 8 videos each
  batch_size: 8
  schedule: cosine
  warmup_steps: 30
  precision: float32
  seed: 0
  checkpoint_every: 64
  eval_every: 2  # the learning curves: a test PE every 64 steps
  frame_stride: 8
experiments:
  train:
    - name: scratch
      subsets: all
    - name: finetune
      from: scratch
      epochs: 3
      subsets:
        ball_single: ball_quintuple
        cube_single: cube_quintuple
        foam_single: foam_quintuple
        icosahedron_single: icosahedron_quintuple
      sizes:
        default: [32, 128]
  eval:
    - train: scratch
      self: true
      pairs_for: [table1, table2]  # the 13 + 8 zero-shot evaluations they read
    - train: finetune
      self: true
reports: [table1, table2, fig5]
