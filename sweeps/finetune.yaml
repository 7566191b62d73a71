# Fig. 5 of the paper: pre-train 90 epochs on Single, fine-tune 10 epochs on
# Quintuple with 300..3000 videos (MaxViT variants) or 700..7000 (Swin), and
# evaluate on Quintuple. The pre-trained model on Quintuple is the curve's
# zero-shot start.
#   CLOUDGRIPPER_MANUAL_DIR=/path/to/CloudGripper-Push-1K python -m vot_jax.sweep sweeps/finetune.yaml
name: finetune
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
  batch_size: 32
  precision: bfloat16
  seed: 0
  checkpoint_every: 1000
  workers: 8
experiments:
  train:
    - name: pretrain
      subsets: [ball_single, cube_single, foam_single, icosahedron_single]
      epochs: 90
    - name: finetune
      from: pretrain
      epochs: 10
      subsets:            # pre-trained on -> fine-tuned on
        ball_single: ball_quintuple
        cube_single: cube_quintuple
        foam_single: foam_quintuple
        icosahedron_single: icosahedron_quintuple
      sizes:
        maxvit: [300, 600, 900, 1200, 1500, 1800, 2100, 2400, 2700, 3000]
        maxvit2: [300, 600, 900, 1200, 1500, 1800, 2100, 2400, 2700, 3000]
        swin: [700, 1400, 2100, 2800, 3500, 4200, 4900, 5600, 6300, 7000]
  eval:
    - train: pretrain
      pairs_for: [fig5]  # each pre-trained model on the subset it is tuned on: the 0 point
    - train: finetune
      self: true
reports: [fig5]
slurm:
  gpus: 8
  cpus: 32
  time: "24:00:00"
