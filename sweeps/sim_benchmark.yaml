# A medium simulated benchmark (issue 10): Tables I and II and Fig. 5 for VOT-MaxViT and
# VOT-MaxViT-2 (finding iv compares them), the tiny models on 32 px frames (tiny32), 480
# training and 64 test recordings per subset, 1920 steps of 2 videos per model (8 epochs).
# Measured on a 2-core AMD EPYC: 56 min in all, the simulation 21 min and the 146 cells 34 min
# (bench/RESULTS.md, "Simulated benchmark").
#   python -m vot_jax.sweep sweeps/sim_benchmark.yaml
# The recipe is bench/learning.py's and bench/learning_controls.py's (bench/RESULTS.md,
# "Learning controls"): 32 px frames learn as fast per step as 64 px at a third of the
# cost, VOT learns from its random head (a mean start stalls it), and at a fixed number of
# videos batch 2 beats batch 8 (4 times the updates for 1.15 times the time). Its run on the
# calibrated simulator: every self cell below its train-mean constant, the ball subsets barely,
# median 0.92 (docs/sim_benchmark/report.md).
name: sim_benchmark
data:
  builder: cloudgripper_push
  data_dir: ../runs/data_sim_benchmark
  simulate:
    subsets: all
    train: 480
    test: 64
    seed: 1
    top_size: [128, 72]
    bottom_size: [160, 120]
    workers: 2
models:
  preset: tiny32
  variants:
    maxvit: {lr: 2.0e-3}
    maxvit2: {lr: 2.0e-3}
training:
  epochs: 8  # 240 steps of 2 videos each
  batch_size: 2
  cache: device  # the 10 MB training split decoded once, not every epoch
  schedule: cosine
  warmup_steps: 30
  precision: float32
  seed: 0
  checkpoint_every: 480
  eval_every: 2  # the learning curves: a test PE every 480 steps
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
