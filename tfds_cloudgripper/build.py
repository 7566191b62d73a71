"""Prepare one sub-dataset from raw recordings: `python -m tfds_cloudgripper.build`.

    python -m tfds_cloudgripper.build --subset ball_single --manual-dir RAW --data-dir D \\
        [--image-size 32] [--file-format array_record|tfrecord]

A dataset that is already prepared in `data_dir` is reused, not rebuilt.
Settings other than the defaults get their own config name (`config_name`), so
builds at different frame sizes live side by side in one data_dir.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import tensorflow_datasets as tfds

from tfds_cloudgripper import layout
from tfds_cloudgripper.cloudgripper_push import Builder, CloudgripperPushConfig, config_name
from tfds_cloudgripper.cloudgripper_push.decode import LABEL_SOURCES
from tfds_cloudgripper.subsets import SUBSET_NAMES

FILE_FORMATS = ("array_record", "tfrecord")

_DEFAULTS = CloudgripperPushConfig(name=SUBSET_NAMES[0])


def make_config(subset: str, **settings) -> CloudgripperPushConfig | str:
  """A config for `subset` with CloudgripperPushConfig fields `settings`, named by them.

  At default settings: the registered config's name (tfds refuses a custom
  config that reuses a registered name).
  """
  if isinstance(settings.get("bottom_preview_size"), list):
    settings["bottom_preview_size"] = tuple(settings["bottom_preview_size"])
  name = config_name(subset, **settings)
  if name == subset:
    return subset
  return CloudgripperPushConfig(name=name, subset=subset, **settings)


def build(subset_or_config: str | CloudgripperPushConfig, manual_dir: str | os.PathLike,
          data_dir: str | os.PathLike, file_format: str = "array_record",
          num_workers: int = 0, **settings) -> tfds.core.DatasetBuilder:
  """Prepares a sub-dataset in `data_dir` from raw recordings in `manual_dir`.

  Args:
    subset_or_config: a subset name (then `settings` are CloudgripperPushConfig
      fields, e.g. image_size=32) or a CloudgripperPushConfig.
    manual_dir: the raw tree, holding <Object>/<Background>/...
    data_dir: where prepared datasets live.
    file_format: "array_record" (tfds.data_source, no TensorFlow) or "tfrecord"
      (tfds.load, needs TensorFlow).
    num_workers: decoding processes; 0 = one per CPU core.

  Returns:
    The prepared builder: `.as_data_source(split)`, `.as_dataset(split)`,
    `.data_path` (holds skipped.json).
  """
  if file_format not in FILE_FORMATS:
    raise ValueError(f"file_format must be one of {FILE_FORMATS}, got {file_format!r}")
  if isinstance(subset_or_config, CloudgripperPushConfig):
    if settings:
      raise ValueError("pass settings either in the config or as keywords, not both")
    config = subset_or_config
  else:
    config = make_config(subset_or_config, **settings)
  builder = Builder(config=config, data_dir=os.fspath(data_dir), file_format=file_format,
                    num_workers=num_workers)
  if not builder.is_prepared() and not Path(manual_dir).is_dir():
    raise layout.LayoutError(
        f"{manual_dir}: raw data folder does not exist. It should hold "
        f"<Object>/<Background>/<session>/robotCR<NN>/...; see the real data at "
        f"https://cloudgripper.org, or write simulated recordings with "
        f"`python -m tfds_cloudgripper.simulate --out {manual_dir}`.")
  builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(manual_dir=os.fspath(manual_dir)))
  return builder


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m tfds_cloudgripper.build", description=__doc__.split("\n\n")[0],
      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  parser.add_argument("--subset", required=True, choices=SUBSET_NAMES, metavar="NAME",
                      help="one of: " + ", ".join(SUBSET_NAMES))
  parser.add_argument("--manual-dir", required=True,
                      help="raw recordings: <Object>/<Background>/<session>/robotCR<NN>/...")
  parser.add_argument("--data-dir", required=True, help="where prepared datasets are written")
  parser.add_argument("--file-format", choices=FILE_FORMATS, default="array_record")
  parser.add_argument("--image-size", type=int, default=_DEFAULTS.image_size,
                      help="side of the square top-video frames")
  parser.add_argument("--frame-stride", type=int, default=_DEFAULTS.frame_stride)
  parser.add_argument("--jpeg-quality", type=int, default=_DEFAULTS.jpeg_quality)
  parser.add_argument("--label-source", choices=LABEL_SOURCES, default=_DEFAULTS.label_source,
                      help="position: Position files; tracker: colour tracker on the bottom "
                      "video; auto: Position file where present, else tracker")
  parser.add_argument("--folder-map", default=None,
                      help="YAML file mapping subsets to raw folders "
                      "(default: $CLOUDGRIPPER_FOLDER_MAP, else built-in aliases)")
  parser.add_argument("--workers", type=int, default=0, help="decoding processes; 0 = all cores")
  parser.add_argument("--max-skipped-fraction", type=float,
                      default=_DEFAULTS.max_skipped_fraction)
  args = parser.parse_args(argv)
  try:
    builder = build(
        args.subset, args.manual_dir, args.data_dir, args.file_format,
        image_size=args.image_size, frame_stride=args.frame_stride,
        jpeg_quality=args.jpeg_quality, label_source=args.label_source,
        folder_map=args.folder_map, num_workers=args.workers,
        max_skipped_fraction=args.max_skipped_fraction)
  except (ValueError, RuntimeError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  splits = ", ".join(f"{name}: {info.num_examples}" for name, info in builder.info.splits.items())
  print(f"cloudgripper_push/{builder.builder_config.name} at {builder.data_path} ({splits})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
