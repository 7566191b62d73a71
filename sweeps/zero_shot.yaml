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
      pairs:
        # Table I: trained on Single, tested on more background objects.
        - [ball_single, ball_double]
        - [ball_single, ball_triple]
        - [ball_single, ball_quintuple]
        - [cube_single, cube_double]
        - [cube_single, cube_triple]
        - [cube_single, cube_quintuple]
        - [foam_single, foam_double]
        - [foam_single, foam_triple]
        - [foam_single, foam_quintuple]
        - [icosahedron_single, icosahedron_double]
        - [icosahedron_single, icosahedron_triple]
        - [icosahedron_single, icosahedron_quintuple]
        - [icosahedron_single, icosahedron_quintuple_static]
        # Table II: each controlled pair, both directions.
        - [foam_single, ball_single]                                # friction
        - [ball_single, foam_single]
        - [cube_single, icosahedron_single]                         # shape
        - [icosahedron_single, cube_single]
        - [ball_single, ball_green_single]                          # colour
        - [ball_green_single, ball_single]
        - [icosahedron_quintuple, icosahedron_quintuple_static]     # background dynamics
        - [icosahedron_quintuple_static, icosahedron_quintuple]
reports: [table1, table2]
slurm:
  gpus: 8
  cpus: 32
  time: "24:00:00"
