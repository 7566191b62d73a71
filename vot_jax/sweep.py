"""`python -m vot_jax.sweep SPEC`: every train/eval cell of a spec, resumable.

The workdir holds one training workdir per train cell (`cells/<cell id>/`, as
`python -m vot_jax.train` makes it), one JSON file per finished evaluation
(`evals/<eval id>.json`) and per failed cell (`failed/<cell id>.json`), and
what is derived from them: `results.jsonl`, `report.md` and `plots/`. Every
file is written atomically and every cell runs under a lock, so several
processes (one machine, or a SLURM array on a shared filesystem) never run a
cell twice, and a killed sweep loses nothing finished: rerun the same command.
Each cell and record carries its identity (`vot_jax.cells`): after an edit of
the spec only the cells it changed are computed again, and only records that
match the spec are reported. Nothing stored holds an absolute path, so a
workdir can be moved.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

import jax

from tfds_cloudgripper.cli import quiet_tfds_notices
from tfds_cloudgripper.progress import Progress
from vot_jax import cells, data, evaluate, fsutil, parallel, report
from vot_jax.config import FRAME_STRIDE
from vot_jax.models import create_model
from vot_jax.programs import ProgramCache
from vot_jax.rundir import RunDir
from vot_jax.spec import EvalCell, Plan, Spec, SpecError, TrainCell, load_spec, plan
from vot_jax.train import train


@dataclasses.dataclass(frozen=True)
class Layout:
  """Where a sweep keeps everything, derived from its workdir and spec."""

  workdir: Path
  manual_dir: Path  # raw recordings (real, or simulated here)
  data_dir: Path  # prepared TFDS records

  @classmethod
  def of(cls, spec: Spec, workdir: Path) -> Layout:
    data_dir = Path(spec.data.data_dir)
    if spec.data.simulate is None:
      return cls(workdir, Path(spec.data.manual_dir), data_dir)
    # Simulated data lives under a name fixed by its settings, so changing
    # them never mixes old and new recordings or records.
    settings = json.dumps(dataclasses.asdict(spec.data.simulate), sort_keys=True)
    root = data_dir / f"simulated-{hashlib.sha256(settings.encode()).hexdigest()[:10]}"
    return cls(workdir, root / "raw", root / "tensorflow_datasets")

  def cell_dir(self, cell: TrainCell | str) -> Path:
    """A train cell's run directory (`rundir.RunDir`); `cell` or its id."""
    return self.workdir / "cells" / (cell if isinstance(cell, str) else cell.id)

  def identity_file(self, cell: TrainCell | str) -> Path:
    """The identity (`vot_jax.cells`) the cell's run directory was made for."""
    return self.cell_dir(cell) / "sweep_cell.json"

  def eval_file(self, cell: EvalCell) -> Path:
    return self.workdir / "evals" / f"{cell.id}.json"

  def failed_file(self, cell_id: str) -> Path:
    return self.workdir / "failed" / f"{cell_id}.json"

  def lock(self, name: str) -> fsutil.FileLock:
    return fsutil.FileLock(self.workdir / "locks" / f"{name.replace('/', '__')}.lock")


@dataclasses.dataclass(frozen=True)
class Identities:
  """The identity (`vot_jax.cells`) of every cell of a spec's plan, and what in a
  workdir matches them: only a matching cell or evaluation is reused or reported."""

  train: dict[str, dict]  # train cell id -> identity
  evals: dict[str, dict]  # eval id -> identity

  @classmethod
  def of(cls, spec: Spec, p: Plan, layout: Layout) -> Identities:
    derived = _derived(spec, layout)
    train = cells.train_identities(spec, p, derived)
    variant = {c.id: c.variant for c in p.train}
    evals = {e.id: cells.eval_identity(cells.key(train[e.train]), variant[e.train], e.test,
                                       derived) for e in p.evals}
    return cls(train, evals)

  def train_key(self, cell_id: str) -> str:
    return cells.key(self.train[cell_id])

  def eval_key(self, eval_id: str) -> str:
    return cells.key(self.evals[eval_id])

  def cell_done(self, layout: Layout, cell_id: str) -> bool:
    """Trained to the end under this identity."""
    saved = fsutil.read_json(layout.identity_file(cell_id))
    return (RunDir(layout.cell_dir(cell_id)).finished() and saved is not None
            and saved.get("key") == self.train_key(cell_id))

  def finished_eval(self, layout: Layout, cell: EvalCell) -> dict | None:
    """The evaluation's record, if one was made for this identity."""
    record = fsutil.read_json(layout.eval_file(cell))
    return record if record is not None and record.get("eval_key") == self.eval_key(cell.id) else None


