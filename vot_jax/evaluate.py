"""Evaluation: prediction error (PE) over a whole test split, and the generalisation gap.

    python -m vot_jax.evaluate --workdir W --subset ball_double [--manual-dir RAW --data-dir D]

PE (the reference's loss, on the 255 scale) = mean over test videos of the mean
over the 12 x 16 cells of (255 R - 255 P)^2. Every test video counts once: the
last batch is padded and the padding masked out. The training loss is the same
function (`prediction_error`) without a mask.

A PE means something only beside constants scored the same way on the same
videos, so every evaluation also reports `pe_zeros` (the empty grid),
`pe_train_mean` (the mean label grid of the model's own training split: for a
fine-tuned model, its fine-tuning examples) and `skill = 1 - pe / pe_train_mean`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tfds_cloudgripper.cli import quiet_tfds_notices
from tfds_cloudgripper.progress import Progress
from vot_jax import checkpoint, data, parallel, scores
from vot_jax import config as config_lib
from vot_jax.programs import ProgramCache, model_key
from vot_jax.rundir import RunDir


def per_video_error(pred: jax.Array, label: jax.Array) -> jax.Array:
  """(B,) mean over the grid cells of (255 * label - 255 * pred)^2."""
  diff = 255.0 * label.astype(jnp.float32) - 255.0 * pred.astype(jnp.float32)
  return jnp.mean(jnp.square(diff), axis=tuple(range(1, diff.ndim)))


def prediction_error(pred: jax.Array, label: jax.Array,
                     mask: jax.Array | None = None) -> jax.Array:
  """PE: mean over (unmasked) videos of `per_video_error`; the training loss when mask is None."""
  err = per_video_error(pred, label)
  if mask is None:
    return jnp.mean(err)
  mask = mask.astype(jnp.float32)
  return jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def baselines(pe: float, label: np.ndarray, train_mean: np.ndarray) -> dict[str, float]:
  """PEs of the two constants on the videos whose `label`s gave `pe`, and the skill."""
  label = jnp.asarray(label)
  pe_zeros = float(prediction_error(jnp.zeros_like(label), label))
  pe_mean = float(prediction_error(jnp.broadcast_to(jnp.asarray(train_mean), label.shape), label))
  return {"pe_zeros": pe_zeros, "pe_train_mean": pe_mean, "skill": scores.skill(pe, pe_mean)}


def make_predict_fn(model: Any, mesh: jax.sharding.Mesh):
  """Jitted (variables, video) -> (pred, ...) with the batch split over "data"."""

  def predict(variables, video):
    return model.apply(variables, video, train=False)

  return jax.jit(predict, in_shardings=(parallel.replicated(mesh), parallel.batch_sharding(mesh)),
                 out_shardings=parallel.batch_sharding(mesh))


def _global_ids(ids: np.ndarray, local_batch: int) -> np.ndarray:
  """Every process's ids in the global arrays' row order: batch by batch, process 0 first.

  Strings do not travel through jax: they are gathered as fixed-width bytes.
  """
  width = max(1, max((len(bytes(s)) for s in ids), default=1))
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    width = int(np.max(multihost_utils.process_allgather(np.int32(width))))
  raw = np.zeros((len(ids), width), np.uint8)
  for i, s in enumerate(ids):
    raw[i, : len(bytes(s))] = np.frombuffer(bytes(s), np.uint8)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    raw = np.asarray(multihost_utils.process_allgather(raw))  # (processes, rows, width)
    p = raw.shape[0]
    raw = raw.reshape(p, -1, local_batch, width).transpose(1, 0, 2, 3).reshape(-1, width)
  return np.asarray([bytes(r).rstrip(b"\0").decode() for r in raw], dtype=object)


def evaluate(model: Any, variables: Any, source: Any, batch_size: int,
             mesh: jax.sharding.Mesh, *, train_mean: np.ndarray, workers: int = 0,
             progress: bool = False, programs: ProgramCache | None = None) -> dict[str, Any]:
  """PE of `model` over every example of `source` (a tfds data source or like), beside
  the constants' PEs (`train_mean`: the (12, 16) mean label grid of the model's training
  examples).

  Returns {"pe", "pe_zeros", "pe_train_mean", "skill", "num_videos", "pred" (N,12,16),
  "label", "id" (N,), "error" (N,)}. Reusable: load a model once, call this for several
  test splits.
  """
  parallel.local_batch_size(batch_size, mesh)
  programs = ProgramCache() if programs is None else programs
  predict = programs.get(("predict", model_key(model), mesh), lambda: make_predict_fn(model, mesh))
  preds, labels, masks, ids = [], [], [], []
  batches = data.eval_batches(source, global_batch=batch_size, workers=workers,
                              process_index=jax.process_index(),
                              process_count=jax.process_count())
  bar = Progress(-(-len(source) // batch_size), desc="eval", unit="batch",
                 enabled=progress and jax.process_index() == 0)
  try:
    for local in batches:
      g = parallel.to_global({k: local[k] for k in ("video", "label", "mask")}, mesh)
      preds.append(parallel.to_host(predict(variables, g["video"])))
      labels.append(parallel.to_host(g["label"]))
      masks.append(parallel.to_host(g["mask"]))
      ids.append(local["id"])
      bar.update(1)
  finally:
    batches.close()
    bar.close()
  pred, label = np.concatenate(preds), np.concatenate(labels)
  mask = np.concatenate(masks) > 0
  id_arr = _global_ids(np.concatenate(ids), batch_size // jax.process_count())
  pe = float(prediction_error(jnp.asarray(pred), jnp.asarray(label), jnp.asarray(mask)))
  error = np.asarray(per_video_error(jnp.asarray(pred), jnp.asarray(label)))
  return {"pe": pe, **baselines(pe, label[mask], train_mean), "num_videos": int(mask.sum()),
          "pred": pred[mask], "label": label[mask], "id": id_arr[mask], "error": error[mask]}


SUMMARY_KEYS = ("pe", "pe_zeros", "pe_train_mean", "skill", "num_videos")


def save_evaluation(result: dict[str, Any], run: RunDir, subset: str,
                    **extra: Any) -> dict[str, Any]:
  """Writes the run's eval/`subset`.json (pe and baselines, counts, `extra`) and .npz
  (pred, label, id, error) from process 0; returns the json's content."""
  summary = {k: result[k] for k in SUMMARY_KEYS}
  summary.update(subset=subset, **extra)
  if jax.process_index() == 0:
    run.write_eval(subset, summary, {"pred": result["pred"], "label": result["label"],
                                     "id": np.asarray(result["id"], dtype=str),
                                     "error": result["error"]})
  return summary


