"""`python -m vot_jax COMMAND ...`: the model-side commands."""

from __future__ import annotations

import sys

from tfds_cloudgripper.cli import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("vot_jax.demo", "the end-to-end demo that `make demo` runs"),
}


def main(argv: list[str] | None = None) -> int:
  return dispatch("python -m vot_jax", COMMANDS, argv)


if __name__ == "__main__":
  sys.exit(main())
