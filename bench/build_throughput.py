"""Build throughput and memory of the cloudgripper_push builder.

    .venv/bin/python bench/build_throughput.py [--recordings 16] [--repeats 3]

1. Recordings per second building ball_single at 224x224 from full-resolution
   simulated recordings (1280x720 top, 640x480 bottom), with one decoding
   process per core, against one process in the same run.
2. Peak RSS of a 200-recording build against a 20-recording build (default
   frames 640x360 / 320x240, which keeps simulating 220 recordings short; the
   records are 224x224 either way, so each example is as large as at full
   resolution). Each build runs in a fresh process; the figure is the builder
   process's peak plus the largest decoding worker's.

Simulated recordings are cached under --work and reused.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from machine import cpu_description

_CHILD = """
import json, resource, sys, time
from tfds_cloudgripper import build
manual, data, workers = sys.argv[1], sys.argv[2], int(sys.argv[3])
t = time.perf_counter()
b = build.build("ball_single", manual, data, num_workers=workers)
wall = time.perf_counter() - t
size = sum(s.num_bytes for s in b.info.splits.values())
n = sum(s.num_examples for s in b.info.splits.values())
print(json.dumps({"wall_s": wall, "examples": n, "record_bytes": size,
                  "rss_self_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "rss_worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def simulate(out: Path, n_train: int, n_test: int, top: str, bottom: str) -> Path:
  subprocess.run([sys.executable, "-m", "tfds_cloudgripper.simulate", "--out", str(out),
                  "--subsets", "ball_single", "--train", str(n_train), "--test", str(n_test),
                  "--seed", "0", "--top-size", top, "--bottom-size", bottom,
                  "--workers", str(multiprocessing.cpu_count())], check=True,
                 stderr=subprocess.DEVNULL)
  return out


def build_once(manual: Path, workers: int) -> dict:
  data = Path(tempfile.mkdtemp(prefix="cg_build_"))
  try:
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(manual), str(data), str(workers)],
                          capture_output=True, text=True)
    if proc.returncode:
      raise RuntimeError(f"build of {manual} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])
  finally:
    shutil.rmtree(data)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "cloudgripper_bench"))
  parser.add_argument("--recordings", type=int, default=16, help="full-resolution recordings")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--rss-small", type=int, default=20)
  parser.add_argument("--rss-large", type=int, default=200)
  parser.add_argument("--rss-top", default="640x360")
  parser.add_argument("--rss-bottom", default="320x240")
  parser.add_argument("--parts", default="throughput,rss", help="which measurements to run")
  args = parser.parse_args(argv)
  parts = set(args.parts.split(","))
  work = Path(args.work)
  cores = multiprocessing.cpu_count()
  print(f"machine: {cpu_description()}")

  if "throughput" in parts:
    throughput(work, args.recordings, args.repeats, cores)
  if "rss" in parts:
    rss(work, args.rss_small, args.rss_large, args.rss_top, args.rss_bottom, cores)
  return 0


def throughput(work: Path, n: int, repeats: int, cores: int) -> None:
  full = simulate(work / f"full_{n}", n - max(1, n // 8), max(1, n // 8), "1280x720", "640x480")
  rates = {}
  for workers in (1, cores):
    runs = [build_once(full, workers) for _ in range(repeats)]
    rates[workers] = statistics.median(r["examples"] / r["wall_s"] for r in runs)
    walls = ", ".join(f"{r['wall_s']:.1f}" for r in runs)
    print(f"build {n} recordings 1280x720/640x480 -> 224x224, {workers} worker(s): "
          f"median {rates[workers]:.2f} recordings/s over {repeats} runs (walls {walls} s)")
  print(f"speed-up with {cores} workers over 1: {rates[cores] / rates[1]:.2f}x")


def rss(work: Path, n_small: int, n_large: int, top: str, bottom: str, cores: int) -> None:
  runs = {}
  for count in (n_small, n_large):
    tree = simulate(work / f"rss_{count}_{top}", count - count // 10, count // 10, top, bottom)
    r = build_once(tree, cores)
    runs[count] = r
    print(f"build {count} recordings {top}/{bottom} -> 224x224: peak RSS "
          f"builder {r['rss_self_mb']:.0f} MB + largest worker {r['rss_worker_mb']:.0f} MB; "
          f"{r['record_bytes'] / r['examples'] / 1e3:.0f} kB per example, "
          f"{r['record_bytes'] / 1e6:.1f} MB of records")
  small, large = runs[n_small], runs[n_large]
  total = lambda r: r["rss_self_mb"] + r["rss_worker_mb"]  # noqa: E731
  print(f"peak RSS {n_large} vs {n_small} recordings: builder "
        f"{large['rss_self_mb'] / small['rss_self_mb']:.3f}x, builder + worker "
        f"{total(large) / total(small):.3f}x (target <= 1.10); holding every serialized "
        f"example would add {(large['record_bytes'] - small['record_bytes']) / 1e6:.0f} MB")


if __name__ == "__main__":
  sys.exit(main())
