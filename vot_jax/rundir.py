"""The run directory: what `python -m vot_jax.train` leaves in its workdir.

    config.json      {"identity": ..., "config": ...}: the TrainConfig, paths relative
    metrics.jsonl    one line per logged step
    tensorboard/     event files
    checkpoints/     orbax checkpoints of the state and the input position
    variables/       the final model variables (orbax)
    train_label_mean.npy  (12, 16) mean label grid of the training examples used
    result.json      the finished run: steps, test PE and baselines, fingerprints
    eval/<subset>.json, eval/<subset>.npz   evaluations (summary; pred, label, id, error)

This module is the only one that knows these names and opens these files
(the orbax contents aside, see `vot_jax.checkpoint`). Paths stored inside
(`init_from`) are relative to the run directory, so a tree of runs (a sweep)
can be moved as a whole; `workdir` itself is never stored. Old files that say
`model` for `variant` still read.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from vot_jax import fsutil
from vot_jax.config import TrainConfig

_REQUIRED = ("variant", "preset", "precision", "subset", "batch_size")
_RELATIVE = ("init_from",)  # stored relative to the run directory


class WorkdirMismatchError(ValueError):
  """The workdir holds a run with another configuration."""


class RunDir:
  """The files of one run directory; every method is a path or one file's read or write."""

  def __init__(self, path: str | os.PathLike):
    self.path = Path(path)

  def __repr__(self) -> str:
    return f"RunDir({str(self.path)!r})"

  @property
  def config_file(self) -> Path:
    return self.path / "config.json"

  @property
  def result_file(self) -> Path:
    return self.path / "result.json"

  @property
  def metrics_file(self) -> Path:
    return self.path / "metrics.jsonl"

  @property
  def tensorboard_dir(self) -> Path:
    return self.path / "tensorboard"

  @property
  def checkpoints_dir(self) -> Path:
    return self.path / "checkpoints"

  @property
  def variables_dir(self) -> Path:
    return self.path / "variables"

  @property
  def label_mean_file(self) -> Path:
    return self.path / "train_label_mean.npy"

  def eval_file(self, subset: str, suffix: str = ".json") -> Path:
    return self.path / "eval" / f"{subset}{suffix}"

  # config.json ------------------------------------------------------------

  def _stored(self, values: dict[str, Any]) -> dict[str, Any]:
    """`values` as config.json holds them: paths relative, `variant` not `model`."""
    out = {("variant" if k == "model" else k): v for k, v in values.items() if k != "workdir"}
    for key in _RELATIVE:
      if out.get(key) is not None and os.path.isabs(out[key]):
        out[key] = os.path.relpath(out[key], self.path.absolute())
    return out

  def _read_saved(self) -> dict[str, Any] | None:
    try:
      saved = fsutil.read_json(self.config_file)
    except ValueError as e:
      raise WorkdirMismatchError(f"{e}; use --overwrite") from None
    if saved is not None and not isinstance(saved, dict):
      raise WorkdirMismatchError(f"{self.config_file}: not a training config; use --overwrite")
    return saved

  def check_identity(self, config: TrainConfig) -> None:
    """Raises WorkdirMismatchError unless config.json (if any) holds this run."""
    saved = self._read_saved()
    if saved is None:
      return
    ours = self._stored(config.identity())
    theirs = self._stored(saved.get("identity", {}))
    diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
    if diff:
      details = "; ".join(f"{k}: workdir has {theirs.get(k)!r}, this run {ours.get(k)!r}"
                          for k in diff)
      raise WorkdirMismatchError(
          f"{self.path} holds another run ({details}); use another --workdir, or "
          "--overwrite to delete it and start again")

  def holds_a_run(self) -> bool:
    """config.json exists (even if unreadable: --overwrite replaces it)."""
    return self.config_file.exists()

  def write_config(self, config: TrainConfig, **extra: Any) -> None:
    """config.json for `config`; `extra` keys (e.g. where imported weights came from)
    are stored beside "identity" and "config"."""
    fsutil.atomic_write_json(self.config_file,
                             {**extra, "identity": self._stored(config.identity()),
                              "config": self._stored(dataclasses.asdict(config))})

  def read_config(self) -> dict[str, Any]:
    """The saved TrainConfig fields, paths resolved and `workdir` this directory.
    FileNotFoundError when there is none, ValueError when it is not one."""
    saved = fsutil.read_json(self.config_file)
    if saved is None:
      raise FileNotFoundError(
          f"{self.config_file}: no such file; is {self.path} a training workdir?")
    raw = saved.get("config") if isinstance(saved, dict) else None
    config = self._stored(raw) if isinstance(raw, dict) else {}
    missing = [k for k in _REQUIRED if k not in config]
    if missing:
      raise ValueError(f"{self.config_file}: not a vot_jax.train config "
                       f"(missing {', '.join(missing)})")
    for key in _RELATIVE:
      if config.get(key) is not None:
        config[key] = os.path.normpath(self.path / config[key])
    return {**config, "workdir": str(self.path)}

  # the training split's mean label: the constant every PE is compared with --

  def write_label_mean(self, grid: np.ndarray) -> None:
    self.path.mkdir(parents=True, exist_ok=True)
    tmp = self.label_mean_file.with_name(f".{self.label_mean_file.stem}.{os.getpid()}.tmp.npy")
    np.save(tmp, np.asarray(grid, np.float32))
    os.replace(tmp, self.label_mean_file)

  def read_label_mean(self) -> np.ndarray | None:
    try:
      return np.load(self.label_mean_file, allow_pickle=False)
    except FileNotFoundError:
      return None

  def read_curve(self) -> list[tuple[int, float, float]]:
    """The learning curve in metrics.jsonl: [(step, test PE, PE of the train-mean
    constant)], one point per step (the last line of a step rewritten by a resume wins)."""
    if not self.metrics_file.exists():
      return []
    points = {}
    for line in self.metrics_file.read_text().splitlines():
      try:
        record = json.loads(line)
      except json.JSONDecodeError:
        break  # a line cut short by a kill ends the file's valid part
      if "test/pe" in record:
        points[int(record["step"])] = (float(record["test/pe"]),
                                       float(record["test/pe_train_mean"]))
    return [(step, *points[step]) for step in sorted(points)]

  # results ----------------------------------------------------------------

  def read_result(self) -> dict[str, Any] | None:
    """result.json, or None before the run finished (or when a kill cut it short)."""
    try:
      return fsutil.read_json(self.result_file)
    except ValueError:
      return None

  def write_result(self, result: dict[str, Any]) -> None:
    fsutil.atomic_write_json(self.result_file, result)

  def finished(self) -> bool:
    return self.result_file.exists() and self.variables_dir.is_dir()

  def read_eval(self, subset: str) -> dict[str, Any] | None:
    return fsutil.read_json(self.eval_file(subset))

  def write_eval(self, subset: str, summary: dict[str, Any],
                 arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """eval/<subset>.npz (the arrays), then eval/<subset>.json (the summary): the
    json, written last and atomically, says the evaluation is complete."""
    npz = self.eval_file(subset, ".npz")
    npz.parent.mkdir(parents=True, exist_ok=True)
    tmp = npz.with_name(f".{npz.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, npz)
    fsutil.atomic_write_json(self.eval_file(subset), summary)
    return summary

  def load_eval_arrays(self, subset: str) -> dict[str, np.ndarray]:
    with np.load(self.eval_file(subset, ".npz"), allow_pickle=False) as f:
      return dict(f)
