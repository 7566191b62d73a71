"""`make demo`: the most complete end-to-end path the project has so far."""

from __future__ import annotations

import argparse
import sys

import jax

from tfds_cloudgripper import subsets


def main(argv: list[str] | None = None) -> int:
  argparse.ArgumentParser(prog="python -m vot_jax demo", description=__doc__).parse_args(argv)
  print(f"JAX {jax.__version__} on {jax.default_backend()}: {jax.devices()}")
  return subsets.main([])


if __name__ == "__main__":
  sys.exit(main())
