"""Sweep specs: YAML validated once at the edge, expanded into a graph of cells.

A spec names the data, the models, the training defaults, the experiments
(train groups and the evaluations they feed) and the reports. `load_spec`
checks every key and value and raises `SpecError` naming the bad key and what
is allowed; `plan` turns a valid spec into train and eval cells. Both are pure:
nothing here touches devices or files other than the spec itself.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from tfds_cloudgripper.subsets import SUBSET_NAMES
from vot_jax import config as config_lib
from vot_jax import report as report_lib
from vot_jax.config import DEFAULT_LR, PRESETS, VARIANTS

REPORTS = ("table1", "table2", "fig5")


class SpecError(ValueError):
  """A sweep spec that cannot run; the message names the key and the fix."""


@dataclasses.dataclass(frozen=True)
class SimulateSpec:
  subsets: tuple[str, ...]
  train: int
  test: int
  seed: int
  top_size: tuple[int, int]  # (width, height)
  bottom_size: tuple[int, int]
  workers: int


@dataclasses.dataclass(frozen=True)
class DataSpec:
  data_dir: str
  manual_dir: str | None  # real recordings; None when simulated
  simulate: SimulateSpec | None


@dataclasses.dataclass(frozen=True)
class TrainGroup:
  """Train cells for every variant: from scratch on `subsets`, or, when
  `source` is set, fine-tuned from that group's cell on `targets[subset]`
  with each of `sizes[variant]` training examples."""

  name: str
  subsets: tuple[str, ...]
  epochs: int
  source: str | None = None
  targets: Mapping[str, str] | None = None  # source subset -> fine-tune subset
  sizes: Mapping[str, tuple[int, ...]] | None = None  # variant -> set sizes


@dataclasses.dataclass(frozen=True)
class EvalGroup:
  """Evaluations of a train group's cells: `self` (each cell on its own
  subset's test split) and/or explicit (train subset, test subset) pairs."""

  train: str
  self_eval: bool
  pairs: tuple[tuple[str, str], ...]


@dataclasses.dataclass(frozen=True)
class Spec:
  name: str
  data: DataSpec
  variants: Mapping[str, float]  # variant -> learning rate
  preset: str
  training: Mapping[str, Any]  # config.SWEEP_FIELDS -> value, for every train cell
  train_groups: tuple[TrainGroup, ...]
  eval_groups: tuple[EvalGroup, ...]
  reports: tuple[str, ...]
  slurm: Mapping[str, Any]

  @property
  def simulated(self) -> bool:
    return self.data.simulate is not None


@dataclasses.dataclass(frozen=True)
class TrainCell:
  id: str  # "<variant>/<group>/<subset>[_n<size>]", also its workdir under cells/
  variant: str
  group: str
  subset: str  # the subset it trains on
  epochs: int
  lr: float
  source: str | None = None  # id of the cell it is fine-tuned from
  source_subset: str | None = None
  max_train_examples: int | None = None

  @property
  def train_label(self) -> str:
    """What results.jsonl calls the training data."""
    if self.source is None:
      return self.subset
    return f"{self.subset}@{self.max_train_examples} (from {self.source_subset})"


@dataclasses.dataclass(frozen=True)
class EvalCell:
  id: str  # "<train cell id>/on/<test subset>"
  train: str  # train cell id
  test: str  # test subset


