# Tables I and II of the paper at paper scale: 3 variants x 18 subsets trained
# from scratch for 100 epochs (Adam, constant lr), each evaluated on its own
# test split, plus every zero-shot evaluation the two tables need.
#   CLOUDGRIPPER_MANUAL_DIR=/path/to/CloudGripper-Push-1K python -m vot_jax.sweep sweeps/zero_shot.yaml
name: zero_shot
data:
  builder: cloudgripper_push
  manual_dir: ${CLOUDGRIPPER_MANUAL_DIR}
  data_dir: ../runs/tensorflow_datasets
models:
  preset: paper
  variants:
    maxvit: {lr: 1.0e-4}
    maxvit2: {lr: 1.0e-4}
    swin: {lr: 1.0e-5}
training:
  epochs: 100
  batch_size: 32          # the paper's 4 per GPU x 8 GPUs
  precision: bfloat16
  seed: 0
  checkpoint_every: 1000
  workers: 8
experiments:
  train:
    - name: scratch
      subsets: all
  eval:
    - train: scratch
      self: true          # the PE of every Table I cell
      pairs_for: [table1, table2]  # the 13 + 8 zero-shot evaluations they read
reports: [table1, table2]
slurm:
  gpus: 8
  cpus: 32
  time: "24:00:00"