def _derived(spec: Spec, layout: Layout) -> cells.Derived:
  """What the code derives for a cell (`cells.Derived`): the model's hyperparameters (so
  an edited preset is a new cell) and the name of the records it reads."""
  memo: dict[tuple[str, str], dict] = {}

  def derived(variant: str, subset: str) -> dict:
    if (variant, subset) not in memo:
      model = create_model(variant, spec.preset, dtype=spec.training["precision"])
      settings = {f.name: repr(getattr(model, f.name)) for f in dataclasses.fields(model)
                  if f.name not in ("parent", "name")}
      memo[variant, subset] = {"model": settings, "records": data.records_name(
          subset, image_size=model.image_size, data_dir=str(layout.data_dir),
          frame_stride=spec.training["frame_stride"])}
    return memo[variant, subset]

  return derived


def git_commit() -> str:
  try:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True, cwd=Path(__file__).parent, timeout=10,
                          check=True).stdout.strip()
  except (OSError, subprocess.SubprocessError):
    return "unknown"


# --------------------------------------------------------------------------
# Cost estimate for --dry-run


def _examples(spec: Spec, subset: str, split: str) -> int:
  if spec.data.simulate is not None:
    return spec.data.simulate.train if split == "train" else spec.data.simulate.test
  from tfds_cloudgripper.subsets import get_subset

  s = get_subset(subset)
  return s.paper_train if split == "train" else s.paper_test


def estimate_flops(spec: Spec, p: Plan) -> dict[str, float]:
  """Cell id -> FLOPs, from XLA's cost analysis of one video's forward and
  forward+backward pass at the spec's input size (one analysis per variant)."""
  from vot_jax.models import create_model, flops_per_video

  per_video = {}
  for variant in sorted({c.variant for c in p.train}):
    model = create_model(variant, spec.preset)
    per_video[variant] = flops_per_video(model, model.image_size)
  costs = {}
  for cell in p.train:
    n = cell.max_train_examples or _examples(spec, cell.subset, "train")
    costs[cell.id] = per_video[cell.variant]["train"] * n * cell.epochs
  by_id = {c.id: c for c in p.train}
  for e in p.evals:
    costs[e.id] = per_video[by_id[e.train].variant]["forward"] * _examples(spec, e.test, "test")
  return costs


def format_plan(spec: Spec, p: Plan, layout: Layout, ids: Identities,
                costs: dict[str, float] | None, assume_tflops: float) -> str:
  done = {e.id for e in p.evals if ids.finished_eval(layout, e) is not None}
  lines = [f"sweep {spec.name}: {len(p.train)} train cells, {len(p.evals)} evaluations "
           f"({len(done)} done), workdir {layout.workdir}",
           f"data: {'simulated' if spec.simulated else 'real'} recordings in {layout.manual_dir}"]

  def cost(ident: str) -> str:
    if costs is None:
      return ""
    flops = costs[ident]
    return f"  {flops / 1e15:10.3f} PFLOP  ~{flops / (assume_tflops * 1e12) / 3600:8.2f} h"

  for cell in p.train:
    source = f"  (from {cell.source}, {cell.max_train_examples} examples)" if cell.source else ""
    lines.append(f"train {cell.id}  {cell.epochs} epochs, lr {cell.lr:g}{source}{cost(cell.id)}")
    for e in p.evals_of(cell.id):
      mark = "done" if e.id in done else "todo"
      lines.append(f"  eval [{mark}] on {e.test}{cost(e.id)}")
  if costs is not None:
    total = sum(costs.values())
    lines.append(f"total {total / 1e15:.3f} PFLOP, ~{total / (assume_tflops * 1e12) / 3600:.1f} h "
                 f"at a sustained {assume_tflops:g} TFLOP/s (--assume-tflops)")
  return "\n".join(lines)


