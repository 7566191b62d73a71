"""`python -m vot_jax predict --workdir RUN INPUT... --out DIR`: a run on raw recordings.

INPUT is a top-camera mp4, a folder of them, a recording folder (`robotCR<NN>/` holding
`Video/`) or a raw tree (every recording under it, found as the builder finds them). Each
video is read as the builder reads it for the run's records (the run's frame size and
stride, the same decode, resize and JPEG round trip), so a prediction here is the one
`vot_jax.evaluate` makes for the same recording. Writes:

    DIR/predictions.jsonl   one line per video: source, the (12, 16) grid, its cells above
                            0.5 and, where the recording has a Position file, the label grid,
                            the PE against it and the PEs of the two constants
    DIR/<name>.png          top frames beside the grid (Fig. 4 of the paper): predicted cells
                            shaded, labelled cells outlined
    DIR/<name>.mp4          with --video: the top frames with the grid drawn over them
    DIR/skipped.json        the inputs and videos that could not be predicted, and why

Videos are decoded in worker processes (`tfds_cloudgripper.workers`, as the builder's)
while the model runs, in batches of one shape compiled once, split over every device; the
pictures are drawn by workers of their own. A bad video is listed and the rest predicted;
a dead worker fails the run naming its video.

Worker processes import this module for `read_video` and `render`, so jax is imported only
inside the functions that run the model (`predict_workdir`): a worker that imported it would
take about four times the start-up time and three times the memory.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.collections import PatchCollection
from matplotlib.figure import Figure  # the object API: no pyplot state, no window
from matplotlib.patches import Rectangle

from tfds_cloudgripper import layout, tracking
from tfds_cloudgripper import workers as workers_lib
from tfds_cloudgripper.cloudgripper_push import decode
from tfds_cloudgripper.cloudgripper_push.features import Frame
from tfds_cloudgripper.labels import GRID_HW, occupancy_grid
from tfds_cloudgripper.progress import Progress
from vot_jax import fsutil

PREDICTIONS_FILE = "predictions.jsonl"
SKIPPED_FILE = "skipped.json"
STRIP_FRAMES, STRIP_ROWS = 6, 2  # top frames beside the grid in a picture, in two rows
# Top frames are shown at most this high: in a picture's strip about the size it is drawn at
# (resampling larger ones is most of a figure's time), in --video mp4s larger.
STRIP_HEIGHT, VIDEO_HEIGHT = 150, 270
VIDEO_FPS = 5  # the release's frame rate


class PredictError(ValueError):
  """Nothing to predict with, or nothing to predict."""


@dataclasses.dataclass(frozen=True)
class Video:
  """One top-camera video; `bottom` and `position` where it sits in a recording."""

  source: str  # as predictions.jsonl names it: relative to the working directory if inside
  top: Path
  bottom: Path | None = None
  position: Path | None = None


def _source(path: Path) -> str:
  path = path.absolute()
  try:
    return path.relative_to(Path.cwd()).as_posix()
  except ValueError:
    return path.as_posix()


def _recording_video(rec: layout.Recording) -> Video:
  return Video(_source(rec.top), rec.top, rec.bottom, rec.position)


def _file_video(top: Path) -> Video:
  """A top video, with its recording's other files when it sits in `Video/` of one."""
  if top.parent.name == "Video":
    for rec in layout.recordings_under(top.parent.parent):
      if rec.top == top.absolute():
        return _recording_video(rec)
  return Video(_source(top), top.absolute())


