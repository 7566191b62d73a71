"""Training: one VOT model on one sub-dataset, resumable, on any number of devices.

    python -m vot_jax.train --model swin --preset tiny --subset ball_single \\
        --manual-dir RAW --data-dir D --workdir W --epochs 2 --batch-size 4

The step is one `jax.jit` over a mesh of every device (axis "data"): the batch
split, the state replicated and donated. Checkpoints (orbax) hold the state and
the input position; rerunning the same command resumes where the last one
stopped and ends with the same parameters as an uninterrupted run.

The workdir holds config.json, metrics.jsonl, TensorBoard event files,
checkpoints/, variables/ (the final model variables), eval/ and result.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shutil
import socket
import struct
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from vot_jax import data, evaluate, fsutil, parallel
from vot_jax.programs import ProgramCache, model_key

# The paper's learning rates (Adam, constant): Sec. IV and the reference code.
# One per model variant (vot_jax.models.VARIANTS); maxvit2_ref is MaxViT-2 as the paper ran it.
DEFAULT_LR = {"maxvit": 1e-4, "maxvit2": 1e-4, "maxvit2_ref": 1e-4, "swin": 1e-5}
MODELS = tuple(DEFAULT_LR)
PRESETS = ("paper", "tiny")
PRECISIONS = ("float32", "bfloat16")
SCHEDULES = ("constant", "cosine")

# Fields that do not change what is trained: they may differ when a run resumes.
_OPERATIONAL = ("workdir", "data_dir", "manual_dir", "epochs", "checkpoint_every", "keep",
                "overwrite", "workers", "log_every", "eval_batch_size", "progress")


class NonFiniteLossError(RuntimeError):
  """The loss became NaN or inf; the run stopped before saving anything from then on."""


class WorkdirMismatchError(ValueError):
  """The workdir holds a run with another configuration."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Everything that defines a training run (validated on construction)."""

  workdir: str
  model: str = "maxvit"
  preset: str = "paper"
  subset: str = "ball_single"
  data_dir: str = dataclasses.field(default_factory=data.default_data_dir)
  manual_dir: str | None = None
  epochs: int = 100
  batch_size: int = 4  # global, over all devices and processes
  seed: int = 0
  lr: float | None = None  # None: DEFAULT_LR[model]
  schedule: str = "constant"
  warmup_steps: int = 0
  weight_decay: float = 0.0  # > 0: AdamW (decoupled)
  grad_clip: float | None = None  # global-norm clipping
  precision: str = "float32"  # compute dtype; parameters stay float32
  max_train_examples: int | None = None
  init_from: str | None = None  # another run's workdir: start from its final variables
  checkpoint_every: int = 500
  keep: int = 3
  overwrite: bool = False
  workers: int = 0
  log_every: int = 10
  eval_batch_size: int | None = None
  progress: bool = True

  def __post_init__(self):
    from tfds_cloudgripper.subsets import get_subset

    def need(ok: bool, msg: str) -> None:
      if not ok:
        raise ValueError(f"TrainConfig: {msg}")

    need(bool(self.workdir), "workdir is required")
    need(self.model in MODELS, f"model must be one of {MODELS}, got {self.model!r}")
    need(self.preset in PRESETS, f"preset must be one of {PRESETS}, got {self.preset!r}")
    get_subset(self.subset)
    need(self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}")
    need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
    need(0 <= self.seed < 2**31, f"seed must be in [0, 2**31), got {self.seed}")
    need(self.lr is None or self.lr > 0, f"lr must be > 0, got {self.lr}")
    need(self.schedule in SCHEDULES, f"schedule must be one of {SCHEDULES}")
    need(self.warmup_steps >= 0, "warmup_steps must be >= 0")
    need(self.weight_decay >= 0, "weight_decay must be >= 0")
    need(self.grad_clip is None or self.grad_clip > 0, "grad_clip must be > 0")
    need(self.precision in PRECISIONS, f"precision must be one of {PRECISIONS}")
    need(self.max_train_examples is None or self.max_train_examples >= 1,
         "max_train_examples must be >= 1")
    need(self.checkpoint_every >= 1, "checkpoint_every must be >= 1")
    need(self.keep >= 1, "keep must be >= 1")
    need(self.workers >= 0, "workers must be >= 0")
    need(self.log_every >= 1, "log_every must be >= 1")

  @property
  def learning_rate(self) -> float:
    return DEFAULT_LR[self.model] if self.lr is None else self.lr

  def identity(self) -> dict[str, Any]:
    """The fields a resumed run must share with the one that made the workdir."""
    d = {k: v for k, v in dataclasses.asdict(self).items() if k not in _OPERATIONAL}
    d["lr"] = self.learning_rate
    if self.schedule != "constant":  # the schedule's length depends on it
      d["epochs"] = self.epochs
    return d


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  model_state: Any  # other variable collections, e.g. {"batch_stats": ...}; {} for Swin
  opt_state: Any
  rng: jax.Array  # raw uint32 key: dropout keys are folded from it and the step

  def variables(self) -> dict[str, Any]:
    return {"params": self.params, **self.model_state}


