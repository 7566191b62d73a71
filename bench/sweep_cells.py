"""Seconds per warm sweep cell, with and without a shared ProgramCache.

A sweep trains many cells of one model in one process. This trains the same
tiny cell (ball_single, 16 videos, 1 epoch) several times in one process, all
with the persistent compilation cache warm, either building every jitted
program afresh per cell (the baseline: what separate `train()` calls do) or
sharing one `ProgramCache` (what `vot_jax.sweep` does), and prints the medians
and their ratio.

    .venv/bin/python bench/sweep_cells.py [--variant maxvit] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import jax
from machine import cpu_description

from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import data, sweep
from vot_jax.config import VARIANTS, TrainConfig
from vot_jax.models import create_model
from vot_jax.programs import ProgramCache
from vot_jax.train import train


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--variant", "--model", default="maxvit", choices=VARIANTS)
  parser.add_argument("--repeats", type=int, default=3)
  args = parser.parse_args()
  root = Path(tempfile.mkdtemp(prefix="bench_sweep_cells_"))
  raw, tfds_dir = root / "raw", root / "tfds"
  simulate_dataset(raw, [get_subset("ball_single")], 16, 4, seed=0, top_size=(128, 72),
                   bottom_size=(160, 120), progress=False)
  size = create_model(args.variant, "tiny").image_size
  data.build_if_missing("ball_single", image_size=size, data_dir=str(tfds_dir),
                        manual_dir=str(raw))
  sweep.enable_compilation_cache(root / "jax_cache")

  def cell(name: str, programs: ProgramCache | None) -> float:
    config = TrainConfig(workdir=str(root / name), variant=args.variant, preset="tiny",
                         subset="ball_single", data_dir=str(tfds_dir), epochs=1, batch_size=4,
                         lr=1e-3, checkpoint_every=100, progress=False)
    start = time.perf_counter()
    train(config, programs)
    return time.perf_counter() - start

  cell("warmup", None)  # fills the persistent compilation cache
  shared = ProgramCache()
  cell("shared_warmup", shared)  # traces once into the shared cache
  fresh, reused = [], []
  for i in range(args.repeats):  # interleaved, so load changes hit both alike
    fresh.append(cell(f"fresh{i}", None))
    reused.append(cell(f"shared{i}", shared))
  print(f"machine: {cpu_description()}; {jax.device_count()} {jax.default_backend()} device(s), "
        f"jax {jax.__version__}")
  print(f"tiny {args.variant}, ball_single, 16 videos x 1 epoch, batch 4, persistent cache warm")
  print(f"fresh programs per cell (baseline): median {statistics.median(fresh):.2f} s  "
        f"runs {[round(t, 2) for t in fresh]}")
  print(f"shared ProgramCache:                median {statistics.median(reused):.2f} s  "
        f"runs {[round(t, 2) for t in reused]}")
  print(f"ratio baseline / shared: {statistics.median(fresh) / statistics.median(reused):.2f}x")


if __name__ == "__main__":
  main()
