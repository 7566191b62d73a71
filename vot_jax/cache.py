"""The training split decoded once and kept in memory: on the devices, or on the host.

`--cache device`: the first n training examples (record order) are decoded once, in
parallel, into uint8 videos and float32 labels that stay in device memory, sharded over
the mesh's "data" axis: device d holds rows [d * R, (d + 1) * R), R = ceil(n / D).
Each step's global batch is taken on the devices by one small program (`_take`):

  - the epoch's order, `data.epoch_permutation(n, seed, epoch)`, is uploaded once per
    epoch (n int32, replicated), so a step's host work is one scalar (the batch index);
  - every device gathers the batch's rows it holds (zeros for the others) and a
    reduce-scatter over "data" (`psum_scatter`) leaves on device d exactly its share of
    the batch, the rows `parallel.batch_sharding` puts there. Exactly one device holds
    each row, so the sums add zeros: the values are bit-identical to the streamed batch.

Why this and not a per-epoch permutation of the resident split: permuting moves the
whole split once per epoch and needs a second resident copy (2x the device memory),
while the per-step exchange moves only batch-sized buffers (B rows per device, about
120 MB for 32 paper-size videos) and needs nothing beside the resident rows. No program
ever gathers the split onto one device. A step's exchange is the same size as the batch
itself, small beside the step's compute (a 4-video paper step is ~3.5 TFLOP).

Before anything is decoded, `check_fits` compares the bytes each device must hold (its
rows, plus the compiled train step's own memory from `memory_analysis()`) with the free
memory of the device, and refuses with both numbers.

`--cache host`: the same split decoded once into this process's memory (every row: a
process reads its slice of every global batch, which may be any row); each step gathers
its rows there and copies them to the devices, as streaming does, but without decoding.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tfds_cloudgripper.progress import Progress
from vot_jax import data, parallel

FIELDS = ("video", "label")


class CacheDoesNotFitError(ValueError):
  """The training split would not fit beside the train step in device or host memory."""


def _mib(n: float) -> str:
  mib = n / 2**20
  return f"{mib:,.0f} MiB" if mib >= 10 else f"{mib:.2g} MiB"  # a small split is not "0 MiB"


def check_fits(*, cache_bytes: int, step_bytes: int, free_bytes: int, where: str,
               devices: int) -> None:
  """Raises CacheDoesNotFitError unless `cache_bytes + step_bytes <= free_bytes`."""
  if cache_bytes + step_bytes <= free_bytes:
    return
  raise CacheDoesNotFitError(
      f"--cache {where}: the training split needs {_mib(cache_bytes)} per {where} "
      f"({cache_bytes:,} bytes) beside the {_mib(step_bytes)} ({step_bytes:,} bytes) the "
      f"compiled train step needs, but only {_mib(free_bytes)} ({free_bytes:,} bytes) is free; "
      f"use --cache none (streaming), fewer examples, or more devices ({devices} now)")


def step_bytes(compiled: Any) -> int:
  """Device bytes the compiled step needs while it runs: its arguments, outputs (less
  those donated in place) and temporaries, from XLA's memory analysis."""
  m = compiled.memory_analysis()
  return int(m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes
             + m.temp_size_in_bytes)


def free_host_bytes() -> int:
  """MemAvailable of this host (Linux), the memory a new allocation can take."""
  with open("/proc/meminfo") as f:
    for line in f:
      if line.startswith("MemAvailable:"):
        return int(line.split()[1]) * 1024
  raise OSError("/proc/meminfo has no MemAvailable")


def free_device_bytes(mesh: Mesh) -> int:
  """The least free memory of this process's devices of `mesh`. CPU devices report no
  memory statistics and share the host's memory: its MemAvailable split among them."""
  devices = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
  free = []
  for d in devices:
    stats = d.memory_stats()
    if not stats or "bytes_limit" not in stats:
      return free_host_bytes() // len(devices)
    free.append(int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)))
  return min(free)


def example_shapes(source: Any) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
  """Shape and dtype of each model field of one example (the first)."""
  ex = data.model_fields(source[0])
  return {k: (ex[k].shape, ex[k].dtype) for k in FIELDS}


def row_bytes(shapes: dict[str, tuple[tuple[int, ...], np.dtype]]) -> int:
  return int(sum(np.prod(shape) * np.dtype(dtype).itemsize for shape, dtype in shapes.values()))


