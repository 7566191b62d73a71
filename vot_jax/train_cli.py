"""`python -m vot_jax.train`: the flags are TrainConfig's fields (see `config.add_flags`).

Rerunning the same command resumes from the workdir's last checkpoint. Prints
result.json's content as one JSON line; exit status 1 on a configuration or
data error, or a non-finite loss.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from vot_jax import config as config_lib


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog="python -m vot_jax.train",
      description="Train one VOT model on one CloudGripper-Push sub-dataset. Rerunning the same "
      "command resumes from the workdir's last checkpoint.",
      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  return config_lib.add_flags(parser)


def main(argv: Sequence[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  import jax  # after parsing: --help and flag errors answer without loading jax

  from tfds_cloudgripper.cli import quiet_tfds_notices
  from vot_jax import data, parallel, train
  from vot_jax.models import create_model
  from vot_jax.rundir import WorkdirMismatchError

  quiet_tfds_notices()
  parallel.initialize_distributed()
  try:
    config = config_lib.TrainConfig(**vars(args))
    if config.manual_dir is not None:  # the command builds missing data; train() only opens it
      image_size = create_model(config.variant, config.preset).image_size
      data.build_if_missing(config.subset, image_size=image_size, data_dir=config.data_dir,
                            manual_dir=config.manual_dir, frame_stride=config.frame_stride)
    result = train.train(config)
  except (train.NonFiniteLossError, WorkdirMismatchError, ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if jax.process_index() == 0:
    print(json.dumps(result, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
