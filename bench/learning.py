"""Does VOT learn? Test PE and skill against training steps, beside the constants.

    .venv/bin/python bench/learning.py [--variant maxvit] [--preset tiny] [--subset ball_single]
        [--train 256] [--test 64] [--epochs 10] [--batch-size 8] [--lr 3e-3]
        [--warmup-steps 20] [--schedule cosine] [--grad-clip NORM] [--frame-stride 2]
        [--head-init random] [--workdir DIR]

Simulates `--train` + `--test` recordings of one subset (small frames), trains
the tiny preset (or `--preset tiny32`, its 32 px frames) with `vot_jax.train`
exactly as a user would (the streaming pipeline, checkpoints, a test PE after
every epoch), and prints the learning curve: test PE, the PE of predicting the
training split's mean grid and of predicting zeros on the same test videos, and
skill = 1 - PE / PE(train mean).
A model learned only where skill is clearly above 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_description

from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import config as config_lib
from vot_jax import data, train
from vot_jax.models import create_model
from vot_jax.rundir import RunDir


def prepare_records(root: Path, subset: str, *, n_train: int, n_test: int, seed: int,
                    image_size: int, frame_stride: int) -> Path:
  """root/records, with `subset` built into it from recordings simulated into root/raw
  (small frames) unless those records are already there."""
  raw, records = root / "raw", root / "records"
  try:
    data.open_split(subset, "train", image_size=image_size, data_dir=str(records),
                    frame_stride=frame_stride)
    return records
  except data.NotPreparedError:
    pass
  simulate_dataset(raw, [get_subset(subset)], n_train=n_train, n_test=n_test, seed=seed,
                   top_size=(128, 72), bottom_size=(160, 120), workers=2, progress=False)
  data.build_if_missing(subset, image_size=image_size, data_dir=str(records),
                        manual_dir=str(raw), frame_stride=frame_stride)
  return records


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--variant", default="maxvit", choices=config_lib.VARIANTS)
  p.add_argument("--preset", default="tiny", choices=("tiny", "tiny32"))
  p.add_argument("--subset", default="ball_single")
  p.add_argument("--train", type=int, default=256, help="simulated training recordings")
  p.add_argument("--test", type=int, default=64, help="simulated test recordings")
  p.add_argument("--epochs", type=int, default=10)
  p.add_argument("--batch-size", type=int, default=8)
  p.add_argument("--lr", type=float, default=3e-3)
  p.add_argument("--warmup-steps", type=int, default=20)
  p.add_argument("--schedule", default="cosine", choices=config_lib.SCHEDULES)
  p.add_argument("--grad-clip", type=float, default=None, help="clip gradients' global norm")
  p.add_argument("--frame-stride", type=int, default=config_lib.FRAME_STRIDE,
                 help="keep top-camera frames 0, k, 2k, .. of the 50 (2: the paper's 25)")
  p.add_argument("--head-init", default="random", choices=config_lib.HEAD_INITS)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--workdir", type=Path, default=None,
                 help="keep raw data, records and the run here (default: a temporary dir)")
  args = p.parse_args(argv)
  with tempfile.TemporaryDirectory() as tmp:
    root = args.workdir or Path(tmp)
    start = time.perf_counter()
    records = prepare_records(root, args.subset, n_train=args.train, n_test=args.test,
                              seed=args.seed,
                              image_size=create_model(args.variant, args.preset).image_size,
                              frame_stride=args.frame_stride)
    simulated = time.perf_counter() - start
    config = config_lib.TrainConfig(
        workdir=str(root / "run"), variant=args.variant, preset=args.preset, subset=args.subset,
        data_dir=str(records), epochs=args.epochs,
        batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
        schedule=args.schedule, grad_clip=args.grad_clip, head_init=args.head_init, seed=args.seed,
        frame_stride=args.frame_stride, eval_every=1, progress=False)
    start = time.perf_counter()
    result = train.train(config)
    trained = time.perf_counter() - start
    curve = RunDir(config.workdir).read_curve()
  print(f"machine: {cpu_description()}")
  settings = {k: v for k, v in dataclasses.asdict(config).items()
              if k in ("variant", "preset", "subset", "epochs", "batch_size", "lr",
                       "warmup_steps", "schedule", "grad_clip", "head_init", "seed",
                       "frame_stride")}
  print(f"recipe: {json.dumps(settings)}; {args.train} train / {args.test} test recordings")
  print(f"simulate + build: {simulated:.0f} s; train + evaluate: {trained:.0f} s")
  print(f"constants on the test split: zeros PE {result['pe_zeros']:.0f}, "
        f"train-mean PE {result['pe_train_mean']:.0f}")
  print("| step | test PE | PE / PE(train mean) | skill |\n|---|---|---|---|")
  for step, pe, baseline in curve:
    print(f"| {step} | {pe:.0f} | {pe / baseline:.3f} | {1 - pe / baseline:.3f} |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
