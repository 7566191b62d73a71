"""Jitted programs shared by the runs of one process.

A sweep trains and evaluates dozens of cells of the same model in one process.
`jax.jit` caches traces per function object, so a run that builds its step
afresh traces, lowers and loads it again (about 10 s a cell for the tiny
preset on 2 CPU cores, more than the training itself). A `ProgramCache`
handed from run to run keeps each jitted function, keyed by what it depends on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Hashable
from typing import Any


def model_key(model: Any) -> tuple:
  """A model's fields: what its programs depend on. Linen modules compare by
  their fields but hash by identity, so they cannot be keys themselves."""
  return (type(model).__name__,) + tuple(
      (f.name, getattr(model, f.name)) for f in dataclasses.fields(model)
      if f.name not in ("parent", "name"))


class ProgramCache:
  """`get(key, make)`: the program made for `key`, made once."""

  def __init__(self) -> None:
    self._programs: dict[Hashable, Any] = {}

  def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
    if key not in self._programs:
      self._programs[key] = make()
    return self._programs[key]

  def __len__(self) -> int:
    return len(self._programs)
