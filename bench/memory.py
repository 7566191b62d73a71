"""Memory plan of the training step: XLA's memory analysis of the compiled step, per device.

    .venv/bin/python bench/memory.py [--variants ...] [--precisions ...] [--batches 1 2 4 8 16]
        [--remat off on] [--preset paper] [--jsonl FILE] [--time-preset tiny]

For each variant, precision, remat setting and per-device batch, the step `vot_jax.train`
runs (`train.make_train_step` jitted by `train.jit_train_step` over every device) is
compiled for abstract inputs (nothing model-sized is allocated) and its
`memory_analysis()` printed: argument (state + batch), output, alias (outputs written
over donated arguments), temporary, and total = argument + output - alias + temporary,
the bytes a device holds while the step runs. `remat on` rematerialises each spatial
encoder block (`remat_blocks`: `layers.rematerialised`).

The plan is for the backend it runs on: CPU's fusion and buffer assignment differ from a
GPU's, so the GPU's numbers come from running this on the GPU (bench/gpu.sh).

`--time-preset P` also times the step (batch 1 per device, median of --repeats after a
warm-up) with remat off and on at preset P: what remat costs in step time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence

import jax
import numpy as np
from machine import cpu_description

from vot_jax import parallel, train
from vot_jax.config import GRID, PRECISIONS, PRESETS, VARIANTS, TrainConfig
from vot_jax.models import create_model

GB = 1e9
FRAMES = 25  # every second frame of a 50-frame recording, as the dataset stores them


def _step(variant: str, preset: str, precision: str, remat: bool):
  mesh = parallel.make_mesh()
  model = create_model(variant, preset, dtype=precision, remat_blocks=remat)
  config = TrainConfig(workdir="unused", variant=variant)
  optimizer = train.make_optimizer(config, train.learning_rate_schedule(config, 1))
  state = train.abstract_state(model, optimizer, mesh)
  return model, mesh, optimizer, state, train.jit_train_step(
      train.make_train_step(model, optimizer), state, mesh)


def _batch(model, mesh, global_batch: int, frames: int) -> dict[str, jax.ShapeDtypeStruct]:
  s, sharding = model.image_size, parallel.batch_sharding(mesh)
  return {"video": jax.ShapeDtypeStruct((global_batch, frames, s, s, 3), np.uint8, sharding=sharding),
          "label": jax.ShapeDtypeStruct((global_batch, *GRID), np.float32, sharding=sharding)}


def plan(variant: str, preset: str, precision: str, remat: bool, per_device: int,
         frames: int = FRAMES) -> dict:
  """One row: the compiled step's memory analysis at `per_device` videos per device."""
  model, mesh, _, state, step = _step(variant, preset, precision, remat)
  t = time.perf_counter()
  compiled = step.lower(state, _batch(model, mesh, per_device * mesh.size, frames)).compile()
  compile_s = time.perf_counter() - t
  m = compiled.memory_analysis()
  row = {"variant": variant, "preset": preset, "precision": precision, "remat": remat,
         "per_device_batch": per_device, "devices": mesh.size, "frames": frames,
         "argument": int(m.argument_size_in_bytes), "output": int(m.output_size_in_bytes),
         "alias": int(m.alias_size_in_bytes), "temp": int(m.temp_size_in_bytes),
         "compile_s": round(compile_s, 1), "platform": jax.default_backend()}
  row["total"] = row["argument"] + row["output"] - row["alias"] + row["temp"]
  return row


def time_remat(variant: str, preset: str, precision: str, repeats: int,
               frames: int = FRAMES) -> dict[bool, list[float]]:
  """Seconds per step (batch 1 per device) with remat off and on, interleaved."""
  runs: dict[bool, list[float]] = {False: [], True: []}
  programs = {}
  for remat in (False, True):
    model, mesh, optimizer, _, step = _step(variant, preset, precision, remat)
    state = train.init_state(model, optimizer, 0, mesh)
    rng = np.random.default_rng(0)
    s, b = model.image_size, mesh.size
    batch = parallel.to_global(
        {"video": rng.integers(0, 256, (b, frames, s, s, 3), dtype=np.uint8),
         "label": (rng.random((b, *GRID)) < 0.2).astype(np.float32)}, mesh)
    state, metrics = step(state, batch)  # compile and warm up
    jax.block_until_ready(metrics)
    programs[remat] = [step, state, batch]
  for _ in range(repeats):
    for remat in (False, True):
      step, state, batch = programs[remat]
      t = time.perf_counter()
      state, metrics = step(state, batch)
      jax.block_until_ready((state, metrics))
      runs[remat].append(time.perf_counter() - t)
      programs[remat][1] = state
  return runs


