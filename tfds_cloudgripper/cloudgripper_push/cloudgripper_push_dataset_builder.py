"""cloudgripper_push: CloudGripper-Push-1K's 18 sub-datasets as TFDS configs.

Reads raw recordings (the release, or tfds_cloudgripper.simulate's output) from
the manual directory and writes one example per recording.

Memory stays flat in the number of recordings:
* tfds's shuffling writer (GeneratorBasedBuilder) keeps up to 1 GB of a split's
  serialized examples in memory before it spills to disk
  (tensorflow_datasets/core/shuffle.py, MAX_MEM_BUFFER_SIZE), so this is a
  tfds.core.ShardBasedBuilder, which writes shard by shard in the raw tree's
  order. Readers shuffle: tfds.data_source + grain by global index, tfds.load
  with shuffle_files=True and a shuffle buffer.
* ShardBasedBuilder's writer keeps every example of the shard it is writing
  (an itertools.tee in tfds's ShardWriter.write), so workers write the JPEG
  frames to files under the incomplete dataset directory and examples name
  them (tfds.features.Image reads a path when it encodes); only file names and
  the small arrays stay in memory. A shard's files are deleted once it is written.
* At most 2 x workers decoded recordings are in flight (workers.WorkerPool, whose
  worker processes never import the caller's __main__: plain scripts work).

This module must not use `os` or `open` (DatasetBuilderTestCase forbids them
here); file access goes through epath and the helper modules.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import json
import multiprocessing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import tensorflow_datasets as tfds
from absl import logging
from etils import epath

from tfds_cloudgripper import layout, tracking
from tfds_cloudgripper import workers as workers_lib
from tfds_cloudgripper.cloudgripper_push import decode
from tfds_cloudgripper.cloudgripper_push.features import frames_feature
from tfds_cloudgripper.labels import GRID_HW
from tfds_cloudgripper.subsets import SUBSET_NAMES, get_subset

SPLITS = ("train", "test")
SKIPPED_FILE = "skipped.json"

_MANUAL_DOWNLOAD_INSTRUCTIONS = """\
CloudGripper-Push-1K (1.4 TB, 460,000 recordings) is released by its authors at
https://cloudgripper.org. Download the object folders of the sub-datasets you
want (e.g. `Ball/Single/` for ball_single) and place them so that the manual
directory holds `<Object>/<Background>/<session>/robotCR<NN>/{Video,Bottom_Video,Position,Test}`:

    <manual_dir>/Ball/Single/20230817_2/robotCR19/Video/video_0.mp4

then point the builder at it:

    python -m tfds_cloudgripper.build --subset ball_single --manual-dir <manual_dir> --data-dir <data_dir>

or, in Python,
`tfds.builder("cloudgripper_push/ball_single", data_dir=...).download_and_prepare(
download_config=tfds.download.DownloadConfig(manual_dir=<manual_dir>))`.
The default manual directory is `<data_dir>/downloads/manual/`.

Folder names are matched case-insensitively with known aliases (Quadruple =
Quintuple, Quadruple_static = Quintuple_Static, Ball_Green = Green_Ball, ...).
If your copy spells them differently, map subsets to folders with a YAML file,
e.g. `ball_quintuple: [Ball/MyFiveBalls]`, passed as
`CloudgripperPushConfig(folder_map=...)` or in $CLOUDGRIPPER_FOLDER_MAP.