def find_videos(inputs: Sequence[str]) -> tuple[list[Video], list[dict[str, str]]]:
  """The videos of every input, in input order, each once; and the inputs that hold none
  (skipped.json entries: source, kind, reason)."""
  videos: dict[Path, Video] = {}
  skipped = []
  for text in inputs:
    path = Path(text)
    if path.is_file():
      found = [_file_video(path)] if path.suffix.lower() == ".mp4" else []
      problem = ("not an mp4", f"{text}: not an mp4 file")
    elif path.is_dir():
      found = [_recording_video(r) for r in layout.recordings_under(path)]
      if not found:  # a folder of loose videos, e.g. a recording's Video/ itself
        found = [_file_video(p) for p in sorted(path.glob("*.mp4")) if not p.name.startswith(".")]
      problem = ("no videos", f"{text}: no videos: no *.mp4 in it, and no recordings "
                 "(robotCR<NN>/Video/*.mp4 or robotCR<NN>/Test/Video/*.mp4) under it")
    else:
      found, problem = [], ("no such file", f"{text}: no such file or folder")
    if not found:
      skipped.append({"source": text, "kind": problem[0], "reason": problem[1]})
    for video in found:
      videos.setdefault(video.top.resolve(), video)
  return list(videos.values()), skipped


def output_names(videos: Sequence[Video]) -> list[str]:
  """A file name (no suffix) per video: its path below the videos' common folder, the
  folders joined by "_" (a second video of one name gets "-2", ...)."""
  if not videos:
    return []
  common = Path(os.path.commonpath([v.top.parent for v in videos]))
  names, used = [], set()
  for v in videos:
    name = "_".join(v.top.relative_to(common).with_suffix("").parts)
    unique, n = name, 1
    while unique in used:
      n += 1
      unique = f"{name}-{n}"
    used.add(unique)
    names.append(unique)
  return names


# --- in the decoding workers -----------------------------------------------------------------


def frames_needed(spec: decode.DecodeSpec) -> int:
  """Frames a top video must have for the run: up to its last strided frame."""
  return (spec.num_frames - 1) * spec.frame_stride + 1


def _frame_hw(path: Path | None) -> tuple[int, int]:
  """(height, width) of a video's frames; SkipRecording if there is none to read."""
  if path is None or not path.is_file():
    raise decode.SkipRecording(
        "missing bottom video", f"{path}: the Position file is in its pixels; no such file")
  cap = cv2.VideoCapture(str(path))
  try:
    ok, frame = cap.read()
  finally:
    cap.release()
  if not ok:
    raise decode.SkipRecording("unreadable bottom video", f"{path}: no readable frame")
  return frame.shape[:2]


def _label(video: Video) -> tuple[np.ndarray | None, str | None]:
  """The label grid of the video's Position file as the builder makes it, or why not."""
  if video.position is None or not video.position.is_file():
    return None, None
  try:
    bottom_hw = _frame_hw(video.bottom)
    trajectory = decode.position_trajectory(video.position, bottom_hw)
  except decode.SkipRecording as e:
    return None, f"{video.position}: {e}"
  return occupancy_grid(trajectory, bottom_hw), None


def _preview(frames_bgr: np.ndarray, max_height: int) -> np.ndarray:
  """RGB frames at most `max_height` high, aspect kept."""
  height, width = frames_bgr.shape[1:3]
  scale = min(1.0, max_height / height)
  size = (max(1, round(width * scale)), max(1, round(height * scale)))
  return np.stack([cv2.cvtColor(cv2.resize(f, size, interpolation=cv2.INTER_AREA),
                                cv2.COLOR_BGR2RGB) for f in frames_bgr])


def strip_indices(frames: int) -> np.ndarray:
  return np.linspace(0, frames - 1, STRIP_FRAMES).round().astype(int)


def _read(video: Video, spec: decode.DecodeSpec, with_video: bool) -> dict[str, Any]:
  try:
    # The first 50 frames, as many as a release video has: a long video never fills memory.
    top = tracking.read_video(video.top, max_frames=decode.FRAMES)
  except tracking.TrackingError as e:
    raise decode.SkipRecording("unreadable video", str(e)) from e
  need = frames_needed(spec)
  if len(top) < need:
    raise decode.SkipRecording(
        "too few frames", f"{video.top}: {len(top)} frames; the run reads frames 0, "
        f"{spec.frame_stride}, ..., {need - 1} (frame stride {spec.frame_stride}), so it needs "
        f"at least {need}")
  s = spec.image_size
  # Decoded as the records' readers decode them (tfds's Frame feature on the same JPEG bytes).
  frames = Frame(shape=(s, s, 3), encoding_format="jpeg").decode_batch_example_np(
      decode.model_frames(top, spec))
  label, label_error = _label(video)
  return {"video": frames, "frames_read": len(top), "label": label,
          "label_error": label_error,
          "strip": _preview(top[strip_indices(len(top))], STRIP_HEIGHT),
          "frames": _preview(top, VIDEO_HEIGHT) if with_video else None}