def largest_fitting(rows: Sequence[dict], limit_bytes: float) -> dict[tuple, tuple]:
  """(variant, precision, remat) -> (the largest measured per-device batch whose total fits,
  or None; the largest batch a straight line through the two largest measured batches
  predicts to fit, or None with fewer than two). The total is close to linear in the batch:
  the state is fixed, the activations grow with it."""
  groups: dict[tuple, dict[int, int]] = {}
  for r in rows:
    groups.setdefault((r["variant"], r["precision"], r["remat"]), {})[r["per_device_batch"]] = (
        r["total"])
  out = {}
  for key, totals in groups.items():
    fits = [b for b, t in totals.items() if t <= limit_bytes]
    estimate = None
    if len(totals) >= 2:
      (b1, t1), (b2, t2) = sorted(totals.items())[-2:]
      per_video = (t2 - t1) / (b2 - b1)
      estimate = int(b2 + (limit_bytes - t2) // per_video) if per_video > 0 else None
    out[key] = (max(fits) if fits else None, estimate)
  return out


def print_summary(rows: Sequence[dict], limit_gb: float) -> None:
  print(f"largest per-device batch with total <= {limit_gb:g} GB (measured; linear estimate "
        "from the two largest measured batches):")
  for (variant, precision, remat), (measured, estimate) in largest_fitting(
      rows, limit_gb * GB).items():
    batches = sorted({r["per_device_batch"] for r in rows
                      if (r["variant"], r["precision"], r["remat"]) == (variant, precision, remat)})
    print(f"  {variant:<11s} {precision:<9s} remat {'on ' if remat else 'off'}: measured "
          f"{measured if measured is not None else 'none'} of {batches}; estimate "
          f"{estimate if estimate is not None else 'n/a'}")


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
  p.add_argument("--precisions", nargs="+", choices=PRECISIONS, default=["bfloat16", "float32"])
  p.add_argument("--batches", nargs="+", type=int, default=[1, 2, 4, 8, 16],
                 help="videos per device")
  p.add_argument("--remat", nargs="+", choices=("off", "on"), default=["off", "on"])
  p.add_argument("--preset", choices=PRESETS, default="paper")
  p.add_argument("--frames", type=int, default=FRAMES)
  p.add_argument("--limit-gb", type=float, default=80.0,
                 help="device memory for the 'largest batch that fits' summary")
  p.add_argument("--jsonl", default=None, help="also append each row to this file")
  p.add_argument("--time-preset", choices=PRESETS, default=None,
                 help="also time the step with remat off and on at this preset")
  p.add_argument("--time-variants", nargs="+", choices=VARIANTS, default=["maxvit", "swin"])
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--summarize", default=None, metavar="JSONL",
                 help="only print the summary of the rows in this file (of several runs)")
  args = p.parse_args(argv)
  if args.summarize:
    with open(args.summarize) as f:
      print_summary([json.loads(line) for line in f], args.limit_gb)
    return 0

  print(f"machine: {cpu_description()}; jax {jax.__version__} {jax.default_backend()}, "
        f"{jax.device_count()} x {jax.devices()[0].device_kind}")
  print(f"date: {time.strftime('%Y-%m-%d %H:%M')}; {args.preset} preset, {args.frames} frames; "
        "GB = 1e9 bytes per device")
  print(f"{'variant':<11s} {'precision':<9s} {'remat':<5s} {'batch':>5s} {'argument':>9s} "
        f"{'output':>8s} {'alias':>8s} {'temp':>8s} {'total':>8s} {'compile s':>9s}", flush=True)
  rows = []
  for variant in args.variants:
    for precision in args.precisions:
      for remat in args.remat:
        for batch in args.batches:
          r = plan(variant, args.preset, precision, remat == "on", batch, args.frames)
          rows.append(r)
          print(f"{variant:<11s} {precision:<9s} {remat:<5s} {batch:>5d} "
                + " ".join(f"{r[k] / GB:>{w}.2f}" for k, w in (
                    ("argument", 9), ("output", 8), ("alias", 8), ("temp", 8), ("total", 8)))
                + f" {r['compile_s']:>9.1f}", flush=True)
          if args.jsonl:
            with open(args.jsonl, "a") as f:
              f.write(json.dumps(r, sort_keys=True) + "\n")
  print_summary(rows, args.limit_gb)
  if args.time_preset:
    print(f"step time, {args.time_preset} preset, float32, batch 1 per device, "
          f"median of {args.repeats} (interleaved):")
    for variant in args.time_variants:
      runs = time_remat(variant, args.time_preset, "float32", args.repeats, args.frames)
      off, on = (statistics.median(runs[r]) for r in (False, True))
      print(f"  {variant:<11s} remat off {off:.3f} s, on {on:.3f} s: x{on / off:.2f} "
            f"(runs off {' '.join(f'{t:.3f}' for t in runs[False])}; "
            f"on {' '.join(f'{t:.3f}' for t in runs[True])})", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