Without the real data, `python -m tfds_cloudgripper.simulate --out <manual_dir> ...`
writes simulated recordings in the same layout.
"""


class BuildError(RuntimeError):
  """The build would lose too much data or produce an empty split."""


@dataclasses.dataclass(eq=False, kw_only=True)
class CloudgripperPushConfig(tfds.core.BuilderConfig):
  """One sub-dataset at given settings.

  Attributes:
    subset: one of the 18 subset names; defaults to `name`.
    image_size: side S of the square top-video frames, (T, S, S, 3).
    frame_stride: keep top and bottom frames 0, stride, 2*stride, ... of 50.
    bottom_preview_size: (height, width) of the bottom-video preview frames.
    jpeg_quality: JPEG quality of the stored frames, 1..100.
    label_source: "position" (the Position file; recordings without one are
      skipped), "tracker" (the colour tracker on the bottom video) or "auto"
      (the Position file where there is one, the tracker elsewhere).
    folder_map: YAML file mapping subsets to raw folders (see layout.py); None
      reads $CLOUDGRIPPER_FOLDER_MAP, else the default aliases. A map from the
      environment names the config as an explicit one does (`pin_folder_map`).
    max_skipped_fraction: fail the build if more than this fraction of the
      recordings had to be skipped.
    recordings_per_shard: recordings per record file; one shard's examples
      are held in memory while it is written.
  """

  subset: str = ""
  image_size: int = 224
  frame_stride: int = 2
  bottom_preview_size: tuple[int, int] = (120, 160)
  jpeg_quality: int = 95
  label_source: str = "position"
  folder_map: str | None = None
  max_skipped_fraction: float = 0.05
  recordings_per_shard: int = 64

  def __post_init__(self):
    self.subset = self.subset or self.name
    subset = get_subset(self.subset)
    self.bottom_preview_size = tuple(self.bottom_preview_size)
    checks = {
        "image_size must be a positive int": self.image_size >= 1,
        "frame_stride must be in 1..50": 1 <= self.frame_stride <= decode.FRAMES,
        "bottom_preview_size must be (height, width), both positive":
            len(self.bottom_preview_size) == 2 and min(self.bottom_preview_size) >= 1,
        "jpeg_quality must be in 1..100": 1 <= self.jpeg_quality <= 100,
        f"label_source must be one of {decode.LABEL_SOURCES}":
            self.label_source in decode.LABEL_SOURCES,
        "max_skipped_fraction must be in [0, 1]": 0.0 <= self.max_skipped_fraction <= 1.0,
        "recordings_per_shard must be >= 1": self.recordings_per_shard >= 1,
    }
    for message, ok in checks.items():
      if not ok:
        raise ValueError(f"CloudgripperPushConfig {self.name!r}: {message}")
    if self.description is None:
      self.description = (
          f"{subset.object} ({subset.color}) target, background {subset.background} "
          f"({subset.background_count} x {subset.background_kind}); "
          f"{self.image_size}x{self.image_size} frames, stride {self.frame_stride}, "
          f"labels from {self.label_source}.")

  def decode_spec(self) -> decode.DecodeSpec:
    subset = get_subset(self.subset)
    return decode.DecodeSpec(
        image_size=self.image_size, frame_stride=self.frame_stride,
        preview_hw=self.bottom_preview_size, jpeg_quality=self.jpeg_quality,
        label_source=self.label_source, color=subset.color, object_name=subset.object)


def occlusion_rate_doc(subset: str) -> str:
  """The `occlusion_rate` feature's doc: the formula is the authors', the threshold may not be."""
  threshold = tracking.OCCLUSION_THRESHOLDS[get_subset(subset).object]
  return ("occlusion of the target in the top video, 1 - mean over frames of "
          "clip(target-colour area / threshold, 0, 1) (the authors' formula); threshold "
          f"{threshold.describe()}")


# Config fields and their tag in a config name.
_NAME_TAGS = {"image_size": "s", "frame_stride": "f", "bottom_preview_size": "p",
              "jpeg_quality": "q", "label_source": "l", "folder_map": "m",
              "max_skipped_fraction": "k", "recordings_per_shard": "r"}
_DEFAULTS = CloudgripperPushConfig(name=SUBSET_NAMES[0])


def _tag_value(field: str, value) -> str:
  if field == "bottom_preview_size":
    return "x".join(str(v) for v in value)
  if field == "folder_map":  # the file's content decides which folders feed the subset
    try:
      content = epath.Path(value).read_bytes()
    except OSError as e:
      raise layout.LayoutError(
          f"{value}: cannot read folder map (config folder_map or "
          f"${layout.FOLDER_MAP_ENV}): {e}") from e
    return hashlib.sha256(content).hexdigest()[:8]
  return str(value)


def config_name(subset: str, **settings) -> str:
  """`subset` at default settings, else e.g. `ball_single_s32_ltracker`."""
  get_subset(subset)
  tags = [f"{tag}{_tag_value(field, settings[field])}" for field, tag in _NAME_TAGS.items()
          if settings.get(field) is not None
          and settings[field] != getattr(_DEFAULTS, field)]
  return "_".join([subset, *tags])


def pin_folder_map(config: CloudgripperPushConfig) -> CloudgripperPushConfig:
  """`config`, or, when it names no folder map and $CLOUDGRIPPER_FOLDER_MAP is set, a copy
  that names that file and is named as if it had been given explicitly.

  The map decides which recordings a build holds, so it is part of the build's identity:
  records built under one map are never reused under another (or under none).
  """
  path = layout.folder_map_path(config.folder_map)
  if config.folder_map is not None or path is None:
    return config
  settings = {field: getattr(config, field) for field in _NAME_TAGS}
  if config.name == config_name(config.subset, **settings):
    name = config_name(config.subset, **{**settings, "folder_map": path})
  else:  # a name of the user's own: tag it the same way, at the end
    name = f"{config.name}_{_NAME_TAGS['folder_map']}{_tag_value('folder_map', path)}"
  return dataclasses.replace(config, name=name, folder_map=path)


class _LocalDatasetInfo(tfds.core.DatasetInfo):
  """A DatasetInfo that never looks on TFDS's GCS bucket, where cloudgripper_push is not:
  tfds's lookup, made for every builder of unprepared data, leaves one empty
  `tempfile.mkdtemp` directory behind each time."""

  def initialize_from_bucket(self) -> None:
    pass


class Builder(tfds.core.ShardBasedBuilder):
  """CloudGripper-Push-1K: top-camera videos of planar pushing -> trajectory grid."""

  VERSION = tfds.core.Version("1.0.0")
  RELEASE_NOTES: ClassVar[dict[str, str]] = {"1.0.0": "Initial release: 18 sub-datasets of CloudGripper-Push-1K."}
  BUILDER_CONFIGS: ClassVar[list[CloudgripperPushConfig]] = [CloudgripperPushConfig(name=name) for name in SUBSET_NAMES]
  DEFAULT_BUILDER_CONFIG_NAME = "ball_single"
  MANUAL_DOWNLOAD_INSTRUCTIONS = _MANUAL_DOWNLOAD_INSTRUCTIONS

  def __init__(self, *, num_workers: int = 0, **kwargs):
    """`num_workers`: decoding processes, 0 = one per CPU core (how, not what, to build)."""
    if num_workers < 0:
      raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    self._num_workers = num_workers
    self._shards: dict[str, list[Any]] | None = None  # set only while a build writes them
    super().__init__(**kwargs)

  def _create_builder_config(self, builder_config, version):
    # Every way of naming a config (tfds.builder("cloudgripper_push/NAME"), tfds.load, a
    # CloudgripperPushConfig) passes here, so this is the one place the environment's folder
    # map enters the config and its name.
    config = super()._create_builder_config(builder_config, version)
    return None if config is None else pin_folder_map(config)

  def _info(self) -> tfds.core.DatasetInfo:
    cfg = self.builder_config
    n = cfg.decode_spec().num_frames
    s = cfg.image_size
    features = tfds.features.FeaturesDict({
        "video": frames_feature(
            n, (s, s, 3), f"top camera (occluded view), frames 0, {cfg.frame_stride}, ... "
            f"resized to {s}x{s}, RGB"),
        "bottom_video": frames_feature(
            n, (*cfg.bottom_preview_size, 3), "bottom camera preview for plots, RGB"),
        "trajectory": tfds.features.Tensor(
            shape=(decode.FRAMES, 2), dtype=np.float32,
            doc="target (row, col) per frame, bottom-video pixels"),
        "label": tfds.features.Tensor(
            shape=GRID_HW, dtype=np.float32,
            doc="occupancy grid of every second trajectory point, 12 rows x 16 cols"),
        "occlusion_rate": tfds.features.Scalar(
            dtype=np.float32, doc=occlusion_rate_doc(cfg.subset)),
        "id": tfds.features.Text(doc="top video path relative to the manual dir"),
        "object": tfds.features.Text(doc="object folder, e.g. Ball"),
        "background": tfds.features.Text(doc="background folder, e.g. Single"),
        "session": tfds.features.Text(doc="session folder, e.g. 20230817_2"),
        "robot": tfds.features.Text(doc="robot folder, e.g. robotCR19"),
    })
    # As dataset_info_from_configs, with the bucket lookup left out.
    card = self.get_metadata()
    return _LocalDatasetInfo(
        builder=self,
        description=card.description or None,
        citation=card.citation or None,
        features=features,
        supervised_keys=("video", "label"),
        homepage="https://cloudgripper.org",
        metadata=tfds.core.MetadataDict(
            subset=cfg.subset, image_size=cfg.image_size, frame_stride=cfg.frame_stride,
            bottom_preview_size=list(cfg.bottom_preview_size),
            jpeg_quality=cfg.jpeg_quality, label_source=cfg.label_source),
    )

  def _download_and_prepare(self, dl_manager, download_config=None) -> None:
    # Everything one build accumulates is local here: the recordings, the worker pool, the
    # log of what was skipped. tfds asks for the shards through _shard_iterators_per_split
    # with nothing but dl_manager, so the planned shards cross over in self._shards, set
    # only while tfds writes them.
    cfg = self.builder_config
    by_split = _recordings_by_split(Path(str(dl_manager.manual_dir)), cfg)
    log = _BuildLog(found={split: len(recs) for split, recs in by_split.items()})
    frames_root = self.data_path / "_frames"  # in the incomplete dir: tfds deletes it on failure
    workers = min(self._num_workers or multiprocessing.cpu_count(),
                  sum(log.found.values()))
    try:
      with workers_lib.WorkerPool(workers, what="decode worker") as pool:
        self._shards = _plan_shards(by_split, cfg, pool, frames_root, log)
        super()._download_and_prepare(dl_manager, download_config)
    finally:
      self._shards = None
      if frames_root.exists():
        frames_root.rmtree()
    examples = {split: self.info.splits[split].num_examples for split in SPLITS}
    # During the build self.data_path is a temporary sibling of the final directory.
    _check_and_report(log, cfg, examples, self.data_path,
                      self.data_path.parent / str(self.version))

  def _shard_iterators_per_split(self, dl_manager) -> dict[str, list[Any]]:
    return self._shards


@dataclasses.dataclass
class _BuildLog:
  """What one build saw: recordings found per split, and those skipped (appended as the
  shards are decoded), for skipped.json and the build's pass/fail check."""

  found: dict[str, int]
  skipped: list[dict[str, str]] = dataclasses.field(default_factory=list)


