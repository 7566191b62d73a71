"""What a sweep's cells compute: each train cell's TrainConfig, and the identities of
train and eval cells.

A cell's identity is everything that changes what it computes: the training
settings that `TrainConfig.identity` names, the epochs (a finished cell of another
length is another result), the recordings (simulator settings, or real), what the
code derives for the cell (the model's hyperparameters, the prepared records'
name, which carries the builder's settings), and, for a fine-tune, the identity of
the cell it starts from. Paths, worker counts and checkpoint intervals are not in
it, so a moved workdir or a changed `workers` reuses every cell. The sweep stores
an identity beside each cell and in each evaluation record, and reuses only what
matches. Pure: the derived facts come in through `Derived`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping
from typing import Any

from vot_jax.config import TrainConfig
from vot_jax.spec import Plan, Spec, TrainCell

# (variant, subset) -> what the code derives for a cell of that variant on that subset:
# {"model": ..., "records": ...}, JSON-serialisable.
Derived = Callable[[str, str], Mapping[str, Any]]


def train_config(spec: Spec, cell: TrainCell, *, workdir: str, data_dir: str,
                 manual_dir: str | None, init_from: str | None) -> TrainConfig:
  """The TrainConfig that trains `cell` in `workdir`."""
  return TrainConfig(**{
      **spec.training, "workdir": workdir, "variant": cell.variant, "preset": spec.preset,
      "subset": cell.subset, "data_dir": data_dir, "manual_dir": manual_dir,
      "epochs": cell.epochs, "lr": cell.lr, "max_train_examples": cell.max_train_examples,
      "init_from": init_from})


def data_identity(spec: Spec) -> dict[str, Any]:
  """The recordings: real, or the simulator's settings that change a recording (each
  recording is seeded by subset and index, so neither the worker count nor the other
  simulated subsets change it)."""
  if spec.data.simulate is None:
    return {"recordings": "real"}
  sim = dataclasses.asdict(spec.data.simulate)
  return {"recordings": "simulated",
          **{k: v for k, v in sim.items() if k not in ("workers", "subsets")}}


def key(identity: Mapping[str, Any]) -> str:
  """A short fingerprint of an identity."""
  text = json.dumps(identity, sort_keys=True, default=str)
  return hashlib.sha256(text.encode()).hexdigest()[:16]


def train_identities(spec: Spec, plan: Plan, derived: Derived) -> dict[str, dict[str, Any]]:
  """Train cell id -> identity, for every cell of `plan` (sources come first in it)."""
  identities: dict[str, dict[str, Any]] = {}
  for cell in plan.train:
    config = train_config(spec, cell, workdir="-", data_dir="-", manual_dir=None, init_from=None)
    identity = {k: v for k, v in config.identity().items() if k != "init_from"}
    identity["epochs"] = cell.epochs
    identity["data"] = data_identity(spec)
    identity.update(derived(cell.variant, cell.subset))
    # The source's key, not its path: a retrained source makes its fine-tunes stale.
    identity["source"] = key(identities[cell.source]) if cell.source else None
    identities[cell.id] = json.loads(json.dumps(identity, default=str))  # as stored
  return identities


def eval_identity(train_key: str, variant: str, test: str, derived: Derived) -> dict[str, Any]:
  """An evaluation: the trained cell's key and the test split's records."""
  return {"train": train_key, "test": test, "records": derived(variant, test)["records"]}


def differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
  """'lr: 0.001 -> 0.002; epochs: 1 -> 2', for the message saying why a cell is redone."""
  changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
  return "; ".join("source: the cell it is fine-tuned from changed" if k == "source"
                   else f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed)
