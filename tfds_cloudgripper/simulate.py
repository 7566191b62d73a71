"""Simulated CloudGripper-Push recordings in the released folder layout.

    python -m tfds_cloudgripper.simulate --out DIR --subsets all --train 20 --test 5 --seed 0

writes, per subset,

    <Object>/<Background>/20231201/robotCR<NN>/Video/video_<N>.mp4         top camera
                                               Bottom_Video/video_<N>.mp4  bottom camera
                                               Position/video_<N>.txt      50 x "[row col]"
                                               Test/{Video,Bottom_Video,Position}/...

with the highest indices of each robot folder under Test/, as the authors did.
Videos are mp4v, 5 fps, 50 frames. Every recording is seeded from (seed,
subset name, index), so the output does not depend on --workers. A rerun
after a kill keeps the recordings already complete (the Position file is
written last) and writes the rest.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from tfds_cloudgripper import tracking
from tfds_cloudgripper.progress import Progress
from tfds_cloudgripper.sim import physics, render
from tfds_cloudgripper.subsets import SUBSETS, Subset, parse_subsets
from tfds_cloudgripper.workers import WorkerDied, WorkerPool

SESSION = "20231201"
RECORDINGS_PER_ROBOT = 1000  # a new robot folder past this many recordings of one subset
FOURCC = "mp4v"


@dataclasses.dataclass(frozen=True)
class Recording:
  """One simulated recording, in memory."""

  top: np.ndarray  # (50, H, W, 3) uint8 BGR
  bottom: np.ndarray  # (50, h, w, 3) uint8 BGR
  positions: np.ndarray  # (50, 2) float64 (row, col) bottom pixels, rounded to 0.1
  trajectory: physics.Trajectory


@dataclasses.dataclass(frozen=True)
class Job:
  """Where one recording goes: its subset, its index in the subset, its files."""

  subset: Subset
  index: int
  top: Path
  bottom: Path
  position: Path


def recording_rng(seed: int, subset: Subset, index: int) -> np.random.Generator:
  """The random stream of one recording: a function of (seed, subset name, index) only."""
  return np.random.default_rng([seed, zlib.crc32(subset.name.encode()), index])


def _frames(subset: Subset, seed: int, index: int, top_size: tuple[int, int],
            bottom_size: tuple[int, int]):
  rng = recording_rng(seed, subset, index)
  traj = physics.simulate(subset, rng)
  positions = np.round(render.BottomCamera(*bottom_size).to_pixels(traj.xy[:, 0]), 1)
  return traj, positions, render.render_recording(traj, top_size, bottom_size, rng)


def simulate_recording(subset: Subset, seed: int, index: int,
                       top_size: tuple[int, int] = (1280, 720),
                       bottom_size: tuple[int, int] = (640, 480)) -> Recording:
  """Simulates and renders recording `index` of `subset` (identical to the one written to disk)."""
  _check_size(top_size, "top_size")
  _check_size(bottom_size, "bottom_size")
  traj, positions, frames = _frames(subset, seed, index, top_size, bottom_size)
  tops, bottoms = zip(*frames, strict=True)
  return Recording(np.stack(tops), np.stack(bottoms), positions, traj)


def robot_folder(subset: Subset) -> int:
  """The first robot number of a subset (robotCR<NN>): the subset's place in the table."""
  return 1 + list(SUBSETS).index(subset.name)


