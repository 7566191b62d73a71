"""Colour tracker speed: bottom frames per second, decoding included and not.

    .venv/bin/python bench/tracker_fps.py [--recordings 3]

Simulates a few 640x480 bottom videos (mp4v), then times, per video, reading
(OpenCV decode) and tracking separately; the baseline is the decode alone,
measured in the same run. One OpenCV thread. Also reports the tracker's error
against the physics positions on those videos.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import cv2
import numpy as np
from machine import cpu_description

from tfds_cloudgripper import labels, simulate, tracking
from tfds_cloudgripper.subsets import SUBSETS


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--recordings", type=int, default=3, help="per subset")
  args = parser.parse_args()
  cv2.setNumThreads(1)
  names = ("ball_quintuple", "cube_single", "icosahedron_quintuple_static")
  print(f"machine: {cpu_description()}; OpenCV threads: 1; bottom 640x480, subsets {', '.join(names)}")
  decode_fps, track_fps, errors = [], [], []
  with tempfile.TemporaryDirectory() as out:
    subs = [SUBSETS[n] for n in names]
    paths = simulate.simulate_dataset(out, subs, args.recordings, 0, 0, (64, 36), (640, 480),
                                      progress=False)
    for top in paths:
      sub = next(s for s in subs if f"/{s.object_folder}/{s.background_folder}/" in str(top))
      bottom = top.parent.parent / "Bottom_Video" / top.name
      t0 = time.perf_counter()
      frames = tracking.read_video(bottom)
      t1 = time.perf_counter()
      result = tracking.track_frames(frames, sub.color)
      t2 = time.perf_counter()
      decode_fps.append(len(frames) / (t1 - t0))
      track_fps.append(len(frames) / (t2 - t1))
      truth = labels.read_position_file(top.parent.parent / "Position" / f"{top.stem}.txt")
      errors.append(np.linalg.norm(result.positions - truth, axis=1))
  d, t = statistics.median(decode_fps), statistics.median(track_fps)
  both = 1 / (1 / d + 1 / t)
  print(f"decode only (baseline): {d:.0f} frames/s (median over {len(paths)} videos)")
  print(f"track only: {t:.0f} frames/s; decode + track: {both:.0f} frames/s "
        f"({both / d:.2f}x the decode-only rate)")
  e = np.concatenate(errors)
  print(f"error vs physics: median {np.median(e):.2f} px, p99 {np.percentile(e, 99):.2f} px, "
        f"max {e.max():.2f} px over {e.size} frames")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