def learning_rate_schedule(config: TrainConfig, total_steps: int) -> float | optax.Schedule:
  """The configured learning rate: a number when constant, else a function of the step."""
  lr = config.learning_rate
  warmup = min(config.warmup_steps, total_steps)
  if config.schedule == "constant" and warmup == 0:
    return lr
  if config.schedule == "constant":
    main = optax.constant_schedule(lr)
  else:
    main = optax.cosine_decay_schedule(lr, max(1, total_steps - warmup))
  if warmup == 0:
    return main
  return optax.join_schedules([optax.linear_schedule(0.0, lr, warmup), main], [warmup])


def _adam(learning_rate: Any, weight_decay: float, grad_clip: float | None):
  opt = (optax.adamw(learning_rate, weight_decay=weight_decay) if weight_decay
         else optax.adam(learning_rate))
  if grad_clip is not None:
    opt = optax.chain(optax.clip_by_global_norm(grad_clip), opt)
  return opt


def make_optimizer(config: TrainConfig,
                   learning_rate: float | optax.Schedule) -> optax.GradientTransformation:
  """Adam (AdamW with weight decay), optionally after global-norm clipping.

  The learning rate lives in the optimizer state (`opt_state.hyperparams`), so the
  compiled step does not depend on its value, and it is logged from there.
  """
  return optax.inject_hyperparams(_adam, static_args=("weight_decay", "grad_clip"))(
      learning_rate=learning_rate, weight_decay=config.weight_decay,
      grad_clip=config.grad_clip)


def _fresh_state(model: Any, optimizer: optax.GradientTransformation, seed: int,
                 variables: Any, sharding: jax.sharding.Sharding,
                 programs: ProgramCache | None = None) -> TrainState:
  init_rng, rng = jax.random.split(jax.random.PRNGKey(seed))
  if variables is None:
    s = model.image_size
    video = jnp.zeros((1, 1, s, s, 3), jnp.uint8)  # parameter shapes do not depend on B or T
    programs = ProgramCache() if programs is None else programs
    init = programs.get(("init", model_key(model), sharding),
                        lambda: jax.jit(model.init, out_shardings=sharding))
    variables = init({"params": init_rng}, video)
  variables = dict(variables)
  params = variables.pop("params")
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=variables,
                    opt_state=optimizer.init(params), rng=rng)


def init_state(model: Any, optimizer: optax.GradientTransformation, seed: int,
               mesh: jax.sharding.Mesh, variables: Any | None = None,
               programs: ProgramCache | None = None) -> TrainState:
  """A fresh state, replicated on `mesh`; `variables` (e.g. a pre-trained run's) replace init.

  Only the model's init is compiled (it depends on the model alone); the optimizer
  state is made eagerly, so no compiled program depends on the learning rate.
  """
  replicated = parallel.replicated(mesh)
  state = _fresh_state(model, optimizer, seed, variables, replicated, programs)
  return jax.device_put(state, replicated)


