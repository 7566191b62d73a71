"""Track the target in a bottom video and print its Position lines.

    python -m tfds_cloudgripper.track BOTTOM_VIDEO --color red [--out FILE]

Writes one "[row col]" line per frame (the released Position format) to FILE
or stdout. An unreadable or empty video, or a target never found, is an error
naming the file, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from tfds_cloudgripper import tracking


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m tfds_cloudgripper.track",
      description="Colour-track the target in a bottom-camera video; print its Position lines.")
  parser.add_argument("video", type=Path, help="bottom-camera video (e.g. Bottom_Video/video_0.mp4)")
  parser.add_argument("--color", required=True, choices=sorted(tracking.COLOR_RANGES),
                      help="target colour")
  parser.add_argument("--out", type=Path, help="Position file to write (default: stdout)")
  args = parser.parse_args(argv)
  try:
    result = tracking.track_video(args.video, args.color)
  except tracking.TrackingError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  text = tracking.format_positions(result.positions)
  if args.out:
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
  else:
    sys.stdout.write(text)
  if result.missing:
    print(f"{args.video}: target not found in frames {list(result.missing)}; filled from "
          "neighbouring frames", file=sys.stderr)
  return 0


if __name__ == "__main__":
  sys.exit(main())
