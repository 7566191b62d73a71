"""Devices: one mesh over every device (axis "data"), shardings, multi-host start, and the
host allocator of a training process.

The same code runs on one CPU device, on eight forced CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=8`), on eight GPUs and on
several hosts: the batch is split along "data", everything else is replicated.
"""

from __future__ import annotations

import ctypes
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


# glibc mallopt(3) parameters.
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8


def keep_freed_host_memory() -> bool:
  """Makes glibc's malloc keep freed memory for reuse instead of handing it back to the OS.

  XLA:CPU allocates each execution's temporary buffer afresh (5.3 GB for one 25-frame video
  through VOT-Swin-T's training step, 13 GB through VOT-MaxViT's). By default glibc serves
  every allocation over 32 MB with mmap and returns it with munmap, so each step page-faults
  the whole buffer again (Swin-T: 1.3 million faults, 2-5 s of kernel time in an 8-11 s step;
  MaxViT: 3.4 million, 14-30 s in 29-38 s; bench/RESULTS.md). Here every thread allocates from
  the one main heap (a thread's own arena would still map anything over 64 MB), never by
  mmap, and the heap is never trimmed, so each step reuses the last step's pages. The process
  keeps its peak host memory until it exits, as a GPU allocator keeps its pool.

  Call before JAX starts its CPU backend: threads take their arena at their first allocation.
  Returns False where the C library has no mallopt (not glibc); nothing changes there.
  """
  try:
    mallopt = ctypes.CDLL(None).mallopt
  except AttributeError:
    return False
  mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
  settings = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1))
  return all(mallopt(param, value) == 1 for param, value in settings)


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