def abstract_state(model: Any, optimizer: optax.GradientTransformation,
                   mesh: jax.sharding.Mesh) -> TrainState:
  """Shapes, dtypes and (replicated) shardings of the state, without computing it."""
  sharding = parallel.replicated(mesh)
  shapes = jax.eval_shape(lambda: _fresh_state(model, optimizer, 0, None, sharding))
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes)


def make_train_step(model: Any,
                    optimizer: optax.GradientTransformation) -> Callable[[TrainState, dict], tuple]:
  """(state, batch) -> (state, metrics); loss = PE of the batch (MSE on the 255 scale)."""

  def step(state: TrainState, batch: dict[str, jax.Array]):
    rng = jax.random.fold_in(state.rng, state.step)

    def loss_fn(params):
      pred, updates = model.apply({"params": params, **state.model_state}, batch["video"],
                                  train=True, rngs={"dropout": rng}, mutable=["batch_stats"])
      return evaluate.prediction_error(pred, batch["label"]), updates

    (loss, updates), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    deltas, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, deltas)
    new = state.replace(step=state.step + 1, params=params,
                        model_state={**state.model_state, **updates}, opt_state=opt_state)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(p)) for p in jax.tree.leaves(params)]))
    return new, {"loss": loss, "learning_rate": opt_state.hyperparams["learning_rate"],
                 "grad_norm": optax.global_norm(grads), "params_finite": finite}

  return step


def jit_train_step(step: Callable, state: Any, mesh: jax.sharding.Mesh) -> Callable:
  """The step jitted over `mesh`: batch split on "data", state replicated and donated.

  `state` (a TrainState or its abstract version) gives the state's structure.
  """
  replicated = parallel.replicated(mesh)
  state_sharding = jax.tree.map(lambda _: replicated, state)
  batch_sharding = parallel.batch_sharding(mesh)
  return jax.jit(step, in_shardings=(state_sharding, batch_sharding),
                 out_shardings=(state_sharding, replicated), donate_argnums=0)


def params_sha256(tree: Any) -> str:
  """sha256 over every leaf's path, dtype, shape and bytes, in sorted path order."""
  h = hashlib.sha256()
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  for path, leaf in sorted(leaves, key=lambda kv: jax.tree_util.keystr(kv[0])):
    x = np.ascontiguousarray(parallel.to_host(leaf) if isinstance(leaf, jax.Array) else leaf)
    h.update(f"{jax.tree_util.keystr(path)}:{x.dtype}:{x.shape};".encode())
    h.update(x.tobytes())
  return h.hexdigest()


# TensorBoard event files, written without TensorFlow: TFRecord framing of
# hand-encoded `Event` protos (wall_time=1, step=2, file_version=3, summary=5;
# Summary.value=1; Value.tag=1, Value.simple_value=2).

def _crc32c_table() -> tuple[int, ...]:
  table = []
  for i in range(256):
    c = i
    for _ in range(8):
      c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
    table.append(c)
  return tuple(table)


_CRC32C = _crc32c_table()


def crc32c(data_bytes: bytes) -> int:
  c = 0xFFFFFFFF
  for b in data_bytes:
    c = _CRC32C[(c ^ b) & 0xFF] ^ (c >> 8)
  return c ^ 0xFFFFFFFF


def _masked_crc(data_bytes: bytes) -> int:
  c = crc32c(data_bytes)
  return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
  out = bytearray()
  while True:
    b = n & 0x7F
    n >>= 7
    out.append(b | (0x80 if n else 0))
    if not n:
      return bytes(out)


def _field(number: int, wire: int, payload: bytes) -> bytes:
  key = _varint(number << 3 | wire)
  if wire == 2:
    return key + _varint(len(payload)) + payload
  return key + payload


def _event(wall_time: float, step: int, *, file_version: str | None = None,
           scalars: dict[str, float] | None = None) -> bytes:
  msg = _field(1, 1, struct.pack("<d", wall_time)) + _field(2, 0, _varint(step))
  if file_version is not None:
    msg += _field(3, 2, file_version.encode())
  if scalars:
    values = b"".join(
        _field(1, 2, _field(1, 2, tag.encode()) + _field(2, 5, struct.pack("<f", value)))
        for tag, value in scalars.items())
    msg += _field(5, 2, values)
  return msg


