"""Read throughput: prepared records through tfds.data_source + grain vs decoding the mp4s.

    .venv/bin/python bench/read_throughput.py [--recordings 16] [--examples 96]

Both sides produce, per recording, the model input (25, 224, 224, 3) uint8 and
the (12, 16) label, in the same run over the same full-resolution simulated
recordings (1280x720 top, 640x480 bottom):

* reference: what the authors' loader does per video: OpenCV reads all 50 top
  frames, keeps every second one, resizes each to 224x224; the Position file
  gives the label. In one process and in a pool of as many processes as grain
  has workers.
* records: tfds.data_source (array_record, JPEG frames decoded with OpenCV)
  read through grain, shuffled, in this process and with worker processes
  (batched before the process boundary, as a training pipeline does: grain
  moves unbatched 3.7 MB examples between processes one by one, slowly).

Examples/s are medians over --repeats passes of --examples examples (worker
start-up excluded: timing starts at the first example).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import grain
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from build_throughput import simulate
from machine import cpu_description

from tfds_cloudgripper import build, layout
from tfds_cloudgripper.labels import occupancy_grid, read_position_file
from tfds_cloudgripper.tracking import read_video


def reference_example(rec: layout.Recording) -> tuple[np.ndarray, np.ndarray]:
  """What the reference loader does: decode the whole mp4, keep every 2nd frame, resize."""
  frames = read_video(rec.top)
  video = np.stack([cv2.resize(f, (224, 224)) for f in frames[::2]])
  return video, occupancy_grid(read_position_file(rec.position), (480, 640))


def _model_fields(ex: dict) -> tuple[np.ndarray, np.ndarray]:
  return np.asarray(ex["video"]), np.asarray(ex["label"])


def _timed(iterator, count: int, batch: int = 1) -> float:
  """Examples/s over `count` examples (`batch` per item), timed from the first item on."""
  next(iterator)
  items = max(1, count // batch - 1)
  t = time.perf_counter()
  for _ in range(items):
    video, _ = next(iterator)
    assert video.shape[-4:] == (25, 224, 224, 3)
  return items * batch / (time.perf_counter() - t)


def reference_rate(recs: list[layout.Recording], count: int, workers: int) -> float:
  jobs = [recs[i % len(recs)] for i in range(count + 1)]
  if workers == 1:
    return _timed(map(reference_example, jobs), count)
  with multiprocessing.get_context("spawn").Pool(workers) as pool:
    return _timed(pool.imap(reference_example, jobs), count)


def records_rate(source, count: int, workers: int, seed: int, batch: int) -> float:
  """grain over the data source, as training reads it: shuffled, batched, worker processes."""
  ds = grain.MapDataset.source(source).shuffle(seed=seed).repeat().map(_model_fields)
  if workers == 0:
    return _timed(iter(ds.to_iter_dataset()), count)
  # Batches cross the process boundary: one transfer per batch, not per example.
  ds = ds.batch(batch).to_iter_dataset().mp_prefetch(
      grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=2))
  return _timed(iter(ds), count, batch)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "cloudgripper_bench"))
  parser.add_argument("--recordings", type=int, default=16)
  parser.add_argument("--examples", type=int, default=96, help="examples per timed pass")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--workers", type=int, default=multiprocessing.cpu_count())
  parser.add_argument("--batch", type=int, default=8, help="grain batch size")
  args = parser.parse_args(argv)
  work = Path(args.work)
  n, w = args.recordings, args.workers
  print(f"machine: {cpu_description()}")
  raw = simulate(work / f"full_{n}", n - max(1, n // 8), max(1, n // 8), "1280x720", "640x480")
  builder = build.build("ball_single", raw, work / f"data_{n}")
  source = builder.as_data_source("train")
  recs = [r for r in layout.find_recordings(raw, "ball_single") if r.split == "train"]
  assert len(source) == len(recs)

  rates: dict[str, list[float]] = {k: [] for k in ("ref1", "refw", "src", "grain")}
  for rep in range(args.repeats):  # interleaved, so load from other jobs hits both sides
    rates["ref1"].append(reference_rate(recs, args.examples // 4, 1))
    rates["refw"].append(reference_rate(recs, args.examples // 2, w))
    rates["src"].append(records_rate(source, args.examples, 0, rep, args.batch))
    rates["grain"].append(records_rate(source, args.examples, w, rep, args.batch))
  med = {k: statistics.median(v) for k, v in rates.items()}
  print(f"reference mp4 decode (OpenCV, every 2nd frame, resize 224), 1 process: "
        f"{med['ref1']:.2f} examples/s")
  print(f"reference mp4 decode, {w} processes: {med['refw']:.2f} examples/s")
  print(f"tfds.data_source + grain, in process: {med['src']:.2f} examples/s")
  print(f"tfds.data_source + grain, {w} worker processes, batches of {args.batch}: "
        f"{med['grain']:.2f} examples/s")
  print(f"ratio records/mp4 at {w} processes each: {med['grain'] / med['refw']:.1f}x; "
        f"at 1 process each: {med['src'] / med['ref1']:.1f}x (target >= 5x)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