def model_from_config(config: dict[str, Any]) -> Any:
  from vot_jax.models import create_model

  return create_model(config["variant"], config["preset"], dtype=config["precision"])


def variable_shapes(model: Any, programs: ProgramCache | None = None) -> Any:
  """`models.abstract_variables(model)`, traced once per model in `programs` (tracing the
  model is most of what loading a tiny run costs)."""
  from vot_jax.models import abstract_variables

  programs = ProgramCache() if programs is None else programs
  return programs.get(("variable_shapes", model_key(model)), lambda: abstract_variables(model))


def load_trained(workdir: str | os.PathLike, mesh: jax.sharding.Mesh | None = None,
                 programs: ProgramCache | None = None) -> tuple[Any, Any, dict[str, Any]]:
  """(model, variables, config) of a finished training run, variables replicated on `mesh`."""
  run = RunDir(workdir)
  config = run.read_config()
  if not run.variables_dir.is_dir():
    raise FileNotFoundError(f"{run.variables_dir.absolute()}: no final variables; the run in "
                            f"{workdir} has not finished training")
  mesh = parallel.make_mesh() if mesh is None else mesh
  model = model_from_config(config)
  sharding = parallel.replicated(mesh)
  target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
                        variable_shapes(model, programs))
  return model, checkpoint.restore_variables(run.variables_dir, target), config


def frame_stride(config: dict[str, Any]) -> int:
  """The frame stride a run was trained at, so it is evaluated on the same frames (runs
  saved before the setting existed used the paper's)."""
  return int(config.get("frame_stride", config_lib.FRAME_STRIDE))


def train_label_mean(run: RunDir, config: dict[str, Any], image_size: int) -> np.ndarray:
  """The run's training mean label grid: saved by training, else (e.g. imported weights)
  computed from its config's subset and training-example count, then saved."""
  grid = run.read_label_mean()
  if grid is None:
    grid = data.label_mean(config["subset"], image_size=image_size,
                           data_dir=config["data_dir"], frame_stride=frame_stride(config),
                           max_examples=config.get("max_train_examples"))
    if jax.process_index() == 0:
      run.write_label_mean(grid)
  return grid


def evaluate_workdir(workdir: str, subset: str, *, data_dir: str, manual_dir: str | None = None,
                     batch_size: int | None = None, workers: int = 0,
                     progress: bool = False) -> dict[str, Any]:
  """The evaluate command: a finished run on `subset`'s test split; writes
  eval/<subset>.{json,npz}. With `manual_dir`, builds the data it reads that is missing
  first: the test subset, and the training subset where the run saved no training label
  mean (imported weights)."""
  mesh = parallel.make_mesh()
  model, variables, config = load_trained(workdir, mesh)
  run = RunDir(workdir)
  records = {"image_size": model.image_size, "data_dir": data_dir,
             "frame_stride": frame_stride(config)}
  if manual_dir is not None:
    needed = [subset] if run.read_label_mean() is not None else [subset, config["subset"]]
    for name in dict.fromkeys(needed):
      data.build_if_missing(name, manual_dir=manual_dir, **records)
  batch = batch_size or eval_batch_size(config["batch_size"], mesh)
  source = data.open_split(subset, "test", **records)
  train_mean = train_label_mean(run, {**config, "data_dir": data_dir}, model.image_size)
  result = evaluate(model, variables, source, batch, mesh, train_mean=train_mean,
                    workers=workers, progress=progress)
  return save_evaluation(result, run, subset, trained_on=config["subset"],
                         variant=config["variant"], preset=config["preset"])


def eval_batch_size(train_batch: int, mesh: jax.sharding.Mesh) -> int:
  """The training batch size rounded up to a multiple of the device count."""
  n = mesh.devices.size
  return -(-train_batch // n) * n


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m vot_jax.evaluate",
      description="PE of a trained run (its workdir) on one sub-dataset's test split. Prints "
      "a JSON line with pe and writes WORKDIR/eval/SUBSET.json and .npz (pred, label, id).")
  parser.add_argument("--workdir", required=True, help="a finished `python -m vot_jax.train` run")
  parser.add_argument("--subset", required=True, help="test split of this sub-dataset")
  parser.add_argument("--batch-size", type=int, default=None,
                      help="global eval batch (default: the training batch, rounded up to a "
                      "multiple of the device count)")
  config_lib.add_flags(parser, ("data_dir", "manual_dir", "workers"))  # as training has them
  args = parser.parse_args(argv)
  quiet_tfds_notices()
  parallel.initialize_distributed()
  try:
    summary = evaluate_workdir(args.workdir, args.subset, data_dir=args.data_dir,
                               manual_dir=args.manual_dir, batch_size=args.batch_size,
                               workers=args.workers, progress=True)
  except (FileNotFoundError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if jax.process_index() == 0:
    print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