def plan_jobs(out_dir: str | Path, subset: Subset, n_train: int, n_test: int) -> list[Job]:
  """File paths of all recordings of one subset: train then test, spread over robot folders."""
  total = n_train + n_test
  robots = max(1, -(-total // RECORDINGS_PER_ROBOT))
  root = Path(out_dir) / subset.object_folder / subset.background_folder / SESSION
  jobs = []
  index = 0
  for r in range(robots):
    # Each robot folder gets its share of train recordings, then its test tail.
    n_tr = n_train // robots + (r < n_train % robots)
    n_te = n_test // robots + (r < n_test % robots)
    robot = root / f"robotCR{robot_folder(subset) + 18 * r:02d}"
    for n in range(n_tr + n_te):
      base = robot / "Test" if n >= n_tr else robot
      jobs.append(Job(subset, index, base / "Video" / f"video_{n}.mp4",
                      base / "Bottom_Video" / f"video_{n}.mp4",
                      base / "Position" / f"video_{n}.txt"))
      index += 1
  return jobs


def write_recording(job: Job, seed: int, top_size: tuple[int, int],
                    bottom_size: tuple[int, int]) -> Path:
  """Simulates one recording into its three files; skips it when they are already complete."""
  if job.position.exists() and job.top.exists() and job.bottom.exists():
    return job.top
  for p in (job.top, job.bottom, job.position):
    p.parent.mkdir(parents=True, exist_ok=True)
  _, positions, frames = _frames(job.subset, seed, job.index, top_size, bottom_size)
  # Temporary names keep the .mp4 suffix: OpenCV picks the container from it.
  tmp_top = job.top.with_name(f".{job.top.stem}.tmp.mp4")
  tmp_bottom = job.bottom.with_name(f".{job.bottom.stem}.tmp.mp4")
  fourcc = cv2.VideoWriter_fourcc(*FOURCC)
  top_writer = cv2.VideoWriter(str(tmp_top), fourcc, physics.FPS, top_size)
  bottom_writer = cv2.VideoWriter(str(tmp_bottom), fourcc, physics.FPS, bottom_size)
  try:
    if not (top_writer.isOpened() and bottom_writer.isOpened()):
      raise OSError(f"{job.top.parent}: OpenCV cannot write {FOURCC} video here")
    for top, bottom in frames:
      top_writer.write(top)
      bottom_writer.write(bottom)
  finally:
    top_writer.release()
    bottom_writer.release()
  os.replace(tmp_top, job.top)
  os.replace(tmp_bottom, job.bottom)
  tmp_pos = job.position.with_name(f".{job.position.name}.tmp")
  tmp_pos.write_text(tracking.format_positions(positions))
  os.replace(tmp_pos, job.position)
  return job.top


def _run(args) -> Path:
  return write_recording(*args)


def simulate_dataset(out_dir: str | Path, subsets: Sequence[Subset], n_train: int, n_test: int,
                     seed: int, top_size: tuple[int, int] = (1280, 720),
                     bottom_size: tuple[int, int] = (640, 480), workers: int = 1,
                     progress: bool = True) -> list[Path]:
  """Writes n_train + n_test recordings of each subset under `out_dir`; returns the top videos."""
  _check_size(top_size, "top_size")
  _check_size(bottom_size, "bottom_size")
  if n_train < 0 or n_test < 0:
    raise ValueError(f"counts must be >= 0, got train={n_train} test={n_test}")
  if workers < 1:
    raise ValueError(f"workers must be >= 1, got {workers}")
  jobs = [j for s in subsets for j in plan_jobs(out_dir, s, n_train, n_test)]
  tasks = [(j, seed, tuple(top_size), tuple(bottom_size)) for j in jobs]
  bar = Progress(len(tasks), desc="simulate", unit="rec", enabled=progress)
  paths: list[Path] = []
  if workers == 1:
    for task in tasks:
      paths.append(_run(task))
      bar.update()
  else:
    # The builder's pool: its workers never import __main__, so an unguarded script works,
    # and a worker that dies fails the call at once, naming its recording.
    with WorkerPool(workers, what="simulation worker") as pool:
      try:
        for path in pool.imap(_run, tasks):
          paths.append(path)
          bar.update()
      except WorkerDied as e:
        raise RuntimeError(f"simulating {e.job[0].top} failed: {e}") from e
  bar.close()
  return paths


def _check_size(size: Sequence[int], name: str) -> None:
  if len(size) != 2 or any(int(v) != v or v < 16 or v % 2 for v in size):
    raise ValueError(f"{name} must be (width, height), even integers >= 16, got {size}")


def contact_sheet(subsets: Sequence[Subset], seed: int, top_size: tuple[int, int] = (1280, 720),
                  bottom_size: tuple[int, int] = (640, 480), frame: int = 25,
                  tile_height: int = 180) -> np.ndarray:
  """Top and bottom frame of recording 0 of each subset, side by side and labelled (BGR).

  The bottom frame carries the target's whole trajectory as a thin white line.
  """
  tiles = []
  for subset in subsets:
    rec = simulate_recording(subset, seed, 0, top_size, bottom_size)
    top = _fit(rec.top[frame], tile_height)
    bottom = rec.bottom[frame].copy()
    pts = np.round(rec.positions[:, ::-1] * 16).astype(np.int32)
    cv2.polylines(bottom, [pts], False, (255, 255, 255), max(1, bottom.shape[0] // 240),
                  cv2.LINE_AA, 4)
    tile = np.concatenate([top, _fit(bottom, tile_height)], 1)
    cv2.putText(tile, subset.name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3,
                cv2.LINE_AA)
    cv2.putText(tile, subset.name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    tiles.append(np.pad(tile, ((2, 2), (2, 2), (0, 0))))
  cols = min(3, len(tiles))
  while len(tiles) % cols:
    tiles.append(np.zeros_like(tiles[0]))
  rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
  return np.concatenate(rows, 0)


def _fit(img: np.ndarray, height: int) -> np.ndarray:
  width = round(img.shape[1] * height / img.shape[0])
  return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def _size(text: str) -> tuple[int, int]:
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected WxH, e.g. 1280x720, got {text!r}") from None
  return w, h


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m tfds_cloudgripper.simulate",
      description="Write simulated CloudGripper-Push recordings in the released folder layout.")
  parser.add_argument("--out", required=True, type=Path, help="output root folder")
  parser.add_argument("--subsets", default="all", help="'all' or NAME,NAME (e.g. ball_single)")
  parser.add_argument("--train", type=int, required=True, help="training recordings per subset")
  parser.add_argument("--test", type=int, required=True, help="test recordings per subset")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--top-size", type=_size, default=(1280, 720), help="WxH (default 1280x720)")
  parser.add_argument("--bottom-size", type=_size, default=(640, 480),
                      help="WxH (default 640x480)")
  parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
  parser.add_argument("--preview", type=Path,
                      help="also write a PNG contact sheet: top and bottom frame per subset")
  parser.add_argument("--quiet", action="store_true", help="no progress bar")
  args = parser.parse_args(argv)
  try:
    subsets = parse_subsets(args.subsets)
    paths = simulate_dataset(args.out, subsets, args.train, args.test, args.seed, args.top_size,
                             args.bottom_size, args.workers, progress=not args.quiet)
    if args.preview:
      args.preview.parent.mkdir(parents=True, exist_ok=True)
      sheet = contact_sheet(subsets, args.seed, args.top_size, args.bottom_size)
      if not cv2.imwrite(str(args.preview), sheet):
        raise OSError(f"{args.preview}: cannot write the preview PNG")
  except (ValueError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"wrote {len(paths)} recordings under {args.out}")
  return 0


if __name__ == "__main__":
  # Through the module's own name: worker processes, which never import __main__, find
  # the functions and classes it hands them there.
  from tfds_cloudgripper import simulate

  sys.exit(simulate.main())