class EventWriter:
  """Appends scalar summaries to a TensorBoard event file in `logdir`."""

  def __init__(self, logdir: str):
    os.makedirs(logdir, exist_ok=True)
    name = f"events.out.tfevents.{time.time():.6f}.{socket.gethostname()}.{os.getpid()}"
    self.path = os.path.join(logdir, name)
    self._f = open(self.path, "ab")  # noqa: SIM115 (closed by close())
    self._write(_event(time.time(), 0, file_version="brain.Event:2"))

  def _write(self, record: bytes) -> None:
    header = struct.pack("<Q", len(record))
    self._f.write(header + struct.pack("<I", _masked_crc(header)) + record
                  + struct.pack("<I", _masked_crc(record)))

  def scalars(self, step: int, values: dict[str, float]) -> None:
    self._write(_event(time.time(), step, scalars=values))
    self._f.flush()

  def close(self) -> None:
    self._f.close()


def prepare_workdir(config: TrainConfig) -> None:
  """Creates the workdir, or checks that it holds this run (refuses another unless overwrite)."""
  path = os.path.join(config.workdir, "config.json")
  if os.path.exists(path):
    try:
      with open(path) as f:
        saved = json.load(f)
    except json.JSONDecodeError as e:
      raise WorkdirMismatchError(f"{path}: not valid JSON ({e}); use --overwrite") from None
    if config.overwrite:
      if jax.process_index() == 0:
        shutil.rmtree(config.workdir)
    else:
      ours = config.identity()
      theirs = saved.get("identity", {})
      diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
      if diff:
        details = "; ".join(f"{k}: workdir has {theirs.get(k)!r}, this run {ours.get(k)!r}"
                            for k in diff)
        raise WorkdirMismatchError(
            f"{config.workdir} holds another run ({details}); use another --workdir, or "
            "--overwrite to delete it and start again")
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("prepare_workdir")
  if jax.process_index() == 0:
    os.makedirs(config.workdir, exist_ok=True)
    fsutil.atomic_write_json(path, {"identity": config.identity(),
                                    "config": dataclasses.asdict(config)})


def checkpoint_manager(directory: str, keep: int) -> ocp.CheckpointManager:
  """Keeps the latest `keep` checkpoints (items "state" and "data") in `directory`."""
  options = ocp.CheckpointManagerOptions(
      preservation_policy=ocp.checkpoint_managers.LatestN(keep),
      enable_async_checkpointing=False,
      cleanup_tmp_directories=True)  # a save cut short by a kill leaves a tmp dir
  return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                               item_names=("state", "data"))


def save_checkpoint(manager: ocp.CheckpointManager, state: TrainState,
                    data_state: data.DataState) -> None:
  """Saves `state` and the input position at the state's step (atomic: tmp dir, rename)."""
  step = int(parallel.to_host(state.step))
  manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             data=ocp.args.JsonSave(data_state.to_json())),
               force=True)


def restore_checkpoint(manager: ocp.CheckpointManager, step: int,
                       target: TrainState) -> tuple[TrainState, data.DataState]:
  """The state at `step`, laid out as `target` says (any device count), and its input position."""
  restored = manager.restore(step, args=ocp.args.Composite(
      state=ocp.args.StandardRestore(target), data=ocp.args.JsonRestore()))
  return restored["state"], data.DataState.from_json(restored["data"])


def _truncate_metrics(path: str, last_step: int) -> None:
  """Drops metric lines after `last_step` (written by a run that was killed later)."""
  if not os.path.exists(path):
    return
  with open(path) as f:
    lines = [line for line in f if line.strip()]
  keep = []
  for line in lines:
    try:
      if json.loads(line)["step"] <= last_step:
        keep.append(line)
    except (json.JSONDecodeError, KeyError):
      break  # a line cut short by a kill: everything after it is gone too
  tmp = f"{path}.tmp"
  with open(tmp, "w") as f:
    f.writelines(keep)
  os.replace(tmp, path)


