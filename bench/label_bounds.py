"""How low can PE go? Predictors that know the answer, against the train-mean constant.

    .venv/bin/python bench/label_bounds.py --data-dir DIR [--subset ball_single]
        [--image-size 64] [--raw RAW_DIR]

Every number is PE / PE(train-mean grid) on the test split (1 = the constant):

- rank-k: the best any model whose last layer is linear on a k-dimensional vector can
  do (VOT's head is Dense(192) on the pooled token of width `out_dim`): the test labels
  projected onto the top-k principal directions of the training labels, through the
  training mean. It needs the true label, so nothing of that width does better.
- blurred truth: the true grid smoothed by a Gaussian of sigma cells, the cost of
  localising the object to about sigma cells.
- subsampled positions (with --raw, the recordings the records were built from): the
  exact cells of every k-th tracked point only, the cost of missing frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from machine import cpu_description

from tfds_cloudgripper import labels as labels_lib
from vot_jax import data, evaluate


def pe(prediction: np.ndarray, label: np.ndarray) -> float:
  return float(evaluate.prediction_error(prediction, label))


def rank_bounds(train: np.ndarray, test: np.ndarray, ranks: tuple[int, ...]) -> dict[int, float]:
  """rank k -> PE of the best rank-k affine reconstruction of `test` from `train`'s
  principal directions."""
  flat, want = train.reshape(len(train), -1), test.reshape(len(test), -1)
  mean = flat.mean(0)
  _, _, directions = np.linalg.svd(flat - mean, full_matrices=False)
  return {k: pe((want - mean) @ directions[:k].T @ directions[:k] + mean, want) for k in ranks}


def blurred(test: np.ndarray, sigma: float) -> float:
  smooth = np.stack([cv2.GaussianBlur(g, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
                     for g in test])
  return pe(smooth, test)


def subsampled(raw: Path, subset_glob: str, every: int, bottom_hw: tuple[int, int]) -> float:
  """PE of marking only every `every`-th of the label's points, on the raw test split."""
  files = sorted(raw.glob(f"{subset_glob}/*/*/Test/Position/*.txt"))
  points = [labels_lib.read_position_file(f) for f in files]
  truth = np.stack([labels_lib.occupancy_grid(p, bottom_hw) for p in points])
  partial = np.stack([labels_lib.occupancy_grid(p, bottom_hw, stride=2 * every) for p in points])
  return pe(partial, truth)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--data-dir", required=True, help="prepared records")
  p.add_argument("--subset", default="ball_single")
  p.add_argument("--image-size", type=int, default=64)
  p.add_argument("--raw", type=Path, default=None, help="the raw recordings, for the "
                 "subsampled-positions rows")
  p.add_argument("--bottom-hw", type=int, nargs=2, default=(120, 160),
                 help="bottom-video size the raw Position files are measured in")
  args = p.parse_args(argv)
  kw = {"image_size": args.image_size, "data_dir": args.data_dir}
  train = data.labels(args.subset, "train", **kw)
  test = data.labels(args.subset, "test", **kw)
  constant = pe(np.broadcast_to(train.mean(0), test.shape), test)
  print(f"machine: {cpu_description()}")
  print(f"{args.subset}: {len(train)} train / {len(test)} test grids, "
        f"{train.sum((1, 2)).mean():.1f} cells marked on average; "
        f"PE zeros {pe(np.zeros_like(test), test):.0f}, train-mean {constant:.0f}")
  print("| predictor | PE | PE / PE(train mean) |\n|---|---|---|")
  for k, value in rank_bounds(train, test, (16, 32, 64, 96, 128)).items():
    print(f"| best linear head on a {k}-d vector | {value:.0f} | {value / constant:.3f} |")
  for sigma in (0.5, 0.8, 1.0):
    value = blurred(test, sigma)
    print(f"| truth blurred, sigma {sigma} cells | {value:.0f} | {value / constant:.3f} |")
  if args.raw is not None:
    from tfds_cloudgripper.subsets import get_subset
    subset = get_subset(args.subset)
    for every in (2, 4):
      value = subsampled(args.raw, f"{subset.object_folder}/{subset.background_folder}",
                         every, tuple(args.bottom_hw))
      print(f"| exact cells of one label point in {every} | {value:.0f} | "
            f"{value / constant:.3f} |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