@dataclasses.dataclass(frozen=True)
class Plan:
  train: tuple[TrainCell, ...]  # in dependency order: sources before fine-tunes
  evals: tuple[EvalCell, ...]

  def evals_of(self, train_id: str) -> tuple[EvalCell, ...]:
    return tuple(e for e in self.evals if e.train == train_id)

  def root_of(self, cell: TrainCell) -> str:
    """The from-scratch cell at the start of `cell`'s fine-tuning chain."""
    by_id = {c.id: c for c in self.train}
    while cell.source is not None:
      cell = by_id[cell.source]
    return cell.id

  def shard(self, index: int, count: int) -> Plan:
    """A deterministic slice for job arrays. A fine-tune chain stays in one
    shard with its root, so no shard waits on another."""
    if not 0 <= index < count:
      raise ValueError(f"shard {index}/{count}: need 0 <= i < N")

    def owner(root: str) -> int:
      return int(hashlib.sha256(root.encode()).hexdigest(), 16) % count

    roots = sorted({self.root_of(c) for c in self.train})
    # Balance by round-robin over sorted roots; hashing only breaks ties in
    # the order so that adding a group does not reshuffle every shard.
    order = sorted(roots, key=lambda r: (owner(r), r))
    mine = {r for i, r in enumerate(order) if i % count == index}
    train = tuple(c for c in self.train if self.root_of(c) in mine)
    ids = {c.id for c in train}
    return Plan(train, tuple(e for e in self.evals if e.train in ids))

  def only(self, pattern: str) -> Plan:
    """Train cells whose id matches the glob `pattern`, the cells they need,
    and their evaluations."""
    by_id = {c.id: c for c in self.train}
    wanted: set[str] = set()
    for cell in self.train:
      if fnmatch.fnmatchcase(cell.id, pattern):
        while cell is not None and cell.id not in wanted:
          wanted.add(cell.id)
          cell = by_id.get(cell.source) if cell.source else None
    evals = tuple(e for e in self.evals
                  if e.train in wanted and (fnmatch.fnmatchcase(e.train, pattern)
                                            or fnmatch.fnmatchcase(e.id, pattern)))
    return Plan(tuple(c for c in self.train if c.id in wanted), evals)


# --------------------------------------------------------------------------
# Validation


def _require(mapping: Any, where: str) -> dict:
  if not isinstance(mapping, dict):
    raise SpecError(f"{where}: expected a mapping, got {type(mapping).__name__}")
  return mapping


def _check_keys(mapping: dict, where: str, allowed: Sequence[str],
                required: Sequence[str] = ()) -> None:
  for key in mapping:
    if key not in allowed:
      raise SpecError(f"{where}.{key}: unknown key; allowed: {', '.join(allowed)}")
  for key in required:
    if key not in mapping:
      raise SpecError(f"{where}: missing required key {key!r}")


def _int(value: Any, where: str, minimum: int = 0) -> int:
  if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
    raise SpecError(f"{where}: expected an integer >= {minimum}, got {value!r}")
  return value


def _choice(value: Any, where: str, allowed: Sequence[str]) -> str:
  if value not in allowed:
    raise SpecError(f"{where}: {value!r} is not allowed; expected one of: {', '.join(allowed)}")
  return value


def _subsets(value: Any, where: str) -> tuple[str, ...]:
  if value == "all":
    return SUBSET_NAMES
  if isinstance(value, str) or not isinstance(value, list) or not value:
    raise SpecError(f"{where}: expected 'all' or a non-empty list of subset names")
  return tuple(_choice(v, f"{where}[{i}]", SUBSET_NAMES) for i, v in enumerate(value))


def _size(value: Any, where: str) -> tuple[int, int]:
  if not isinstance(value, list) or len(value) != 2:
    raise SpecError(f"{where}: expected [width, height], got {value!r}")
  return (_int(value[0], f"{where}[0]", 8), _int(value[1], f"{where}[1]", 8))


# What each path of a spec's data block points to, for error messages.
PATH_MEANINGS = {
    "data_dir": "the prepared datasets (a TFDS data dir; built there when missing)",
    "manual_dir": "the raw recordings tree (<Object>/<Background>/<session>/robotCR<NN>/"
                  "{Video,Bottom_Video,Position,Test}), e.g. the CloudGripper-Push-1K download",
}
_VARIABLE = re.compile(r"\$(?:\{([^}]*)\}|([A-Za-z_][A-Za-z0-9_]*))")


def expand_path(value: str, where: str, meaning: str) -> Path:
  """`value` with $VARS and ~ expanded. $VARS let one spec serve every user's copy of
  the data; an unset one is an error naming it (os.path.expandvars would leave it in
  the path, which then names a directory that does not exist)."""
  for match in _VARIABLE.finditer(value):
    name = match.group(1) if match.group(1) is not None else match.group(2)
    if name not in os.environ:
      raise SpecError(f"{where}: environment variable {name} is not set; set it to {meaning} "
                      f"(e.g. {name}=/path/to/it python -m vot_jax.sweep ...)")
  return Path(os.path.expandvars(value)).expanduser()


