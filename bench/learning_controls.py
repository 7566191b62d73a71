"""Which part of the tiny VOT learns slowly: the same records and steps for VOT, for its own
encoder read by a head that keeps the map's layout, and for a plain CNN read both ways.

    .venv/bin/python bench/learning_controls.py --workdir DIR [--subset cube_single]
        [--train 512] [--test 128] [--seed 3] [--preset tiny32] [--frame-stride 8]
        [--steps 300] [--batch-size 8] [--lr 2e-3] [--eval-every 50] [--head-start mean]
        [--models vot encoder+flatten cnn+flatten cnn+mean]

Recordings and records are made as `bench/learning.py` makes them (and reused from
`--workdir`). Every model trains in memory on the decoded split with the same recipe and the
project's train step: Adam, linear warm-up over 30 steps then cosine decay to `--steps`, the
project's loss (PE of the batch), batches in the same order; with `--head-start mean` (the
default) every model's output layer starts at the training split's mean grid with its random
kernel scaled by 0.01, so none pays for unlearning a random start (`random`: each model's own
initialisation).
The models:

- vot: the project's VOT at `--preset` (encoder -> TokenLearner -> temporal stack -> mean
  over tokens -> LayerNorm -> Dense);
- encoder+flatten: the same encoder, each frame's feature map flattened -> Dense(256) ->
  GELU, mean over frames -> Dense to the grid;
- cnn+flatten: three 3x3 convolutions (32 channels, strides 2, 1, 2, GELU; pixels scaled
  to -1..1) with the flatten head;
- cnn+mean: the same CNN, its map averaged over space before the same head.

Prints test PE / PE(train-mean grid) on the test split and on 128 training videos.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from learning import prepare_records
from machine import cpu_description

from vot_jax import data, evaluate, parallel
from vot_jax import train as train_lib
from vot_jax.config import GRID, TrainConfig
from vot_jax.models import create_model
from vot_jax.models.maxvit import MaxViTConfig
from vot_jax.models.swin import SwinConfig
from vot_jax.models.vot import spatial_encoder

MODELS = ("vot", "encoder+flatten", "cnn+flatten", "cnn+mean")
CELLS = GRID[0] * GRID[1]


def flatten_head(maps: jax.Array) -> jax.Array:
  """(B, T, h, w, C) per-frame maps -> (B, 12, 16): the layout is kept up to the first Dense.
  Called inside a compact module, whose "head" it creates."""
  x = maps.reshape(*maps.shape[:2], -1)
  x = nn.gelu(nn.Dense(256, name="hidden")(x)).mean(axis=1)
  return nn.Dense(CELLS, name="head")(x).reshape(-1, *GRID)


class EncoderFlatten(nn.Module):
  spatial: MaxViTConfig | SwinConfig

  @nn.compact
  def __call__(self, video: jax.Array, train: bool = False) -> jax.Array:
    b, t = video.shape[:2]
    frames = video.reshape(b * t, *video.shape[2:]).astype(jnp.float32)
    maps = spatial_encoder(self.spatial)(frames, train=train)
    return flatten_head(maps.reshape(b, t, *maps.shape[1:]))


class PlainCNN(nn.Module):
  mean_over_space: bool

  @nn.compact
  def __call__(self, video: jax.Array, train: bool = False) -> jax.Array:
    b, t = video.shape[:2]
    x = video.reshape(b * t, *video.shape[2:]).astype(jnp.float32) / 127.5 - 1
    for stride in (2, 1, 2):
      x = nn.gelu(nn.Conv(32, (3, 3), strides=stride)(x))
    if self.mean_over_space:
      x = x.mean(axis=(1, 2), keepdims=True)
    return flatten_head(x.reshape(b, t, *x.shape[1:]))


def build_model(name: str, variant: str, preset: str) -> nn.Module:
  if name == "vot":
    return create_model(variant, preset)
  if name == "encoder+flatten":
    return EncoderFlatten(create_model(variant, preset).spatial)
  return PlainCNN(mean_over_space=name == "cnn+mean")


def load_split(subset: str, split: str, image_size: int, records: Path,
               frame_stride: int) -> tuple[np.ndarray, np.ndarray]:
  source = data.open_split(subset, split, image_size=image_size, data_dir=str(records),
                           frame_stride=frame_stride)
  fields = [data.model_fields(source[i]) for i in range(len(source))]
  return np.stack([f["video"] for f in fields]), np.stack([f["label"] for f in fields])


def start_at_mean(params: dict, mean_grid: np.ndarray) -> dict:
  head = params["head"]
  return {**params, "head": {"kernel": head["kernel"] * 0.01,
                             "bias": jnp.asarray(mean_grid.reshape(-1), head["bias"].dtype)}}


def curve(model: nn.Module, train: tuple, test: tuple, args: argparse.Namespace) -> list:
  """[(step, test PE / constant, training PE / constant)] every `args.eval_every` steps, with
  the project's optimizer, state and train step (`vot_jax.train`), as `vot_jax.train` runs."""
  (x_train, y_train), (x_test, y_test) = train, test
  mean_grid = y_train.mean(axis=0)
  variables = dict(model.init(jax.random.PRNGKey(args.seed), x_train[:1]))
  if args.head_start == "mean":
    variables["params"] = start_at_mean(variables["params"], mean_grid)
  # Only the optimizer is read from it; nothing is written to the workdir.
  config = TrainConfig(workdir=str(args.workdir), lr=args.lr, warmup_steps=30, schedule="cosine",
                       seed=args.seed)
  optimizer = train_lib.make_optimizer(config,
                                       train_lib.learning_rate_schedule(config, args.steps))
  mesh = parallel.make_mesh(jax.devices()[:1])
  state = train_lib.init_state(model, optimizer, args.seed, mesh, variables=variables)
  step = train_lib.jit_train_step(train_lib.make_train_step(model, optimizer), state, mesh)
  predict = jax.jit(lambda variables, video: model.apply(variables, video, train=False))

  def scorer(video: np.ndarray, label: np.ndarray):
    constant = evaluate.prediction_error(np.broadcast_to(mean_grid, label.shape), label)

    def ratio(variables) -> float:
      pred = np.concatenate([predict(variables, video[i:i + 64])
                             for i in range(0, len(video), 64)])
      return float(evaluate.prediction_error(pred, label) / constant)
    return ratio

  test_ratio, train_ratio = scorer(x_test, y_test), scorer(x_train[:128], y_train[:128])
  order = np.random.default_rng(args.seed)
  queue = np.zeros(0, int)
  points = []
  for i in range(1, args.steps + 1):
    if len(queue) < args.batch_size:
      queue = np.concatenate([queue, order.permutation(len(x_train))])
    rows, queue = queue[:args.batch_size], queue[args.batch_size:]
    batch = parallel.to_global({"video": x_train[rows], "label": y_train[rows]}, mesh)
    state, _ = step(state, batch)
    if i % args.eval_every == 0 or i == args.steps:
      points.append((i, test_ratio(state.variables()), train_ratio(state.variables())))
  return points


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--workdir", type=Path, required=True, help="recordings and records")
  p.add_argument("--variant", default="maxvit")
  p.add_argument("--preset", default="tiny32", choices=("tiny", "tiny32"))
  p.add_argument("--subset", default="cube_single")
  p.add_argument("--train", type=int, default=512)
  p.add_argument("--test", type=int, default=128)
  p.add_argument("--seed", type=int, default=3, help="simulation, init and batch order")
  p.add_argument("--frame-stride", type=int, default=8)
  p.add_argument("--steps", type=int, default=300)
  p.add_argument("--batch-size", type=int, default=8)
  p.add_argument("--lr", type=float, default=2e-3)
  p.add_argument("--eval-every", type=int, default=50)
  p.add_argument("--head-start", default="mean", choices=("mean", "random"))
  p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
  args = p.parse_args(argv)
  image_size = create_model(args.variant, args.preset).image_size
  records = prepare_records(args.workdir, args.subset, n_train=args.train, n_test=args.test,
                            seed=args.seed, image_size=image_size, frame_stride=args.frame_stride)
  train = load_split(args.subset, "train", image_size, records, args.frame_stride)
  test = load_split(args.subset, "test", image_size, records, args.frame_stride)
  print(f"machine: {cpu_description()}")
  print(f"{args.subset}: {len(train[0])} train / {len(test[0])} test videos of "
        f"{train[0].shape[1]} frames at {image_size} px; {args.variant} {args.preset}; "
        f"batch {args.batch_size}, Adam {args.lr:g}, {args.steps} steps, "
        f"head start {args.head_start}")
  results = {}
  for name in args.models:
    start = time.perf_counter()
    results[name] = curve(build_model(name, args.variant, args.preset), train, test, args)
    print(f"{name}: {time.perf_counter() - start:.0f} s", flush=True)
  print("\ntest PE / PE(train mean) (training videos in brackets)\n")
  print("| step | " + " | ".join(args.models) + " |\n|---|" + "---|" * len(args.models))
  for row, step in enumerate(p[0] for p in results[args.models[0]]):
    cells = [f"{results[m][row][1]:.3f} ({results[m][row][2]:.3f})" for m in args.models]
    print(f"| {step} | " + " | ".join(cells) + " |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
