# The paper's tables and curves at toy scale, on simulated recordings with the
# tiny preset: every cell of Table I, Table II and Fig. 5 for VOT-MaxViT.
# `make demo` runs it (about 5 minutes on 2 cores); the report lands in
# runs/smoke/report.md.
name: smoke
data:
  builder: cloudgripper_push
  data_dir: ../runs/data
  simulate:
    subsets: all
    train: 16
    test: 6
    seed: 0
    top_size: [128, 72]
    bottom_size: [160, 120]
    workers: 2
models:
  preset: tiny
  variants:
    maxvit: {lr: 3.0e-3}
training:
  epochs: 3
  batch_size: 4
  precision: float32
  seed: 0
  checkpoint_every: 50
  eval_every: 1  # a test PE after every epoch: the report's learning curves
  frame_stride: 8  # frames 0, 8, .., 48 of the 50: 7 per video, as bench/learning.py
  # The untrained tiny model predicts ~17x the constant's PE; 12 steps do not undo that. Start
  # it at the constant (bench/RESULTS.md).
  head_init: mean
experiments:
  train:
    - name: scratch
      subsets: all
    - name: finetune
      from: scratch
      epochs: 2
      subsets:
        ball_single: ball_quintuple
        cube_single: cube_quintuple
        foam_single: foam_quintuple
        icosahedron_single: icosahedron_quintuple
      sizes:
        default: [4, 8]
  eval:
    - train: scratch
      self: true
      pairs_for: [table1, table2]  # the 13 + 8 zero-shot evaluations they read
    - train: finetune
      self: true
reports: [table1, table2, fig5]