def _data(raw: Any, base: Path) -> DataSpec:
  raw = _require(raw, "data")
  _check_keys(raw, "data", ("builder", "data_dir", "manual_dir", "simulate"), ("data_dir",))
  if raw.get("builder", "cloudgripper_push") != "cloudgripper_push":
    raise SpecError(f"data.builder: {raw['builder']!r} is not allowed; expected cloudgripper_push")
  if ("manual_dir" in raw) == ("simulate" in raw):
    raise SpecError("data: give exactly one of manual_dir (real recordings) or simulate")
  simulate = None
  if "simulate" in raw:
    sim = _require(raw["simulate"], "data.simulate")
    _check_keys(sim, "data.simulate",
                ("subsets", "train", "test", "seed", "top_size", "bottom_size", "workers"),
                ("subsets", "train", "test"))
    simulate = SimulateSpec(
        subsets=_subsets(sim["subsets"], "data.simulate.subsets"),
        train=_int(sim["train"], "data.simulate.train", 1),
        test=_int(sim["test"], "data.simulate.test", 1),
        seed=_int(sim.get("seed", 0), "data.simulate.seed"),
        top_size=_size(sim.get("top_size", [1280, 720]), "data.simulate.top_size"),
        bottom_size=_size(sim.get("bottom_size", [640, 480]), "data.simulate.bottom_size"),
        workers=_int(sim.get("workers", 1), "data.simulate.workers", 1))
  def path(key: str) -> str:
    if not isinstance(raw[key], str) or not raw[key]:
      raise SpecError(f"data.{key}: expected a path")
    return str((base / expand_path(raw[key], f"data.{key}", PATH_MEANINGS[key])).resolve())

  return DataSpec(data_dir=path("data_dir"),
                  manual_dir=path("manual_dir") if "manual_dir" in raw else None,
                  simulate=simulate)


def _models(raw: Any) -> tuple[dict[str, float], str]:
  raw = _require(raw, "models")
  _check_keys(raw, "models", ("variants", "preset"), ("variants",))
  preset = _choice(raw.get("preset", "paper"), "models.preset", PRESETS)
  variants_raw = raw["variants"]
  if isinstance(variants_raw, list):
    variants_raw = {v: {} for v in variants_raw}
  variants_raw = _require(variants_raw, "models.variants")
  if not variants_raw:
    raise SpecError("models.variants: name at least one of: " + ", ".join(VARIANTS))
  variants = {}
  for name, options in variants_raw.items():
    where = f"models.variants.{name}"
    _choice(name, "models.variants", VARIANTS)
    options = _require(options or {}, where)
    _check_keys(options, where, ("lr",))
    lr = options.get("lr", DEFAULT_LR[name])
    if isinstance(lr, bool) or not isinstance(lr, int | float) or not 0 < lr < 1:
      raise SpecError(f"{where}.lr: expected a learning rate in (0, 1), got {lr!r}")
    variants[name] = float(lr)
  return variants, preset


def _training(raw: Any) -> dict[str, Any]:
  """The TrainConfig fields a spec may set, each checked by TrainConfig's own rule,
  missing ones at TrainConfig's defaults."""
  raw = _require(raw or {}, "training")
  _check_keys(raw, "training", config_lib.SWEEP_FIELDS)
  training = {}
  for name in config_lib.SWEEP_FIELDS:
    value = raw.get(name, config_lib.default(name))
    error = config_lib.check(name, value)
    if error:
      raise SpecError(f"training.{name}: {error}")
    training[name] = value
  return training