def _recordings_by_split(manual_dir: Path, cfg: CloudgripperPushConfig
                         ) -> dict[str, list[layout.Recording]]:
  recordings = layout.find_recordings(
      manual_dir, cfg.subset, layout.resolve_folder_map(cfg.folder_map))
  by_split = {split: [r for r in recordings if r.split == split] for split in SPLITS}
  for split, recs in by_split.items():
    if not recs:
      raise BuildError(
          f"{manual_dir}: subset {cfg.subset!r} has no {split} recordings "
          f"({'inside' if split == 'test' else 'outside'} Test/ folders)")
  logging.info("%s: %s", cfg.name, ", ".join(f"{len(v)} {k}" for k, v in by_split.items()))
  return by_split


def _plan_shards(by_split: dict[str, list[layout.Recording]], cfg: CloudgripperPushConfig,
                 pool: workers_lib.WorkerPool, frames_root: epath.Path, log: _BuildLog
                 ) -> dict[str, list[Any]]:
  """Per split, one example generator per `recordings_per_shard` recordings, in the raw
  tree's order; each spills its frames under its own directory of `frames_root`."""
  spec, per = cfg.decode_spec(), cfg.recordings_per_shard
  return {
      split: [functools.partial(_generate_shard, recs[i:i + per], spec, pool,
                                frames_root / f"{split}-{i // per:05d}", log, cfg.name)
              for i in range(0, len(recs), per)]
      for split, recs in by_split.items()
  }


