"""Does the input pipeline hold the train step back? End-to-end vs step-only examples/s.

    .venv/bin/python bench/train_throughput.py [--variant swin] [--preset tiny|paper]
        [--precision float32|bfloat16] [--batch-size B] [--steps N] [--workers K]
        [--caches none device host]

Measures, in one run, on simulated ball_single recordings prepared at the model's
input size:
  pipeline:    the grain input pipeline alone (decode + batch), videos/s;
  step-only:   the jitted train step on one batch already on the devices;
  end-to-end:  batches + step, as `vot_jax.train` runs it, for each --caches mode:
               none (streaming: decode, batch, host-to-device), device (the split
               resident in device memory, batches taken on the devices), host (the
               split decoded once into host memory).
The ratio end-to-end / step-only is the share of the step's speed the input
keeps; 1.0 means the pipeline keeps up. Each figure is the median over windows
of --steps steps (after --warmup steps, which include compiling). Host CPU
seconds per step (this process and its live input workers, user + system) are
given for each: on a CPU backend they include the step's own compute, so the
input's cost is the difference to step-only's.

On a GPU backend the defaults become the paper preset in bfloat16 with 4 videos
per device (the paper's batch); on CPU the tiny preset in float32.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import jax
import psutil
from machine import cpu_description

from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import cache, data, parallel, train
from vot_jax import config as config_lib
from vot_jax.models import count_params, create_model


def cpu_seconds() -> float:
  """User + system CPU seconds of this process and its live children (input workers)."""
  procs = [psutil.Process()]
  procs += procs[0].children(recursive=True)
  total = 0.0
  for proc in procs:
    try:
      t = proc.cpu_times()
    except psutil.NoSuchProcess:
      continue
    total += t.user + t.system
  return total


def windows(run_window, count: int) -> list[tuple[float, float]]:
  """(wall seconds, CPU seconds) per window, `count` windows."""
  times = []
  for _ in range(count):
    t, c = time.perf_counter(), cpu_seconds()
    run_window()
    times.append((time.perf_counter() - t, cpu_seconds() - c))
  return times


def machine() -> str:
  devices = jax.devices()
  return (f"{cpu_description()}; jax {jax.__version__} {jax.default_backend()}, "
          f"{len(devices)} x {devices[0].device_kind}")


def main(argv: list[str] | None = None) -> int:
  gpu = jax.default_backend() == "gpu"
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--variant", "--model", default="swin", choices=config_lib.VARIANTS)
  p.add_argument("--preset", default="paper" if gpu else "tiny", choices=config_lib.PRESETS)
  p.add_argument("--precision", default="bfloat16" if gpu else "float32",
                 choices=config_lib.PRECISIONS)
  p.add_argument("--batch-size", type=int, default=4 * jax.device_count(),
                 help="global batch (default: 4 per device, the paper's)")
  p.add_argument("--steps", type=int, default=5, help="steps per timed window")
  p.add_argument("--windows", type=int, default=3, help="timed windows per mode")
  p.add_argument("--warmup", type=int, default=2, help="untimed steps first (compile)")
  p.add_argument("--workers", type=int, default=0, help="input worker processes")
  p.add_argument("--caches", nargs="+", choices=config_lib.CACHES, default=["none", "device"],
                 help="end-to-end modes: streaming (none) and the resident split (device, host)")
  p.add_argument("--videos", type=int, default=None,
                 help="simulated training videos (default: 8 batches; epochs repeat them)")
  p.add_argument("--data-dir", default=None, help="prepared data (default: a temp dir)")
  p.add_argument("--manual-dir", default=None,
                 help="raw recordings (default: simulate into a temp dir)")
  args = p.parse_args(argv)

  mesh = parallel.make_mesh()
  model = create_model(args.variant, args.preset, dtype=args.precision)
  s = model.image_size
  needed = 1 + args.steps * args.windows  # batches each iterator below reads
  fill_s = {}
  with tempfile.TemporaryDirectory() as tmp:
    manual = args.manual_dir
    if manual is None:
      manual = os.path.join(tmp, "raw")
      # Top frames a little larger than the model's input, 16:9 like the real camera.
      simulate_dataset(manual, [get_subset("ball_single")], n_train=args.videos or 8 * args.batch_size,
                       n_test=1, seed=0, top_size=(2 * s, max(s, (2 * s * 9) // 16)),
                       bottom_size=(160, 120), workers=max(1, (os.cpu_count() or 1) // 2),
                       progress=False)
    data_dir = args.data_dir or os.path.join(tmp, "prepared")
    data.build_if_missing("ball_single", image_size=s, data_dir=data_dir, manual_dir=manual)
    source = data.open_split("ball_single", "train", image_size=s, data_dir=data_dir)
    n = len(source)
    epochs = -(-needed // data.steps_per_epoch(n, args.batch_size))
    position = data.DataState()

    def batches(mode: str):
      """Global batches on the devices, as `vot_jax.train` reads them in `mode`."""
      if mode == "none":
        it = data.train_batches(source, global_batch=args.batch_size, epochs=epochs, seed=0,
                                start=position, workers=args.workers,
                                process_index=jax.process_index(),
                                process_count=jax.process_count())
        try:
          for b in it:
            yield parallel.to_global(b, mesh)
        finally:
          it.close()
        return
      t = time.perf_counter()
      if mode == "device":
        resident = cache.DeviceCache(source, n, mesh, workers=args.workers, progress=False)
        jax.block_until_ready(resident.arrays)
        fill_s[mode] = time.perf_counter() - t
        yield from resident.batches(global_batch=args.batch_size, epochs=epochs, seed=0,
                                    start=position)
      else:
        resident = cache.HostCache(source, n, workers=args.workers, progress=False)
        fill_s[mode] = time.perf_counter() - t
        yield from resident.batches(global_batch=args.batch_size, epochs=epochs, seed=0,
                                    start=position, mesh=mesh)

    config = config_lib.TrainConfig(workdir="unused", variant=args.variant,
                                    preset=args.preset, precision=args.precision)
    optimizer = train.make_optimizer(config, train.learning_rate_schedule(config, 1000))
    state = train.init_state(model, optimizer, 0, mesh)
    step = train.jit_train_step(train.make_train_step(model, optimizer), state, mesh)

    # Pipeline alone (its own iterator, so the step's timing below is undisturbed).
    it = data.train_batches(source, global_batch=args.batch_size, epochs=epochs, seed=0,
                            start=position, workers=args.workers)
    next(it)  # start-up: threads, worker processes

    def pipeline_window():
      for _ in range(args.steps):
        next(it)

    pipe = windows(pipeline_window, args.windows)
    it.close()

    its = {mode: batches(mode) for mode in args.caches}
    batch = next(its[args.caches[0]])
    t = time.perf_counter()
    for _ in range(args.warmup):
      state, metrics = step(state, batch)
    jax.block_until_ready(metrics)
    warmup_s = time.perf_counter() - t
    for mode in args.caches[1:]:
      next(its[mode])  # fills the cache, compiles its batch program

    def step_window():
      nonlocal state
      for _ in range(args.steps):
        state, m = step(state, batch)
      jax.block_until_ready(m)

    def e2e_window(mode):
      def run():
        nonlocal state
        for _ in range(args.steps):
          state, m = step(state, next(its[mode]))
        jax.block_until_ready(m)
      return run

    step_only = windows(step_window, args.windows)
    e2e = {mode: windows(e2e_window(mode), args.windows) for mode in args.caches}
    for it in its.values():
      it.close()

  def rate(times):
    return args.steps * args.batch_size / statistics.median(w for w, _ in times)

  def cpu_per_step(times):
    return statistics.median(c for _, c in times) / args.steps

  result = {
      "machine": machine(), "variant": args.variant, "preset": args.preset,
      "precision": args.precision, "params": count_params(state.params),
      "image_size": s, "batch_size": args.batch_size, "workers": args.workers,
      "steps_per_window": args.steps, "windows": args.windows,
      "warmup_s_incl_compile": round(warmup_s, 1),
      "pipeline_videos_per_s": round(rate(pipe), 3),
      "step_only_videos_per_s": round(rate(step_only), 3),
      "step_only_cpu_s_per_step": round(cpu_per_step(step_only), 4),
      "end_to_end": {mode: {"videos_per_s": round(rate(t), 3),
                            "over_step_only": round(rate(t) / rate(step_only), 3),
                            "cpu_s_per_step": round(cpu_per_step(t), 4),
                            "cache_fill_s": round(fill_s[mode], 2) if mode in fill_s else None}
                     for mode, t in e2e.items()},
      "window_s": {"pipeline": [round(w, 3) for w, _ in pipe],
                   "step_only": [round(w, 3) for w, _ in step_only],
                   **{f"end_to_end_{mode}": [round(w, 3) for w, _ in t] for mode, t in e2e.items()}},
  }
  print(f"machine: {result['machine']}")
  print(f"{args.variant}/{args.preset} {args.precision}, {result['params']:,} params, "
        f"{s}px, batch {args.batch_size}, workers {args.workers}, {n} videos")
  print(f"  {'mode':<24s} {'videos/s':>9s} {'x step-only':>11s} {'host CPU s/step':>15s}")
  print(f"  {'pipeline alone':<24s} {result['pipeline_videos_per_s']:9.2f}")
  print(f"  {'step only':<24s} {result['step_only_videos_per_s']:9.2f} {1:11.3f} "
        f"{result['step_only_cpu_s_per_step']:15.4f}")
  for mode, r in result["end_to_end"].items():
    label = {"none": "end to end, streaming", "device": "end to end, --cache device",
             "host": "end to end, --cache host"}[mode]
    fill = f"  (cache filled in {r['cache_fill_s']:.1f} s)" if r["cache_fill_s"] is not None else ""
    print(f"  {label:<24s} {r['videos_per_s']:9.2f} {r['over_step_only']:11.3f} "
          f"{r['cpu_s_per_step']:15.4f}{fill}")
  print(json.dumps(result, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