# --------------------------------------------------------------------------
# SLURM


def slurm_script(spec_path: Path, spec: Spec, shards: int, workdir: Path) -> str:
  """An sbatch array script: task i runs shard i/N of the spec."""
  s = spec.slurm
  header = [f"#SBATCH --job-name=vot-{spec.name}", f"#SBATCH --array=0-{shards - 1}",
            f"#SBATCH --output={workdir}/slurm/%A_%a.out",
            "#SBATCH --nodes=1", "#SBATCH --ntasks-per-node=1"]
  for key, flag in (("partition", "--partition"), ("account", "--account"), ("time", "--time"),
                    ("cpus", "--cpus-per-task"), ("mem", "--mem")):
    if key in s:
      header.append(f"#SBATCH {flag}={s[key]}")
  if "gpus" in s:
    header.append(f"#SBATCH --gpus-per-node={s['gpus']}")
  setup = s.get("setup", f"source {Path(sys.prefix) / 'bin' / 'activate'}")
  return "\n".join([
      "#!/bin/bash", *header, "", "set -euo pipefail", setup, f"mkdir -p {workdir}/slurm",
      f"python -m vot_jax.sweep {spec_path.resolve()} --workdir {workdir} "
      f"--shard ${{SLURM_ARRAY_TASK_ID}}/{shards}",
      "", f"# When every task is done: python -m vot_jax.sweep {spec_path.resolve()} "
      f"--workdir {workdir} --report-only", ""])


# --------------------------------------------------------------------------
# Running


def prepare_raw(spec: Spec, layout: Layout) -> None:
  """Makes the simulated recordings once (under a lock, marked complete at
  the end, so a killed simulation is redone), or checks the real ones exist."""
  if spec.data.simulate is None:
    if not layout.manual_dir.is_dir():
      raise SpecError(f"data.manual_dir: {layout.manual_dir} is not a directory")
    return
  marker = layout.manual_dir / "simulated.json"
  if marker.exists():
    return
  from tfds_cloudgripper.simulate import simulate_dataset
  from tfds_cloudgripper.subsets import get_subset

  sim = spec.data.simulate
  with layout.lock("simulate").held():
    if marker.exists():
      return
    print(f"simulating {len(sim.subsets)} subsets x ({sim.train} train + {sim.test} test) "
          f"recordings into {layout.manual_dir}", flush=True)
    simulate_dataset(layout.manual_dir, [get_subset(s) for s in sim.subsets], sim.train,
                     sim.test, sim.seed, top_size=sim.top_size, bottom_size=sim.bottom_size,
                     workers=sim.workers)
    fsutil.atomic_write_json(marker, dataclasses.asdict(sim))


