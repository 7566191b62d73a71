"""Devices: one mesh over every device (axis "data"), shardings, multi-host start.

The same code runs on one CPU device, on eight forced CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=8`), on eight GPUs and on
several hosts: the batch is split along "data", everything else is replicated.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def multi_process_env(environ: Mapping[str, str] | None = None) -> str | None:
  """Names the launcher that started several processes of this job, or None.

  Recognised: SLURM (`srun` with more than one task), Open MPI (`mpirun`), and
  an explicit `JAX_COORDINATOR_ADDRESS` with `JAX_NUM_PROCESSES` and
  `JAX_PROCESS_ID` (any launcher, or several processes on one machine).
  """
  env = os.environ if environ is None else environ
  if "JAX_COORDINATOR_ADDRESS" in env:
    return "explicit"
  if "SLURM_STEP_NODELIST" in env and int(env.get("SLURM_NTASKS", "1")) > 1:
    return "slurm"
  if "OMPI_MCA_orte_hnp_uri" in env and int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
    return "ompi"
  return None


def initialize_distributed() -> bool:
  """Starts `jax.distributed` when launched as one of several processes.

  Call before anything touches a device. Returns True when it initialised.
  """
  launcher = multi_process_env()
  if launcher is None or jax.distributed.is_initialized():
    return False
  if launcher == "explicit":
    missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if k not in os.environ]
    if missing:
      raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {', '.join(missing)} is not")
    jax.distributed.initialize(
        coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
        num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
        process_id=int(os.environ["JAX_PROCESS_ID"]))
  else:
    jax.distributed.initialize()  # jax reads the SLURM / Open MPI variables itself
  return True


def make_mesh(devices: list[jax.Device] | None = None) -> Mesh:
  """A one-axis mesh ("data") over all devices of all processes."""
  devices = jax.devices() if devices is None else devices
  return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis split over "data", the rest whole."""
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
  """A full copy on every device."""
  return NamedSharding(mesh, PartitionSpec())


def local_batch_size(global_batch_size: int, mesh: Mesh) -> int:
  """This process's share of a global batch; raises if it does not split evenly."""
  devices = mesh.devices.size
  if global_batch_size % devices:
    raise ValueError(
        f"batch size {global_batch_size} does not split over {devices} devices; "
        f"use a multiple of {devices}")
  return global_batch_size // jax.process_count()


def to_global(local_batch: Any, mesh: Mesh) -> Any:
  """Assembles each process's part of a batch (a pytree of arrays) into global arrays."""
  sharding = batch_sharding(mesh)
  return jax.tree.map(
      lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), local_batch)


def to_host(x: jax.Array | np.ndarray) -> np.ndarray:
  """The whole value of a (possibly multi-host) array, on every process."""
  if not isinstance(x, jax.Array):
    return np.asarray(x)
  if x.is_fully_addressable:
    return np.asarray(jax.device_get(x))
  if x.is_fully_replicated:
    return np.asarray(x.addressable_data(0))
  return np.asarray(multihost_utils.process_allgather(x, tiled=True))
