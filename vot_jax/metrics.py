"""Training metrics: metrics.jsonl (one JSON line per logged step) and TensorBoard.

TensorBoard event files come from tensorboardX (no TensorFlow needed). A run
that resumes first drops the metric lines past its checkpoint, so after any
number of kills metrics.jsonl holds each step once.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

# Not scalars worth a TensorBoard chart.
_NOT_CHARTED = ("step", "wall_time")


def truncate(path: str | os.PathLike, last_step: int) -> None:
  """Drops metric lines after `last_step` (written by a run that was killed later)."""
  path = Path(path)
  if not path.exists():
    return
  keep = []
  for line in path.read_text().splitlines(keepends=True):
    if not line.strip():
      continue
    try:
      if json.loads(line)["step"] <= last_step:
        keep.append(line)
    except (json.JSONDecodeError, KeyError):
      break  # a line cut short by a kill: everything after it is gone too
  tmp = path.with_name(f"{path.name}.tmp")
  tmp.write_text("".join(keep))
  os.replace(tmp, path)


class MetricWriter:
  """Appends metric records to metrics.jsonl and scalars to TensorBoard.

  Disabled (every call a no-op) on processes other than the first, so callers
  need not ask which process they are."""

  def __init__(self, jsonl: str | os.PathLike, tensorboard_dir: str | os.PathLike, *,
               resume_step: int, enabled: bool = True):
    self._jsonl = Path(jsonl)
    self._tb = None
    if enabled:
      from tensorboardX import SummaryWriter

      truncate(self._jsonl, resume_step)
      self._tb = SummaryWriter(os.fspath(tensorboard_dir), flush_secs=10)

  def write(self, step: int, values: Mapping[str, float], *, jsonl: bool = True) -> None:
    """One record at `step`: a metrics.jsonl line (unless `jsonl` is False) and a
    TensorBoard scalar per value."""
    if self._tb is None:
      return
    if jsonl:
      with open(self._jsonl, "a") as f:
        f.write(json.dumps({"step": step, **values}) + "\n")
    for tag, value in values.items():
      if tag not in _NOT_CHARTED:
        self._tb.add_scalar(tag, value, step)

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
      self._tb = None
