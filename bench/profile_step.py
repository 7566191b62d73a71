"""Where the training step's time goes on CPU: XLA's per-op profile, by model layer.

Compiles the step `vot_jax.train` runs (`bench/model_step.py`'s `make_step`) for one variant
and preset, times --repeats steps, then records --profiled steps with `jax.profiler` and sums
the executed XLA ops' thread time by the layer they came from (the op's `op_name` metadata:
forward, or backward where the op comes from the transposed (gradient) computation), and by
op kind. Thread time adds up the CPU threads, so it exceeds the wall time on 2 cores.

Run: .venv/bin/python bench/profile_step.py [--variant maxvit] [--preset tiny]
    [--batch 8] [--frames 7] [--top 15] [--depth 5]
"""

from __future__ import annotations

import argparse
import collections
import re
import statistics
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import jax
from jax._src.lib import _profile_data
from machine import cpu_description
from model_step import compile_and_time, make_step

from vot_jax.config import PRESETS, VARIANTS
from vot_jax.models import create_model

_OP_NAME = re.compile(r"^\s*(?:ROOT )?%(\S+) = .*?op_name=\"([^\"]+)\"")


def op_layers(hlo_text: str, depth: int) -> dict[str, tuple[str, str]]:
  """{HLO instruction name: ("forward" or "backward", its layer path cut to `depth` parts)}."""
  layers = {}
  for line in hlo_text.splitlines():
    m = _OP_NAME.match(line)
    if m is None:
      continue
    name, op_name = m.groups()
    direction = "backward" if "transpose(" in op_name else "forward"
    path = re.sub(r"^jit\([^)]*\)/", "", op_name)
    path = re.sub(r"(transpose\()?(jvp\()?VOT\)*/", "", path)
    layers[name] = (direction, "/".join(path.split("/")[:depth]))
  return layers


def op_times(trace_dir: Path) -> collections.Counter:
  """{executed op name: nanoseconds summed over the XLA CPU threads} from a jax.profiler trace."""
  path = next(trace_dir.rglob("*.xplane.pb"))
  totals = collections.Counter()
  for plane in _profile_data.ProfileData.from_file(str(path)).planes:
    for line in plane.lines:
      if "XLA" not in line.name:
        continue
      for event in line.events:
        if not event.name.startswith("ThunkExecutor"):
          totals[event.name] += event.duration_ns
  return totals


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--variant", default="maxvit", choices=VARIANTS)
  p.add_argument("--preset", default="tiny", choices=PRESETS)
  p.add_argument("--batch", type=int, default=8)
  p.add_argument("--frames", type=int, default=7)
  p.add_argument("--repeats", type=int, default=5, help="timed steps (median)")
  p.add_argument("--profiled", type=int, default=3, help="steps in the profile")
  p.add_argument("--top", type=int, default=15)
  p.add_argument("--depth", type=int, default=5, help="layer path parts to group by")
  args = p.parse_args(argv)

  model = create_model(args.variant, args.preset)
  step, state, batch = make_step(model, args.batch, args.frames)
  compiled, state, compile_s, runs = compile_and_time(step, state, batch, args.repeats)
  with tempfile.TemporaryDirectory() as trace_dir:
    jax.profiler.start_trace(trace_dir)
    for _ in range(args.profiled):
      state, metrics = compiled(state, batch)
      jax.block_until_ready((state, metrics))
    jax.profiler.stop_trace()
    times = op_times(Path(trace_dir))

  layers = op_layers(compiled.as_text(), args.depth)
  by_layer, by_kind = collections.Counter(), collections.Counter()
  for name, ns in times.items():
    by_layer[layers.get(name, ("other", "(no layer)"))] += ns / args.profiled
    by_kind[re.sub(r"[._]\d+$", "", name)] += ns / args.profiled
  total = sum(by_layer.values())
  print(f"machine: {cpu_description()}; jax {jax.__version__}")
  print(f"{args.variant} {args.preset}: training step, batch {args.batch} x {args.frames} frames, "
        f"float32; compile {compile_s:.1f} s; step median {statistics.median(runs):.3f} s "
        f"({', '.join(f'{r:.3f}' for r in runs)}); XLA thread time {total / 1e6:.0f} ms/step")
  print("\n| layer | direction | ms/step | share |\n|---|---|---|---|")
  for (direction, layer), ns in by_layer.most_common(args.top):
    print(f"| {layer} | {direction} | {ns / 1e6:.1f} | {ns / total:.1%} |")
  print("\n| op kind | ms/step | share |\n|---|---|---|")
  for kind, ns in by_kind.most_common(args.top):
    print(f"| {kind} | {ns / 1e6:.1f} | {ns / total:.1%} |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