def _train_groups(raw: Any, training: Mapping[str, Any],
                  variants: Sequence[str]) -> tuple[TrainGroup, ...]:
  if not isinstance(raw, list) or not raw:
    raise SpecError("experiments.train: expected a non-empty list of train groups")
  groups: dict[str, TrainGroup] = {}
  for i, item in enumerate(raw):
    where = f"experiments.train[{i}]"
    item = _require(item, where)
    _check_keys(item, where, ("name", "subsets", "epochs", "from", "sizes"), ("name", "subsets"))
    name = item["name"]
    if not isinstance(name, str) or not name.isidentifier():
      raise SpecError(f"{where}.name: expected an identifier, got {name!r}")
    if name in groups:
      raise SpecError(f"{where}.name: {name!r} is defined twice")
    epochs = _int(item.get("epochs", training["epochs"]), f"{where}.epochs", 1)
    if "from" not in item:
      if "sizes" in item:
        raise SpecError(f"{where}.sizes: only a fine-tuning group (with 'from') has sizes")
      groups[name] = TrainGroup(name, _subsets(item["subsets"], f"{where}.subsets"), epochs)
      continue
    source = item["from"]
    # A fine-tune starts from a cell trained from scratch (plan keys sources by subset).
    scratch = [g for g in groups if groups[g].source is None]
    if source not in scratch:
      what = "a fine-tuning group" if source in groups else "not an earlier train group"
      raise SpecError(f"{where}.from: {source!r} is {what}; fine-tune from an earlier group "
                      f"trained from scratch: {', '.join(scratch)}")
    targets = _require(item["subsets"], f"{where}.subsets")
    for src, dst in targets.items():
      if src not in groups[source].subsets:
        raise SpecError(f"{where}.subsets.{src}: group {source!r} does not train on it; "
                        f"allowed: {', '.join(groups[source].subsets)}")
      _choice(dst, f"{where}.subsets.{src}", SUBSET_NAMES)
      # Cell ids name the target and the size, not the source.
      twice = [s for s, d in targets.items() if d == dst]
      if len(twice) > 1:
        raise SpecError(f"{where}.subsets: {twice[0]} and {twice[1]} both fine-tune on {dst}; "
                        "put them in separate groups")
    sizes_raw = _require(item.get("sizes"), f"{where}.sizes")
    sizes = {}
    for variant in variants:
      values = sizes_raw.get(variant, sizes_raw.get("default"))
      if not isinstance(values, list) or not values:
        raise SpecError(f"{where}.sizes.{variant}: expected a list of set sizes "
                        "(or give sizes.default)")
      sizes[variant] = tuple(_int(v, f"{where}.sizes.{variant}", 1) for v in values)
      if len(set(sizes[variant])) != len(values):
        raise SpecError(f"{where}.sizes.{variant}: {values} names a size twice")
    for key in sizes_raw:
      if key != "default":
        _choice(key, f"{where}.sizes", (*variants, "default"))
    groups[name] = TrainGroup(name, tuple(targets), epochs, source, dict(targets), sizes)
  return tuple(groups.values())


def _eval_groups(raw: Any, groups: Mapping[str, TrainGroup]) -> tuple[EvalGroup, ...]:
  if not isinstance(raw, list) or not raw:
    raise SpecError("experiments.eval: expected a non-empty list of evaluations")
  result = []
  for i, item in enumerate(raw):
    where = f"experiments.eval[{i}]"
    item = _require(item, where)
    _check_keys(item, where, ("train", "self", "pairs", "pairs_for"), ("train",))
    train = _choice(item["train"], f"{where}.train", tuple(groups))
    group = groups[train]
    trained_on = tuple(group.targets.values()) if group.targets else group.subsets
    self_eval = item.get("self", False)
    if not isinstance(self_eval, bool):
      raise SpecError(f"{where}.self: expected true or false")
    pairs = []
    for j, pair in enumerate(item.get("pairs", [])):
      if not isinstance(pair, list) or len(pair) != 2:
        raise SpecError(f"{where}.pairs[{j}]: expected [train_subset, test_subset]")
      pairs.append((_choice(pair[0], f"{where}.pairs[{j}][0]", trained_on),
                    _choice(pair[1], f"{where}.pairs[{j}][1]", SUBSET_NAMES)))
    pairs_for = item.get("pairs_for", [])
    if not isinstance(pairs_for, list):
      raise SpecError(f"{where}.pairs_for: expected a list of reports, e.g. [table1, table2]")
    finetunes = {src: dst for g in groups.values() if g.source == train
                 for src, dst in g.targets.items()}
    for j, name in enumerate(pairs_for):
      name = _choice(name, f"{where}.pairs_for[{j}]", REPORTS)
      needed = report_lib.cross_pairs(name, finetunes)
      if not needed:
        raise SpecError(f"{where}.pairs_for[{j}]: {name} needs a train group fine-tuned "
                        f"from '{train}'")
      untrained = sorted({src for src, _ in needed} - set(trained_on))
      if untrained:
        raise SpecError(f"{where}.pairs_for[{j}]: {name} needs models trained on "
                        f"{', '.join(untrained)}, which train group '{train}' does not train")
      pairs += [p for p in needed if p not in pairs]
    if not self_eval and not pairs:
      raise SpecError(f"{where}: nothing to evaluate; set self: true or give pairs")
    result.append(EvalGroup(train, self_eval, tuple(pairs)))
  return tuple(result)