def rows_per_device(num_examples: int, devices: int) -> int:
  return -(-num_examples // devices)


def decode_rows(source: Any, rows: range, out: dict[str, np.ndarray], workers: int,
                progress: Progress) -> None:
  """Decodes examples `rows` of `source` into `out[k][i - rows.start]`, in parallel
  threads (JPEG decoding releases the GIL)."""

  def one(i: int) -> None:
    ex = data.model_fields(source[i])
    for k in FIELDS:
      out[k][i - rows.start] = ex[k]

  threads = workers or os.cpu_count() or 1
  with concurrent.futures.ThreadPoolExecutor(threads) as pool:
    for _ in pool.map(one, rows):
      progress.update(1)


class DeviceCache:
  """The first `num_examples` examples of a split, resident in the devices of `mesh`."""

  def __init__(self, source: Any, num_examples: int, mesh: Mesh, *, workers: int = 0,
               progress: bool = True):
    self.mesh, self.num_examples = mesh, num_examples
    devices = mesh.devices.size
    self.rows = rows_per_device(num_examples, devices)
    shapes = example_shapes(source)
    sharding = parallel.batch_sharding(mesh)
    shards: dict[str, list[jax.Array]] = {k: [] for k in FIELDS}
    total = devices * self.rows
    mine = {device: range(*index[0].indices(total))
            for device, index in sharding.addressable_devices_indices_map((total,)).items()}
    mine = {device: range(min(r.start, num_examples), min(r.stop, num_examples))
            for device, r in mine.items()}
    with Progress(sum(map(len, mine.values())), desc="cache", unit="video",
                  enabled=progress) as bar:
      # One device's rows at a time: the host holds one shard, never the whole split.
      for device, rows in mine.items():
        host = {k: np.zeros((self.rows, *shape), dtype) for k, (shape, dtype) in shapes.items()}
        decode_rows(source, rows, host, workers, bar)
        for k in FIELDS:
          shards[k].append(jax.device_put(host[k], device))
        jax.block_until_ready([shards[k][-1] for k in FIELDS])
    self.arrays = {k: jax.make_array_from_single_device_arrays(
        (devices * self.rows, *shapes[k][0]), sharding, shards[k]) for k in FIELDS}
    self._take = _take_program(mesh, self.rows)

  def batches(self, *, global_batch: int, epochs: int, seed: int,
              start: data.DataState) -> Iterator[dict[str, jax.Array]]:
    """The global batches of `data.train_batches`, from `start` to the last epoch's end."""
    steps = data.steps_per_epoch(self.num_examples, global_batch)
    replicated = parallel.replicated(self.mesh)
    for epoch in range(start.epoch, epochs):
      order = jax.device_put(
          data.epoch_permutation(self.num_examples, seed, epoch).astype(np.int32), replicated)
      for b in range(start.batch if epoch == start.epoch else 0, steps):
        yield self._take(self.arrays, order, np.int32(b * global_batch), global_batch)


def _take_program(mesh: Mesh, rows: int) -> Callable:
  """(arrays, order, first, size) -> the batch order[first : first + size] of `arrays`,
  laid out as `parallel.batch_sharding` (see the module docstring)."""
  axis = parallel.DATA_AXIS

  def local(arrays, order, first, *, size):
    me = jax.lax.axis_index(axis)
    index = jax.lax.dynamic_slice(order, (first,), (size,))
    mine = index // rows == me
    local_index = jnp.where(mine, index % rows, 0)

    def take(x):
      picked = x[local_index]
      picked = jnp.where(mine.reshape(-1, *([1] * (x.ndim - 1))), picked, jnp.zeros_like(picked))
      return jax.lax.psum_scatter(picked, axis, scatter_dimension=0, tiled=True)

    return jax.tree.map(take, arrays)

  def program(arrays, order, first, size):
    spec = PartitionSpec(axis)
    fn = jax.shard_map(lambda a, o, f: local(a, o, f, size=size), mesh=mesh,
                       in_specs=(spec, PartitionSpec(), PartitionSpec()), out_specs=spec)
    return fn(arrays, order, first)

  return jax.jit(program, static_argnums=3,
                 out_shardings=NamedSharding(mesh, PartitionSpec(axis)))


class HostCache:
  """The first `num_examples` examples of a split, decoded once into this process's memory."""

  def __init__(self, source: Any, num_examples: int, *, workers: int = 0, progress: bool = True):
    self.num_examples = num_examples
    shapes = example_shapes(source)
    self.arrays = {k: np.zeros((num_examples, *shape), dtype) for k, (shape, dtype) in shapes.items()}
    with Progress(num_examples, desc="cache", unit="video", enabled=progress) as bar:
      decode_rows(source, range(num_examples), self.arrays, workers, bar)

  def batches(self, *, global_batch: int, epochs: int, seed: int, start: data.DataState,
              mesh: Mesh) -> Iterator[dict[str, jax.Array]]:
    """The global batches of `data.train_batches`, from `start` to the last epoch's end."""
    steps = data.steps_per_epoch(self.num_examples, global_batch)
    for epoch in range(start.epoch, epochs):
      order = data.epoch_permutation(self.num_examples, seed, epoch)
      for b in range(start.batch if epoch == start.epoch else 0, steps):
        rows = data.process_slice(order[b * global_batch:(b + 1) * global_batch],
                                  global_batch, jax.process_index(), jax.process_count())
        yield parallel.to_global({k: v[rows[0]] for k, v in self.arrays.items()}, mesh)