def _load_init_variables(workdir: str, model: Any) -> Any:
  """Final variables of the run in `workdir`, checked against `model`'s shapes."""
  from vot_jax.models import abstract_variables

  config = evaluate.read_config(workdir)
  other = evaluate.model_from_config(config)
  want = jax.tree.map(lambda x: (x.shape, x.dtype), abstract_variables(model))
  got = jax.tree.map(lambda x: (x.shape, x.dtype), abstract_variables(other))
  if want != got:
    raise ValueError(f"--init-from {workdir}: its model ({config['model']}, "
                     f"{config['preset']}) does not match this one ({model.variant})")
  return evaluate.load_trained(workdir)[1]


class _Progress:
  """tqdm bar over videos (rate = videos/s, with ETA), on process 0 only."""

  def __init__(self, enabled: bool, total: int, initial: int, batch: int):
    self._batch = batch
    self._bar = None
    if enabled and jax.process_index() == 0:
      from tqdm import tqdm

      self._bar = tqdm(total=total * batch, initial=initial * batch, unit="video",
                       unit_scale=False, dynamic_ncols=True, desc="train")

  def update(self, steps: int, loss: float | None = None) -> None:
    if self._bar is not None:
      self._bar.update(steps * self._batch)
      if loss is not None:
        self._bar.set_postfix(loss=f"{loss:.1f}", refresh=False)

  def close(self) -> None:
    if self._bar is not None:
      self._bar.close()


def _finished_result(workdir: str, total_steps: int) -> dict[str, Any] | None:
  """result.json of a run that already finished `total_steps`, else None."""
  try:
    with open(os.path.join(workdir, "result.json")) as f:
      result = json.load(f)
  except (FileNotFoundError, json.JSONDecodeError):
    return None
  return result if result.get("steps") == total_steps else None


def _optimizer_key(config: TrainConfig, schedule: float | optax.Schedule, total_steps: int) -> tuple:
  """What the compiled step's optimizer depends on: a constant learning rate lives in
  the optimizer state, a schedule is compiled in."""
  key = ("adam", config.weight_decay, config.grad_clip)
  if callable(schedule):
    key += (config.schedule, config.learning_rate, config.warmup_steps, total_steps)
  return key