def parse_spec(raw: Any, base: Path = Path(".")) -> Spec:
  """Validates a parsed YAML document; relative paths resolve against `base`."""
  raw = _require(raw, "spec")
  _check_keys(raw, "spec", ("name", "data", "models", "training", "experiments", "reports",
                            "slurm"), ("data", "models", "experiments"))
  data = _data(raw["data"], base)
  variants, preset = _models(raw["models"])
  training = _training(raw.get("training"))
  experiments = _require(raw["experiments"], "experiments")
  _check_keys(experiments, "experiments", ("train", "eval"), ("train", "eval"))
  train_groups = _train_groups(experiments["train"], training, tuple(variants))
  eval_groups = _eval_groups(experiments["eval"], {g.name: g for g in train_groups})
  reports = raw.get("reports", [])
  if not isinstance(reports, list):
    raise SpecError("reports: expected a list")
  reports = tuple(_choice(r, f"reports[{i}]", REPORTS) for i, r in enumerate(reports))
  slurm = _require(raw.get("slurm", {}), "slurm")
  _check_keys(slurm, "slurm", ("partition", "account", "time", "gpus", "cpus", "mem", "setup"))
  name = raw.get("name", "sweep")
  if not isinstance(name, str):
    raise SpecError("name: expected a string")
  if data.simulate is not None:
    needed = {s for g in train_groups for s in g.subsets}
    needed |= {s for g in train_groups for s in (g.targets or {}).values()}
    needed |= {t for g in eval_groups for _, t in g.pairs}
    missing = sorted(needed - set(data.simulate.subsets))
    if missing:
      raise SpecError(f"data.simulate.subsets: the experiments need {', '.join(missing)}; "
                      "add them or use 'all'")
  return Spec(name, data, variants, preset, training, train_groups, eval_groups, reports, slurm)


def load_spec(path: str | Path) -> Spec:
  """Reads and validates a YAML spec file; errors name the file and the key."""
  path = Path(path)
  try:
    raw = yaml.safe_load(path.read_text())
  except OSError as e:
    raise SpecError(f"{path}: cannot read spec: {e.strerror}") from e
  except yaml.YAMLError as e:
    raise SpecError(f"{path}: not valid YAML: {e}") from e
  try:
    return parse_spec(raw, path.resolve().parent)
  except SpecError as e:
    raise SpecError(f"{path}: {e}") from None


# --------------------------------------------------------------------------
# Expansion


def plan(spec: Spec) -> Plan:
  """Every train cell once, sources before their fine-tunes, and every
  evaluation once, in a stable order."""
  cells: dict[tuple[str, str, str], TrainCell] = {}  # (variant, group, subset) -> cell
  train: list[TrainCell] = []
  for group in spec.train_groups:
    for variant, lr in spec.variants.items():
      for subset in group.subsets:
        if group.source is None:
          cell = TrainCell(f"{variant}/{group.name}/{subset}", variant, group.name, subset,
                           group.epochs, lr)
          cells[(variant, group.name, subset)] = cell
          train.append(cell)
          continue
        source = cells[(variant, group.source, subset)]
        target = group.targets[subset]
        for n in group.sizes[variant]:
          cell = TrainCell(f"{variant}/{group.name}/{target}_n{n}", variant, group.name,
                           target, group.epochs, lr, source=source.id, source_subset=subset,
                           max_train_examples=n)
          train.append(cell)
  evals: dict[str, EvalCell] = {}
  for group in spec.eval_groups:
    for cell in train:
      if cell.group != group.train:
        continue
      tests = [cell.subset] if group.self_eval else []
      trained_on = cell.subset
      tests += [test for src, test in group.pairs if src == trained_on]
      for test in tests:
        ident = f"{cell.id}/on/{test}"
        evals.setdefault(ident, EvalCell(ident, cell.id, test))
  return Plan(tuple(train), tuple(evals.values()))
