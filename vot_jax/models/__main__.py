"""`python -m vot_jax.models --summary`: every parameter array and GFLOPs per video."""

import argparse
import sys
from collections.abc import Sequence

from clu import parameter_overview

from vot_jax.models.vot import (
  PRESETS,
  VARIANTS,
  abstract_variables,
  count_params,
  create_model,
  flops_per_video,
)


def summarize(variant: str, preset: str, frames: int, flops: bool) -> str:
  """A text table for one model: each parameter's shape and size (clu's overview of the
  abstract variables, so nothing is initialised), then GFLOPs per video."""
  model = create_model(variant, preset)
  variables = abstract_variables(model)
  lines = [f"== {variant} / {preset}: image {model.image_size}x{model.image_size}, {frames} frames",
           parameter_overview.get_parameter_overview(variables["params"], include_stats=False)]
  if "batch_stats" in variables:
    lines.append(
      f"  {'batch_stats (not trained)':<40s} {count_params(variables['batch_stats']):>12,d}"
    )
  if flops:
    f = flops_per_video(model, frames=frames)
    lines.append(f"  {'GFLOPs/video forward (eval)':<40s} {f['forward'] / 1e9:>12.2f}")
    lines.append(f"  {'GFLOPs/video forward+backward (train)':<40s} {f['train'] / 1e9:>12.2f}")
  return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m vot_jax.models",
    description="Describe the VOT models: every parameter array (clu's overview) and XLA cost-analysis "
    "GFLOPs per video (compiling the paper models takes about a minute each on CPU).",
  )
  parser.add_argument("--summary", action="store_true", help="print the summary (required)")
  parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
  parser.add_argument("--presets", nargs="+", choices=PRESETS, default=list(PRESETS))
  parser.add_argument("--frames", type=int, default=25, help="frames per video (default 25)")
  parser.add_argument("--no-flops", action="store_true", help="skip the (slow) FLOP counts")
  args = parser.parse_args(argv)
  if not args.summary:
    parser.print_help()
    return 2
  if args.frames < 1:
    parser.error("--frames must be >= 1")
  for preset in args.presets:
    for variant in args.variants:
      print(summarize(variant, preset, args.frames, not args.no_flops), flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