def train(config: TrainConfig, programs: ProgramCache | None = None) -> dict[str, Any]:
  """Trains (or resumes) the run `config` describes; returns result.json's content.

  `programs` shares jitted functions with other runs of this process (a sweep).
  """
  from vot_jax.models import create_model

  mesh = parallel.make_mesh()
  parallel.local_batch_size(config.batch_size, mesh)
  prepare_workdir(config)
  workdir = config.workdir
  primary = jax.process_index() == 0
  programs = ProgramCache() if programs is None else programs

  model = create_model(config.model, config.preset, dtype=config.precision)
  train_source = data.open_split(config.subset, "train", image_size=model.image_size,
                                 data_dir=config.data_dir, manual_dir=config.manual_dir)
  test_source = data.open_split(config.subset, "test", image_size=model.image_size,
                                data_dir=config.data_dir, manual_dir=config.manual_dir)
  num_train = data.num_train_examples(train_source, config.max_train_examples)
  steps_per_epoch = data.steps_per_epoch(num_train, config.batch_size)
  if steps_per_epoch == 0:
    raise ValueError(f"{config.subset}: {num_train} training examples make no batch of "
                     f"{config.batch_size}")
  total_steps = config.epochs * steps_per_epoch

  schedule = learning_rate_schedule(config, total_steps)
  optimizer = make_optimizer(config, schedule)
  manager = checkpoint_manager(os.path.join(workdir, "checkpoints"), config.keep)
  start = manager.latest_step() or 0
  data_state = data.DataState()
  target = abstract_state(model, optimizer, mesh)
  if start == total_steps:
    done = _finished_result(workdir, total_steps)
    if done is not None:
      manager.close()
      return done
  if start:
    state, data_state = restore_checkpoint(manager, start, target)
    expected = data.DataState(start // steps_per_epoch, start % steps_per_epoch)
    if data_state != expected:
      raise ValueError(f"{workdir}: checkpoint {start} is at {data_state}, expected "
                       f"{expected}; was the dataset rebuilt with another size?")
    if start > total_steps:
      raise ValueError(f"{workdir}: checkpoint at step {start} is past this run's "
                       f"{total_steps} steps (epochs={config.epochs})")
  else:
    init_variables = (_load_init_variables(config.init_from, model) if config.init_from
                      else None)
    state = init_state(model, optimizer, config.seed, mesh, init_variables, programs)
    del init_variables

  metrics_path = os.path.join(workdir, "metrics.jsonl")
  writer = None
  if primary:
    _truncate_metrics(metrics_path, start)
    writer = EventWriter(os.path.join(workdir, "tensorboard"))
  step_fn = programs.get(
      ("step", model_key(model), _optimizer_key(config, schedule, total_steps), mesh),
      lambda: jit_train_step(make_train_step(model, optimizer), target, mesh))

  progress = _Progress(config.progress, total_steps, start, config.batch_size)
  pending: list[tuple[int, dict[str, jax.Array]]] = []
  last_log = (start, time.time())
  checkpointed = start if start else None

  def flush() -> None:
    """Checks every loss since the last flush and logs the latest one."""
    nonlocal last_log
    if not pending:
      return
    for s, m in pending:
      loss = float(parallel.to_host(m["loss"]))
      bad = (f"loss is {loss}" if not math.isfinite(loss) else
             None if parallel.to_host(m["params_finite"]) else
             "the update made parameters non-finite")
      if bad:
        last = ("no checkpoint was saved" if checkpointed is None else
                f"the last good checkpoint is step {checkpointed} in "
                f"{os.path.join(workdir, 'checkpoints')} (nothing later was saved)")
        raise NonFiniteLossError(
            f"{bad} at step {s}: training stopped; {last}. Lower --lr or set --grad-clip, "
            "then rerun with --overwrite or another --workdir")
    s, m = pending[-1]
    now = time.time()
    m = {k: float(parallel.to_host(v)) for k, v in m.items() if k != "params_finite"}
    record = {"step": s, **m,
              "examples_per_sec": (s - last_log[0]) * config.batch_size / (now - last_log[1]),
              "wall_time": now}
    last_log = (s, now)
    pending.clear()
    if primary:
      with open(metrics_path, "a") as f:
        f.write(json.dumps(record) + "\n")
      writer.scalars(s, {k: record[k] for k in
                         ("loss", "learning_rate", "examples_per_sec", "grad_norm")})
    progress.update(0, record["loss"])

  try:
    try:
      if start < total_steps:
        batches = data.train_batches(
            train_source, global_batch=config.batch_size, epochs=config.epochs,
            seed=config.seed, start=data_state, max_examples=config.max_train_examples,
            workers=config.workers, process_index=jax.process_index(),
            process_count=jax.process_count())
        try:
          for step in range(start + 1, total_steps + 1):
            state, metrics = step_fn(state, parallel.to_global(next(batches), mesh))
            pending.append((step, metrics))
            progress.update(1)
            end_of_epoch = step % steps_per_epoch == 0
            if step % config.log_every == 0 or end_of_epoch:
              flush()
            if step % config.checkpoint_every == 0 or end_of_epoch:
              flush()  # never save a state that came from a non-finite loss
              save_checkpoint(manager, state,
                              data.DataState(step // steps_per_epoch, step % steps_per_epoch))
              checkpointed = step
          flush()
        finally:
          batches.close()
      manager.wait_until_finished()
    finally:
      progress.close()
      manager.close()
    return _finish(config, model, state, test_source, mesh, num_train, writer, programs)
  finally:
    if writer is not None:
      writer.close()


def _finish(config: TrainConfig, model: Any, state: TrainState, test_source: Any,
            mesh: jax.sharding.Mesh, num_train: int, writer: EventWriter | None,
            programs: ProgramCache) -> dict:
  """Saves the final variables, evaluates on the test split, writes result.json."""
  workdir = config.workdir
  variables = state.variables()
  with ocp.StandardCheckpointer() as ckpt:
    ckpt.save(os.path.abspath(os.path.join(workdir, evaluate.VARIABLES_DIR)), variables,
              force=True)
  eval_batch = config.eval_batch_size or evaluate.eval_batch_size(config.batch_size, mesh)
  ev = evaluate.evaluate(model, variables, test_source, eval_batch, mesh,
                         workers=config.workers, progress=config.progress, programs=programs)
  evaluate.save_evaluation(ev, os.path.join(workdir, "eval"), config.subset,
                           {"subset": config.subset, "trained_on": config.subset,
                            "model": config.model, "preset": config.preset})
  result = {"pe": ev["pe"], "num_test_videos": ev["num_videos"], "subset": config.subset,
            "model": config.model, "preset": config.preset, "steps": int(parallel.to_host(state.step)),
            "epochs": config.epochs, "num_train_examples": num_train,
            "devices": jax.device_count(), "processes": jax.process_count(),
            "platform": jax.devices()[0].platform,
            "params_sha256": params_sha256(state.params),
            "variables_sha256": params_sha256(variables)}
  if writer is not None:
    writer.scalars(result["steps"], {"test/pe": result["pe"]})
  if jax.process_index() == 0:
    fsutil.atomic_write_json(os.path.join(workdir, "result.json"), result)
  return result


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m vot_jax.train",
      description="Train one VOT model on one CloudGripper-Push sub-dataset. Rerunning the same "
      "command resumes from the workdir's last checkpoint.",
      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--model", choices=MODELS, required=True)
  p.add_argument("--preset", choices=PRESETS, default="paper",
                 help="paper: the paper's sizes (224 px); tiny: <1M parameters, 64 px")
  p.add_argument("--subset", required=True, help="sub-dataset, e.g. ball_single")
  p.add_argument("--workdir", required=True, help="where checkpoints, logs and results go")
  p.add_argument("--data-dir", default=data.default_data_dir(), help="prepared datasets")
  p.add_argument("--manual-dir", default=None,
                 help="raw recordings; missing prepared data is built from them")
  p.add_argument("--epochs", type=int, default=100)
  p.add_argument("--batch-size", type=int, default=4, help="global batch, all devices")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--lr", type=float, default=None,
                 help="learning rate (default: 1e-4 for the MaxViT variants, 1e-5 for swin)")
  p.add_argument("--schedule", choices=SCHEDULES, default="constant")
  p.add_argument("--warmup-steps", type=int, default=0, help="linear warm-up from 0")
  p.add_argument("--weight-decay", type=float, default=0.0, help="> 0 selects AdamW")
  p.add_argument("--grad-clip", type=float, default=None, help="clip gradients' global norm")
  p.add_argument("--precision", choices=PRECISIONS, default="float32",
                 help="compute dtype; parameters and optimizer state stay float32")
  p.add_argument("--max-train-examples", type=int, default=None,
                 help="use the first N training examples (record order)")
  p.add_argument("--init-from", default=None,
                 help="workdir of a finished run whose final variables start this one")
  p.add_argument("--checkpoint-every", type=int, default=500,
                 help="steps between checkpoints (one is also saved at each epoch end)")
  p.add_argument("--keep", type=int, default=3, help="checkpoints kept")
  p.add_argument("--overwrite", action="store_true",
                 help="delete a workdir that holds another run and start again")
  p.add_argument("--workers", type=int, default=0, help="input worker processes (0: in-process)")
  p.add_argument("--log-every", type=int, default=10, help="steps between metric lines")
  p.add_argument("--eval-batch-size", type=int, default=None)
  p.add_argument("--no-progress", dest="progress", action="store_false",
                 help="no progress bar")
  return p


def main(argv: Sequence[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  parallel.initialize_distributed()
  try:
    config = TrainConfig(**vars(args))
    result = train(config)
  except (NonFiniteLossError, WorkdirMismatchError, ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if jax.process_index() == 0:
    print(json.dumps(result, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