def rebuild_results(p: Plan, layout: Layout, ids: Identities) -> list[dict]:
  """results.jsonl from every finished evaluation of the whole spec `p` as it stands
  (a record made under other settings is left out), in plan order. Under a lock: two
  processes rebuilding at once could otherwise each write a file missing the other's
  newest result."""
  with layout.lock("results").held():
    records = [r for e in p.evals if (r := ids.finished_eval(layout, e)) is not None]
    fsutil.atomic_write_text(layout.workdir / "results.jsonl",
                             "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
  return records


def write_report(spec: Spec, layout: Layout, records: list[dict]) -> Path:
  """report.md and plots/ from the records."""
  scratch = next((g.name for g in spec.train_groups if g.source is None), "scratch")
  variants = tuple(spec.variants)
  plots_dir = layout.workdir / "plots"
  plots = []
  if "fig5" in spec.reports and (path := report.plot_fig5(records, plots_dir / "fig5_finetune.png")):
    plots.append(path)
  if path := report.plot_gp_heatmap(records, scratch, variants, plots_dir / "gp_heatmap.png"):
    plots.append(path)
  curves: dict[str, dict[str, list]] = {}
  series = {}
  for r in records:
    by_cell = curves.setdefault(r["train_group"], {})
    if r["train_cell"] not in by_cell:
      by_cell[r["train_cell"]] = RunDir(layout.cell_dir(r["train_cell"])).read_curve()
      series[r["train_cell"]] = report.curve_series(r)
  if path := report.plot_learning_curves(curves, series, plots_dir / "learning_curves.png"):
    plots.append(path)
  plots += _prediction_plots(records, layout, plots_dir)
  text = report.report_markdown(records, name=spec.name, group=scratch, variants=variants,
                                reports=spec.reports, simulated=spec.simulated,
                                plots=[p for p in plots if p.name != "fig5_finetune.png"])
  return fsutil.atomic_write_text(layout.workdir / "report.md", text)


def _prediction_plots(records: list[dict], layout: Layout, plots_dir: Path,
                      per_plot: int = 4, max_plots: int = 3) -> list[Path]:
  """Fig. 4-style panels for the first test videos of a few self-evaluations."""
  # A record whose arrays are gone (a cell deleted by hand) has no panel; the tables
  # still show its PE.
  chosen = [r for r in records if r["test"] == r["train_subset"]
            and r.get("finetune_size") is None
            and RunDir(layout.cell_dir(r["train_cell"])).eval_file(r["test"], ".npz").is_file()]
  paths = []
  for r in chosen[:max_plots]:
    saved = RunDir(layout.cell_dir(r["train_cell"])).load_eval_arrays(r["test"])
    # Evaluation runs in record order, so row i of the npz is record i of the split.
    source = data.open_split(r["test"], "test", image_size=r["image_size"],
                             data_dir=str(layout.data_dir),
                             frame_stride=r.get("frame_stride", FRAME_STRIDE),
                             decode_bottom_video=True)
    examples = []
    for i in range(min(per_plot, len(saved["id"]))):
      example = source[i]
      ident = example["id"].decode() if isinstance(example["id"], bytes) else str(example["id"])
      if ident != str(saved["id"][i]):
        raise ValueError(f"{layout.workdir / r['predictions']}: row {i} is {saved['id'][i]}, but the test split's "
                         f"record {i} is {ident}; rerun the evaluation")
      examples.append({"bottom_video": example["bottom_video"], "label": saved["label"][i],
                       "pred": saved["pred"][i], "id": ident})
    name = f"predictions_{r['variant']}_{r['test']}.png"
    paths.append(report.plot_predictions(
        examples, plots_dir / name, title=f"{r['variant']} trained and tested on {r['test']}"))
  return paths


# --------------------------------------------------------------------------
# One cell


def enable_compilation_cache(path: Path) -> None:
  """JAX's persistent compilation cache: cells of the same shapes (and reruns)
  load compiled steps instead of compiling them again. A cache the user chose
  (JAX_COMPILATION_CACHE_DIR) wins. It changes jax.config for the whole
  process, so only entry points (`main`, benchmarks) call it."""
  if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    jax.config.update("jax_compilation_cache_dir", str(path))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _prepared(layout: Layout, subset: str, image_size: int, frame_stride: int) -> None:
  """The sweep's data step before a cell opens a subset: builds its records once, whichever
  process gets there first."""
  with layout.lock(f"data-{subset}-{image_size}-{frame_stride}").held():
    data.build_if_missing(subset, image_size=image_size, data_dir=str(layout.data_dir),
                          manual_dir=str(layout.manual_dir), frame_stride=frame_stride)


def claim_cell(layout: Layout, cell: TrainCell, identity: dict) -> str | None:
  """Makes the cell's run directory one for `identity`. One made under other settings
  (or by a sweep that recorded none) is deleted, with its evaluations' reuse gone with
  it (their records name the old identity); returns a line saying what changed."""
  cell_dir, path = layout.cell_dir(cell), layout.identity_file(cell)
  saved = fsutil.read_json(path)
  if saved is not None and saved.get("key") == cells.key(identity):
    return None
  message = None
  if RunDir(cell_dir).holds_a_run():
    why = (cells.differences(saved.get("identity", {}), identity) if saved is not None
           else "it records no settings (made by an older vot_jax)")
    message = f"cell {cell.id}: the spec changed what it computes ({why}); computing it again"
  if cell_dir.exists():
    shutil.rmtree(cell_dir)
  fsutil.atomic_write_json(path, {"key": cells.key(identity), "identity": identity})
  return message


def run_train_cell(spec: Spec, cell: TrainCell, layout: Layout,
                   programs: ProgramCache) -> float:
  """Trains (or resumes, or finds finished) one claimed cell; returns its train seconds."""
  cell_dir = layout.cell_dir(cell)
  timing_file = cell_dir / "sweep_timing.json"
  timing = fsutil.read_json(timing_file) or {"runs": []}
  if RunDir(cell_dir).finished():
    return sum(run["seconds"] for run in timing["runs"])
  model = create_model(cell.variant, spec.preset)
  _prepared(layout, cell.subset, model.image_size, spec.training["frame_stride"])
  config = cells.train_config(
      spec, cell, workdir=str(cell_dir), data_dir=str(layout.data_dir),
      manual_dir=str(layout.manual_dir),
      init_from=str(layout.cell_dir(cell.source)) if cell.source else None)
  start = time.time()
  train(config, programs)
  # One entry per process that trained this cell; interrupted runs left none.
  timing["runs"].append({"host": socket.gethostname(), "pid": os.getpid(),
                         "seconds": round(time.time() - start, 2)})
  fsutil.atomic_write_json(timing_file, timing)
  return sum(run["seconds"] for run in timing["runs"])


def run_eval_cells(spec: Spec, cell: TrainCell, evals: Sequence[EvalCell], layout: Layout,
                   ids: Identities, train_seconds: float, commit: str, progress: Progress,
                   programs: ProgramCache) -> None:
  """Every pending evaluation of one trained cell, its checkpoint loaded once."""
  if not evals:
    return
  run = RunDir(layout.cell_dir(cell))
  result = run.read_result()
  mesh = parallel.make_mesh()
  model, variables, config = evaluate.load_trained(run.path, mesh, programs)
  train_mean = evaluate.train_label_mean(run, {**config, "data_dir": str(layout.data_dir)},
                                         model.image_size)
  for e in evals:
    start = time.time()
    saved = run.read_eval(e.test)
    if saved is None or e.test != cell.subset:  # training already evaluated its own subset
      _prepared(layout, e.test, model.image_size, spec.training["frame_stride"])
      source = data.open_split(e.test, "test", image_size=model.image_size,
                               data_dir=str(layout.data_dir),
                               frame_stride=spec.training["frame_stride"])
      batch = evaluate.eval_batch_size(spec.training["batch_size"], mesh)
      ev = evaluate.evaluate(model, variables, source, batch, mesh, train_mean=train_mean,
                             workers=spec.training["workers"], programs=programs)
      saved = evaluate.save_evaluation(ev, run, e.test, trained_on=cell.subset,
                                       variant=cell.variant, preset=spec.preset)
    record = {
        "variant": cell.variant, "preset": spec.preset, "train": cell.train_label,
        "train_subset": cell.subset, "train_group": cell.group,
        "finetune_size": cell.max_train_examples, "source_subset": cell.source_subset,
        "test": e.test, "pe": saved["pe"], "pe_zeros": saved["pe_zeros"],
        "pe_train_mean": saved["pe_train_mean"], "skill": saved["skill"],
        "num_test_videos": saved["num_videos"],
        "train_cell": cell.id, "eval_id": e.id,
        # What the result is of (vot_jax.cells): a record of other settings is never reused.
        "train_key": ids.train_key(cell.id), "eval_key": ids.eval_key(e.id),
        # Relative to the sweep's workdir, so the whole tree can be moved.
        "checkpoint": str(run.variables_dir.relative_to(layout.workdir)),
        "predictions": str(run.eval_file(e.test, ".npz").relative_to(layout.workdir)),
        "image_size": model.image_size, "frame_stride": spec.training["frame_stride"],
        "steps": result["steps"],
        "num_train_examples": result["num_train_examples"],
        "params_sha256": result["params_sha256"], "devices": result["devices"],
        "train_seconds": round(train_seconds, 2),
        "eval_seconds": round(time.time() - start, 2), "git_commit": commit,
        "data": "simulated" if spec.simulated else "real",
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    fsutil.atomic_write_json(layout.eval_file(e), record)
    progress.update(1, e.id)


def run(spec: Spec, p: Plan, layout: Layout, full: Plan, *, retry_failed: bool = True) -> int:
  """Runs every cell of `p` (a part of the spec's plan `full`) not yet done,
  then rewrites the results and report of `full`; returns how many failed."""
  layout.workdir.mkdir(parents=True, exist_ok=True)
  commit = git_commit()
  programs = ProgramCache()  # every cell of one model shares its compiled step
  prepare_raw(spec, layout)
  ids = Identities.of(spec, full, layout)
  total = len(p.train) + len(p.evals)
  done = sum(ids.finished_eval(layout, e) is not None for e in p.evals)
  done += sum(ids.cell_done(layout, c.id) for c in p.train)
  progress = Progress(total, initial=done, desc=f"sweep {spec.name}", unit="cell")
  failed: set[str] = set()
  pending = list(p.train)
  while pending:
    deferred = []
    for cell in pending:
      if cell.source in failed:
        failed.add(cell.id)
        _record_failure(layout, cell.id, f"skipped: its source cell {cell.source} failed")
        continue
      evals = [e for e in p.evals_of(cell.id) if ids.finished_eval(layout, e) is None]
      if ids.cell_done(layout, cell.id) and not evals:
        continue
      if cell.source and not ids.cell_done(layout, cell.source):
        deferred.append(cell)  # its source runs in another process right now
        continue
      lock = layout.lock(cell.id)
      if not lock.acquire():
        deferred.append(cell)
        continue
      try:
        if not retry_failed and layout.failed_file(cell.id).exists():
          failed.add(cell.id)
          continue
        if message := claim_cell(layout, cell, ids.train[cell.id]):
          progress.write(message)
        finished = RunDir(layout.cell_dir(cell)).finished()
        seconds = run_train_cell(spec, cell, layout, programs)
        if not finished:
          progress.update(1, cell.id)
        run_eval_cells(spec, cell, evals, layout, ids, seconds, commit, progress, programs)
        layout.failed_file(cell.id).unlink(missing_ok=True)
      except Exception as e:  # one failed cell must not stop the sweep
        failed.add(cell.id)
        _record_failure(layout, cell.id, f"{type(e).__name__}: {e}", traceback.format_exc())
        progress.write(f"cell {cell.id} FAILED: {type(e).__name__}: {e}")
      finally:
        lock.release()
      rebuild_results(full, layout, ids)
    if deferred and len(deferred) == len(pending):
      time.sleep(5)  # every remaining cell is held by another process
    pending = deferred
  progress.close()
  write_report(spec, layout, rebuild_results(full, layout, ids))
  return len(failed)


def _record_failure(layout: Layout, cell_id: str, error: str, trace: str = "") -> None:
  fsutil.atomic_write_json(layout.failed_file(cell_id),
                           {"cell": cell_id, "error": error, "traceback": trace,
                            "time": time.strftime("%Y-%m-%dT%H:%M:%S")})


# --------------------------------------------------------------------------
# CLI


def default_workdir(spec_path: Path, spec: Spec) -> Path:
  """runs/<spec name> beside the folder that holds the spec (sweeps/)."""
  return spec_path.resolve().parent.parent / "runs" / spec.name


def _parse_shard(text: str) -> tuple[int, int]:
  try:
    index, count = (int(x) for x in text.split("/"))
  except ValueError:
    raise argparse.ArgumentTypeError(f"--shard {text!r}: expected i/N, e.g. 0/8") from None
  if not 0 <= index < count:
    raise argparse.ArgumentTypeError(f"--shard {text!r}: need 0 <= i < N")
  return index, count


def main(argv: Sequence[str] | None = None) -> int:
  quiet_tfds_notices()
  parser = argparse.ArgumentParser(prog="python -m vot_jax.sweep", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("spec", type=Path, help="a sweep spec (YAML), e.g. sweeps/zero_shot.yaml")
  parser.add_argument("--workdir", type=Path, help="default: runs/<spec name> beside sweeps/")
  parser.add_argument("--dry-run", action="store_true", help="print the plan and its cost")
  parser.add_argument("--only", metavar="PATTERN",
                      help="glob over cell ids, e.g. 'swin/*' or '*/scratch/ball_*'")
  parser.add_argument("--shard", type=_parse_shard, metavar="i/N",
                      help="run a deterministic slice i of N (SLURM job arrays)")
  parser.add_argument("--emit-slurm", type=Path, metavar="FILE",
                      help="write an sbatch array script for the spec and exit")
  parser.add_argument("--shards", type=int, default=8, help="array size for --emit-slurm")
  parser.add_argument("--report-only", action="store_true",
                      help="rebuild results.jsonl, report.md and plots/ from finished cells")
  parser.add_argument("--no-retry-failed", action="store_true",
                      help="leave cells that failed in an earlier run failed")
  parser.add_argument("--assume-tflops", type=float, default=100.0,
                      help="sustained TFLOP/s for the --dry-run time estimate")
  args = parser.parse_args(argv)
  try:
    spec = load_spec(args.spec)
  except SpecError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  workdir = (args.workdir or default_workdir(args.spec, spec)).resolve()
  layout = Layout.of(spec, workdir)
  full = plan(spec)
  p = full
  if args.only:
    p = p.only(args.only)
    if not p.train:
      print(f"error: --only {args.only!r} matches no cell", file=sys.stderr)
      return 2
  if args.shard:
    p = p.shard(*args.shard)
  if args.emit_slurm:
    fsutil.atomic_write_text(args.emit_slurm, slurm_script(args.spec, spec, args.shards, workdir))
    print(f"wrote {args.emit_slurm}: sbatch {args.emit_slurm}")
    return 0
  if args.dry_run:
    costs = estimate_flops(spec, p)
    print(format_plan(spec, p, layout, Identities.of(spec, full, layout), costs,
                      args.assume_tflops))
    return 0
  if args.report_only:
    records = rebuild_results(full, layout, Identities.of(spec, full, layout))
    print(f"wrote {write_report(spec, layout, records)} from {len(records)} evaluations")
    return 0
  workdir.mkdir(parents=True, exist_ok=True)
  enable_compilation_cache(workdir / "jax_cache")
  try:
    failures = run(spec, p, layout, full, retry_failed=not args.no_retry_failed)
  except SpecError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"results: {layout.workdir / 'results.jsonl'}\nreport:  {layout.workdir / 'report.md'}")
  if failures:
    print(f"{failures} cell(s) failed; see {layout.workdir / 'failed'}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