def _generate_shard(recordings: list[layout.Recording], spec: decode.DecodeSpec,
                    pool: workers_lib.WorkerPool, shard_dir: epath.Path, log: _BuildLog,
                    config_name: str) -> Iterator[tuple[str, dict[str, Any]]]:
  shard_dir.mkdir(parents=True)
  jobs = [(r, spec, str(shard_dir / f"{i:05d}")) for i, r in enumerate(recordings)]
  outcomes = pool.imap(decode.decode_or_skip, jobs)
  for rec in recordings:
    try:
      example, skip = next(outcomes)
    except workers_lib.WorkerDied as e:
      # Not a bad recording to skip: the process died (killed, out of memory, a crash in
      # OpenCV), and whatever killed it may kill the next one too.
      raise BuildError(f"cloudgripper_push/{config_name}: decoding "
                       f"{e.job[0].id} failed: {e}") from e
    if example is None:
      kind, reason = skip
      logging.warning("skipping %s: %s", rec.id, reason)
      log.skipped.append({"id": rec.id, "split": rec.split, "kind": kind, "reason": reason})
      continue
    yield rec.id, example
  # tfds encoded (read) each example's files before asking for the next one.
  shard_dir.rmtree()


def _check_and_report(log: _BuildLog, cfg: CloudgripperPushConfig, examples: dict[str, int],
                      data_path: epath.Path, final_dir: epath.Path) -> None:
  """Writes skipped.json into `data_path`; fails the build on an empty split or too many
  skips (`final_dir` is where the records land when the build succeeds)."""
  skipped, total = log.skipped, sum(log.found.values())
  kinds = collections.Counter(s["kind"] for s in skipped)
  report = {
      "config": cfg.name,
      "subset": cfg.subset,
      "recordings": log.found,
      "examples": examples,
      "skipped_count": len(skipped),
      "skipped_by_kind": dict(kinds),
      "skipped": skipped,
  }
  text = json.dumps(report, indent=1)
  (data_path / SKIPPED_FILE).write_text(text)
  if skipped:
    logging.warning("%s: skipped %d of %d recordings (%s); details in %s", cfg.name,
                    len(skipped), total, ", ".join(f"{k}: {v}" for k, v in kinds.most_common()),
                    final_dir / SKIPPED_FILE)
  problems = [f"split {split!r} is empty: all {log.found[split]} recordings skipped"
              for split in SPLITS if examples[split] == 0]
  if len(skipped) > cfg.max_skipped_fraction * total:
    problems.append(f"{len(skipped)} of {total} recordings skipped, more than "
                    f"max_skipped_fraction={cfg.max_skipped_fraction}")
  # The incomplete dataset directory is deleted on failure: keep the report beside it.
  failed = data_path.parent / f"{final_dir.name}-{SKIPPED_FILE}"
  if not problems:
    failed.unlink(missing_ok=True)  # from an earlier failed build
  else:
    failed.write_text(text)
    first = "; ".join(f"{s['id']}: {s['reason']}" for s in skipped[:5])
    raise BuildError(
        f"cloudgripper_push/{cfg.name}: {'; '.join(problems)}. Skipped by kind: "
        f"{dict(kinds.most_common())}. First: {first}. Full list: {failed}")