def read_video(job: tuple[Video, decode.DecodeSpec, bool]) -> decode.Outcome:
  """A decoding worker's job: (the model's frames, label, frames to show) or (kind, reason)."""
  video, spec, with_video = job
  try:
    return _read(video, spec, with_video), None
  except decode.SkipRecording as e:
    return None, (e.kind, str(e))
  except Exception as e:  # odd input is listed, as the builder lists it, not fatal
    return None, ("unexpected error", f"{video.top}: unexpected error: {type(e).__name__}: {e}")


# --- in the rendering workers ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RenderJob:
  """One video's picture (and mp4): what a rendering worker needs."""

  path: Path  # without suffix
  title: str
  strip: np.ndarray  # (STRIP_FRAMES, h, w, 3) RGB
  pred: np.ndarray  # (12, 16)
  label: np.ndarray | None
  frames: np.ndarray | None  # (T, h, w, 3) RGB for the mp4 (--video), else None


def _label_outlines(label: np.ndarray) -> PatchCollection:
  rows, cols = np.nonzero(label > 0.5)
  return PatchCollection([Rectangle((c, r), 1, 1) for r, c in zip(rows, cols, strict=True)],
                         facecolor="none", edgecolor="red", linewidth=1.2)


def _mosaic(frames: np.ndarray) -> np.ndarray:
  """(rows, cols, h, w, 3) frames as one image, with white gaps."""
  gap = max(2, frames.shape[3] // 40)
  rows, cols, h, w = frames.shape[:4]
  out = np.full((rows * (h + gap) - gap, cols * (w + gap) - gap, 3), 255, np.uint8)
  for r in range(rows):
    for c in range(cols):
      out[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = frames[r, c]
  return out


def _caption(ax: Any, text: str) -> None:
  # A text, not a title: placing a title measures the axes' ticks, a third of a figure's time.
  ax.text(0.5, 1.02, text, transform=ax.transAxes, ha="center", va="bottom", fontsize=8)


def plot_prediction(job: RenderJob) -> Path:
  """Fig. 4-style: top frames beside the grid, predicted values shaded (cells above 0.5
  dotted), labelled cells outlined in red."""
  strip = _mosaic(job.strip.reshape(STRIP_ROWS, -1, *job.strip.shape[1:]))
  rows, cols = GRID_HW
  aspect = strip.shape[1] / strip.shape[0]
  fig = Figure(figsize=(3 * (aspect + cols / rows) + 0.3, 3.5))
  left, right = fig.subplots(1, 2, gridspec_kw={"width_ratios": [aspect, cols / rows]})
  left.imshow(strip)
  _caption(left, f"top camera, {STRIP_FRAMES} of its frames")
  left.axis("off")
  right.imshow(np.clip(job.pred, 0, 1), cmap="Blues", vmin=0, vmax=1,
               extent=(0, cols, rows, 0))
  above_r, above_c = np.nonzero(job.pred > 0.5)
  right.plot(above_c + 0.5, above_r + 0.5, ".", color="orange", markersize=3)
  if job.label is not None:
    right.add_collection(_label_outlines(job.label))
  # Cell borders as two line collections: tick-based grid lines cost most of a figure's time.
  right.vlines(range(cols + 1), 0, rows, colors="0.8", linewidth=0.4)
  right.hlines(range(rows + 1), 0, cols, colors="0.8", linewidth=0.4)
  right.set_xlim(-0.1, cols + 0.1)  # room for the outer border lines
  right.set_ylim(rows + 0.1, -0.1)
  right.axis("off")
  _caption(right, "12 x 16 grid, bottom-camera view\nblue: prediction, dots: above 0.5, "
           "red: label")
  fig.suptitle(job.title, fontsize=8)
  fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.84, wspace=0.04)
  path = job.path.with_suffix(".png")
  fig.savefig(path, dpi=100)
  return path


def _draw_grid(frame: np.ndarray, pred: np.ndarray, label: np.ndarray | None) -> np.ndarray:
  """`frame` (RGB) with the grid inset in its top-right corner: predicted values in blue,
  labelled cells outlined in red. The grid is in the bottom camera's view, not the top's,
  so it sits beside the scene rather than on it."""
  rows, cols = GRID_HW
  height, width = frame.shape[:2]
  cell = max(1, min(height // (2 * rows), width // (2 * cols)))  # half the frame at most
  out = frame.copy()
  margin = min(2, height - rows * cell, width - cols * cell)
  if margin < 0:
    return out  # a frame smaller than the grid itself
  x0, y0 = width - cols * cell - margin, margin
  inset = out[y0:y0 + rows * cell, x0:x0 + cols * cell].astype(np.float32)
  value = np.kron(np.clip(pred, 0, 1), np.ones((cell, cell)))[..., None]
  blue = np.array([30, 90, 230], np.float32)
  white = np.full(3, 255, np.float32)
  inset = 0.25 * inset + 0.75 * ((1 - value) * white + value * blue)
  out[y0:y0 + rows * cell, x0:x0 + cols * cell] = inset.astype(np.uint8)
  if label is not None:
    for r, c in zip(*np.nonzero(label > 0.5), strict=True):
      cv2.rectangle(out, (x0 + c * cell, y0 + r * cell),
                    (x0 + (c + 1) * cell - 1, y0 + (r + 1) * cell - 1), (255, 0, 0), 1)
  return out


def write_video(job: RenderJob) -> Path:
  """The top frames with the grid drawn over them, as an mp4 (mp4v, the release's fps)."""
  path = job.path.with_suffix(".mp4")
  height, width = job.frames.shape[1:3]
  tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.mp4")
  writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, (width, height))
  if not writer.isOpened():
    raise OSError(f"{tmp}: OpenCV cannot write an mp4v video here")
  try:
    for frame in job.frames:
      writer.write(cv2.cvtColor(_draw_grid(frame, job.pred, job.label), cv2.COLOR_RGB2BGR))
  finally:
    writer.release()
  os.replace(tmp, path)
  return path


def render(job: RenderJob) -> list[str]:
  """A rendering worker's job: the picture, and the mp4 with --video."""
  try:
    paths = [plot_prediction(job)] + ([write_video(job)] if job.frames is not None else [])
  except Exception as e:
    raise RuntimeError(f"{job.path}: drawing its picture failed: {type(e).__name__}: {e}") from e
  return [str(p) for p in paths]


class _Renderer:
  """Draws the pictures in worker processes of their own while the model runs (a figure
  costs tens of milliseconds, more than a video's share of the model step on a GPU).

  A thread feeds the pool from a bounded queue, so the main loop never waits for a picture
  and memory stays bounded; a worker that dies fails the next `put` or `close`.
  """

  def __init__(self, workers: int):
    self._jobs: queue.Queue[RenderJob | None] = queue.Queue(maxsize=2 * workers)
    self._pool = workers_lib.WorkerPool(workers, what="render worker")
    self._error: BaseException | None = None
    self._thread = threading.Thread(target=self._run, name="predict-render", daemon=True)
    self._thread.start()

  def _run(self) -> None:
    try:
      for _ in self._pool.imap(render, iter(self._jobs.get, None)):
        pass
    except BaseException as e:  # raised in the main thread by put / close
      job = getattr(e, "job", None)  # a dead worker's
      self._error = RuntimeError(f"{job.path}: drawing its picture failed: {e}" if job else e)
      self._error.__cause__ = e

  def put(self, job: RenderJob | None) -> None:
    while True:
      if self._error is not None:
        raise self._error
      try:
        self._jobs.put(job, timeout=0.5)
        return
      except queue.Full:
        continue

  def close(self) -> None:
    """Waits for every picture asked for, then stops the workers."""
    try:
      if self._thread.is_alive():
        self.put(None)
        self._thread.join()
    finally:
      self._pool.close()
    if self._error is not None:
      raise self._error


# --- in the main process ---------------------------------------------------------------------


def _row(pred: np.ndarray) -> list[list[float]]:
  return [[round(float(v), 6) for v in row] for row in pred]


def scores(pred: np.ndarray, labels: list[np.ndarray | None],
           train_mean: np.ndarray | None) -> list[dict[str, float | None]]:
  """Per video of a batch: PE against its label (evaluate's `per_video_error`), the PEs of
  the two constants evaluate scores beside it (the empty grid, the training mean grid) and
  the skill; None where there is no label (or no training mean). Scored a batch at a time:
  a few array operations per batch, not per video."""
  from vot_jax import evaluate
  from vot_jax import scores as scores_lib

  label = np.stack([np.zeros(GRID_HW, np.float32) if x is None else x for x in labels])
  pe = np.asarray(evaluate.per_video_error(pred[:len(labels)], label))
  pe_zeros = np.asarray(evaluate.per_video_error(np.zeros_like(label), label))
  pe_mean = None if train_mean is None else np.asarray(
      evaluate.per_video_error(np.broadcast_to(train_mean, label.shape), label))
  out = []
  for i, x in enumerate(labels):
    row = dict.fromkeys(("pe", "pe_zeros", "pe_train_mean", "skill"))
    if x is not None:
      row.update(pe=float(pe[i]), pe_zeros=float(pe_zeros[i]))
      if pe_mean is not None:
        row.update(pe_train_mean=float(pe_mean[i]), skill=scores_lib.skill(pe[i], pe_mean[i]))
    out.append(row)
  return out


def _record(video: Video, name: str, example: dict[str, Any], pred: np.ndarray,
            scored: dict[str, float | None]) -> dict[str, Any]:
  """The video's predictions.jsonl line."""
  label = example["label"]
  return {"source": video.source, "name": name, "frames_read": example["frames_read"],
          "pred": _row(pred), "cells": np.argwhere(pred > 0.5).tolist(),
          "label": None if label is None else label.astype(int).tolist(),
          **scored, "label_error": example["label_error"]}


def _title(record: dict[str, Any]) -> str:
  text = f"{record['source']}: {len(record['cells'])} cells above 0.5"
  if record["pe"] is None:
    return text + ", no label" + (f" ({record['label_error']})" if record["label_error"] else "")
  constants = f"empty grid {record['pe_zeros']:.0f}"
  if record["pe_train_mean"] is not None:
    constants += f", train mean {record['pe_train_mean']:.0f}"
  return f"{text}; PE {record['pe']:.0f} ({constants})"


def decode_spec(config: dict[str, Any], image_size: int) -> decode.DecodeSpec:
  """The decoding of the records the run was trained on (the builder config `vot_jax.data`
  opens for its subset, frame size and stride)."""
  from tfds_cloudgripper import build
  from tfds_cloudgripper.cloudgripper_push import CloudgripperPushConfig
  from vot_jax import evaluate

  cfg = build.make_config(config["subset"], image_size=image_size,
                          frame_stride=evaluate.frame_stride(config))
  return (CloudgripperPushConfig(name=cfg) if isinstance(cfg, str) else cfg).decode_spec()


def _train_mean(workdir: str, config: dict[str, Any], image_size: int,
                data_dir: str | None) -> tuple[np.ndarray | None, str | None]:
  """The run's training mean grid (the second constant), or why there is none."""
  from vot_jax import data, evaluate
  from vot_jax.rundir import RunDir

  config = config if data_dir is None else {**config, "data_dir": data_dir}
  try:
    return evaluate.train_label_mean(RunDir(workdir), config, image_size), None
  except data.NotPreparedError as e:
    return None, (f"the run saved no training mean grid and its training records are not "
                  f"in {config['data_dir']} ({e}); pe_train_mean is left out: pass "
                  "--data-dir where they are")


def _batches(outcomes: Iterator[tuple[Video, str, decode.Outcome]], size: int,
             skipped: list[dict[str, str]], bar: Progress
             ) -> Iterator[list[tuple[Video, str, dict[str, Any]]]]:
  """Groups of `size` decoded videos (the last may be shorter); bad ones go to `skipped`."""
  batch = []
  for video, name, (example, skip) in outcomes:
    if example is None:
      kind, reason = skip
      skipped.append({"source": video.source, "kind": kind, "reason": reason})
      bar.write(f"skipped {video.source}: {reason}")
      bar.update(1)
      continue
    batch.append((video, name, example))
    if len(batch) == size:
      yield batch
      batch = []
  if batch:
    yield batch


def predict_workdir(workdir: str, inputs: Sequence[str], out: str, *,
                    batch_size: int | None = None, workers: int = 0, video: bool = False,
                    data_dir: str | None = None, progress: bool = True) -> dict[str, Any]:
  """The predict command; returns its summary (predicted, skipped, videos_per_s, ...).
  Raises PredictError when nothing could be predicted, FileNotFoundError / ValueError for
  a run dir that cannot be used, WorkerDied-caused RuntimeError when a worker dies."""
  import jax
  import jax.numpy as jnp

  from vot_jax import evaluate, parallel

  mesh = parallel.make_mesh()
  model, variables, config = evaluate.load_trained(workdir, mesh)  # before any decoding
  spec = decode_spec(config, model.image_size)
  batch = batch_size or evaluate.eval_batch_size(config["batch_size"], mesh)
  parallel.local_batch_size(batch, mesh)
  videos, skipped = find_videos(inputs)
  for s in skipped:  # the videos skipped later are said as they are met
    print(f"skipped {s['source']}: {s['reason']}", file=sys.stderr)
  out_dir = Path(out)
  out_dir.mkdir(parents=True, exist_ok=True)
  summary = {"workdir": workdir, "out": str(out_dir), "predicted": 0, "skipped": len(skipped)}
  if not videos:  # nothing of an earlier run's output may read as this one's
    fsutil.atomic_write_text(out_dir / PREDICTIONS_FILE, "")
    _write_skipped(out_dir, skipped, 0)
    raise PredictError("nothing to predict: " + "; ".join(s["reason"] for s in skipped))
  train_mean, note = _train_mean(workdir, config, model.image_size, data_dir)
  if note:
    print(f"note: {note}", file=sys.stderr)
  shape = (batch, spec.num_frames, model.image_size, model.image_size, 3)
  start = time.perf_counter()
  step = evaluate.make_predict_fn(model, mesh).lower(
      variables, jax.ShapeDtypeStruct(shape, jnp.uint8,
                                      sharding=parallel.batch_sharding(mesh))).compile()
  compile_s = time.perf_counter() - start
  names = output_names(videos)
  decoders = max(1, min(workers or os.cpu_count() or 1, len(videos)))
  bar = Progress(len(videos), desc="predict", unit="video", enabled=progress)
  lines = out_dir / f".{PREDICTIONS_FILE}.{os.getpid()}.tmp"
  records = []
  start = time.perf_counter()
  try:
    with workers_lib.WorkerPool(decoders, what="decode worker") as pool, lines.open("w") as f:
      renderer = _Renderer(max(1, decoders // 2))
      try:
        jobs = [(v, spec, video) for v in videos]
        outcomes = zip(videos, names, pool.imap(read_video, jobs), strict=True)
        pending = None
        try:
          for group in _batches(outcomes, batch, skipped, bar):
            frames = np.zeros(shape, np.uint8)  # the last batch padded: one compiled shape
            frames[:len(group)] = [example["video"] for _, _, example in group]
            result = step(variables, parallel.to_global(frames, mesh))  # runs while we read
            if pending is not None:
              records += _finish(*pending, train_mean, out_dir, f, renderer, bar)
            pending = (group, result)
          if pending is not None:
            records += _finish(*pending, train_mean, out_dir, f, renderer, bar)
        except workers_lib.WorkerDied as e:  # not a bad video: whatever killed it may recur
          raise RuntimeError(f"decoding {e.job[0].top} failed: {e}") from e
      finally:
        renderer.close()
    os.replace(lines, out_dir / PREDICTIONS_FILE)
  finally:
    bar.close()
    lines.unlink(missing_ok=True)
  seconds = time.perf_counter() - start
  _write_skipped(out_dir, skipped, len(records))
  summary.update(predicted=len(records), skipped=len(skipped), seconds=round(seconds, 3),
                 videos_per_s=round(len(records) / seconds, 3), compile_s=round(compile_s, 2),
                 batch_size=batch, devices=mesh.devices.size, decode_workers=decoders)
  if not records:
    raise PredictError(f"no video could be predicted ({len(skipped)} skipped; "
                       f"{out_dir / SKIPPED_FILE} lists them)")
  return summary


def _finish(group: list[tuple[Video, str, dict[str, Any]]], result: Any,
            train_mean: np.ndarray | None, out_dir: Path, lines: Any,
            renderer: _Renderer, bar: Progress) -> list[dict[str, Any]]:
  """One batch's predictions to predictions.jsonl and the renderer."""
  from vot_jax import parallel

  preds = parallel.to_host(result)[:len(group)]  # padding rows dropped
  scored = scores(preds, [example["label"] for _, _, example in group], train_mean)
  records = []
  for (video, name, example), pred, score in zip(group, preds, scored, strict=True):
    record = _record(video, name, example, pred, score)
    lines.write(json.dumps(record) + "\n")
    renderer.put(RenderJob(out_dir / name, _title(record), example["strip"], pred,
                           example["label"], example["frames"]))
    records.append(record)
    bar.update(1)
  return records


def _write_skipped(out_dir: Path, skipped: list[dict[str, str]], predicted: int) -> None:
  kinds = collections.Counter(s["kind"] for s in skipped)
  fsutil.atomic_write_json(out_dir / SKIPPED_FILE, {
      "predicted": predicted, "skipped_count": len(skipped), "skipped_by_kind": dict(kinds),
      "skipped": skipped})


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m vot_jax predict",
      description="Predict the trajectory grid of raw top-camera videos with a finished run "
      "(or imported weights). Writes OUT/predictions.jsonl, OUT/<name>.png per video and "
      "OUT/skipped.json; prints a JSON summary line.")
  parser.add_argument("inputs", nargs="+", metavar="INPUT",
                      help="top-camera mp4s, folders of them, recording folders "
                      "(robotCR<NN>/ holding Video/) or raw trees")
  parser.add_argument("--workdir", required=True,
                      help="a finished `python -m vot_jax train` run, or an import-torch workdir")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--video", action="store_true",
                      help="also OUT/<name>.mp4: the top frames with the grid drawn over them")
  parser.add_argument("--batch-size", type=int, default=None,
                      help="videos per model call (default: the training batch, rounded up to "
                      "a multiple of the device count)")
  parser.add_argument("--workers", type=int, default=0,
                      help="decoding processes (default 0: one per CPU core)")
  parser.add_argument("--data-dir", default=None,
                      help="where the run's training records are, for the train-mean constant "
                      "of a run that saved none (default: the run's own data dir)")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")
  args = parser.parse_args(argv)
  if args.workers < 0 or (args.batch_size is not None and args.batch_size < 1):
    parser.error("--workers must be >= 0 and --batch-size >= 1")
  from tfds_cloudgripper.cli import quiet_tfds_notices

  quiet_tfds_notices()
  try:
    summary = predict_workdir(args.workdir, args.inputs, args.out, batch_size=args.batch_size,
                              workers=args.workers, video=args.video, data_dir=args.data_dir,
                              progress=not args.no_progress)
  except PredictError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  except (FileNotFoundError, ValueError, RuntimeError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"predicted {summary['predicted']} videos in {summary['seconds']:.1f} s "
        f"({summary['videos_per_s']:.2f} videos/s; compiling took {summary['compile_s']:.1f} s)"
        + (f"; skipped {summary['skipped']}, listed in {Path(args.out) / SKIPPED_FILE}"
           if summary["skipped"] else ""), file=sys.stderr)
  print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
