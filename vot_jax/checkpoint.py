"""Orbax checkpoints of a training state and its input position, and the final variables.

A checkpoint holds two items: "state" (the TrainState, restored onto whatever
mesh the target describes, so a run may resume on another device count) and
"data" (the `data.DataState` at that step, as JSON). Saves are synchronous and
atomic (a tmp dir renamed into place); a save cut short by a kill leaves a tmp
dir that the next manager removes.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from vot_jax import data, parallel


def manager(directory: str | os.PathLike, keep: int) -> ocp.CheckpointManager:
  """Keeps the latest `keep` checkpoints (items "state" and "data") in `directory`."""
  options = ocp.CheckpointManagerOptions(
      preservation_policy=ocp.checkpoint_managers.LatestN(keep),
      enable_async_checkpointing=False,
      cleanup_tmp_directories=True)
  return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                               item_names=("state", "data"))


def save(mgr: ocp.CheckpointManager, state: Any, data_state: data.DataState) -> None:
  """Saves `state` and the input position at the state's step."""
  step = int(parallel.to_host(state.step))
  mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                         data=ocp.args.JsonSave(data_state.to_json())),
           force=True)


def restore(mgr: ocp.CheckpointManager, step: int, target: Any) -> tuple[Any, data.DataState]:
  """The state at `step`, laid out as `target` says (any device count), and its input position."""
  restored = mgr.restore(step, args=ocp.args.Composite(
      state=ocp.args.StandardRestore(target), data=ocp.args.JsonRestore()))
  return restored["state"], data.DataState.from_json(restored["data"])


def save_variables(path: str | os.PathLike, variables: Any) -> None:
  with ocp.StandardCheckpointer() as ckpt:
    ckpt.save(os.path.abspath(path), variables, force=True)


def restore_variables(path: str | os.PathLike, target: Any) -> Any:
  """Variables saved by `save_variables`, laid out as `target` (ShapeDtypeStructs) says."""
  with ocp.StandardCheckpointer() as ckpt:
    return ckpt.restore(os.path.abspath(path), target)


def params_sha256(tree: Any) -> str:
  """sha256 over every leaf's path, dtype, shape and bytes, in sorted path order."""
  h = hashlib.sha256()
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  for path, leaf in sorted(leaves, key=lambda kv: jax.tree_util.keystr(kv[0])):
    x = np.ascontiguousarray(parallel.to_host(leaf) if isinstance(leaf, jax.Array) else leaf)
    h.update(f"{jax.tree_util.keystr(path)}:{x.dtype}:{x.shape};".encode())
    h.update(x.tobytes())
  return h.hexdigest()
