"""The sweep runner end to end on a small simulated spec: results, report,
resume after kill -9, failed cells, locks, dry run and SLURM scripts.

The sweeps run `python -m vot_jax.sweep` in subprocesses that share one
persistent compilation cache and one data dir, so the recordings are simulated
and built once and only the first sweep pays for compiling.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import run_side_by_side

from vot_jax import spec as spec_lib
from vot_jax import sweep

SPEC = {
  "name": "mini",
  "data": {
    "data_dir": "data",
    "simulate": {
      "subsets": ["ball_single", "ball_double", "ball_quintuple"],
      "train": 8,
      "test": 3,
      "seed": 0,
      "top_size": [64, 36],
      "bottom_size": [160, 120],
    },
  },
  "models": {"preset": "tiny32", "variants": {"maxvit": {"lr": 1e-3}}},
  # Every 8th frame: 7 per video, a quarter of the paper stride's cost per step.
  "training": {"epochs": 1, "batch_size": 4, "checkpoint_every": 1, "frame_stride": 8},
  "experiments": {
    "train": [
      {"name": "scratch", "subsets": ["ball_single", "ball_double"]},
      {
        "name": "finetune",
        "from": "scratch",
        "epochs": 1,
        "subsets": {"ball_single": "ball_quintuple"},
        "sizes": {"default": [4]},
      },
    ],
    "eval": [
      {
        "train": "scratch",
        "self": True,
        "pairs": [["ball_single", "ball_double"], ["ball_single", "ball_quintuple"]],
      },
      {"train": "finetune", "self": True},
    ],
  },
  "reports": ["table1", "table2", "fig5"],
}
RECORD_KEYS = {
  "variant",
  "train",
  "test",
  "pe",
  "num_test_videos",
  "checkpoint",
  "train_seconds",
  "eval_seconds",
  "git_commit",
  "data",
}


@pytest.fixture(scope="module")
def shared(tmp_path_factory, cpu_env):
  """A base dir and the session's subprocess environment (tests/conftest.py)."""
  return {"base": tmp_path_factory.mktemp("sweep"), "env": cpu_env}


def _write_spec(directory: Path, **changes) -> Path:
  raw = json.loads(json.dumps(SPEC))
  raw["data"]["data_dir"] = str(directory.parent / "data")  # shared between tests
  for key, value in changes.items():
    raw[key] = value
  path = directory / "spec.yaml"
  directory.mkdir(parents=True, exist_ok=True)
  path.write_text(yaml.safe_dump(raw))
  return path


def _sweep_args(spec_path: Path, workdir: Path, *extra: str) -> list[str]:
  return [sys.executable, "-m", "vot_jax.sweep", str(spec_path), "--workdir", str(workdir), *extra]


def _sweep(shared, spec_path: Path, workdir: Path, *extra: str) -> subprocess.CompletedProcess:
  return subprocess.run(_sweep_args(spec_path, workdir, *extra), env=shared["env"],
                        capture_output=True, text=True, timeout=900)


def _records(workdir: Path) -> list[dict]:
  return [json.loads(line) for line in (workdir / "results.jsonl").read_text().splitlines()]


def _eval_files(workdir: Path) -> dict[str, str]:
  return {str(p.relative_to(workdir)): p.read_text() for p in (workdir / "evals").rglob("*.json")}


def test_sweep_end_to_end_then_moved_and_rerun_skips_everything(shared):
  spec_path = _write_spec(shared["base"] / "e2e")
  workdir = shared["base"] / "e2e" / "run"
  first = _sweep(shared, spec_path, workdir)
  assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
  records = _records(workdir)
  plan = spec_lib.plan(spec_lib.load_spec(spec_path))
  assert len(records) == len(plan.evals) == 5
  for r in records:
    assert set(r) >= RECORD_KEYS, set(r)
    assert r["data"] == "simulated" and r["pe"] >= 0 and r["num_test_videos"] == 3
  tuned = next(r for r in records if r["finetune_size"])
  assert tuned["train"] == "ball_quintuple@4 (from ball_single)"
  assert tuned["num_train_examples"] == 4
  report = (workdir / "report.md").read_text()
  assert report.startswith("# Sweep `mini`\n\n> **Simulated data.**")
  assert "### Table I" in report and "### Table II" in report and "### Fig. 5" in report
  pe = {(r["train_subset"], r["test"]): r["pe"] for r in records if not r["finetune_size"]}
  own, cross = pe[("ball_double", "ball_double")], pe[("ball_single", "ball_double")]
  assert f"| {pe[('ball_single', 'ball_single')]:.0f}/-- | {own:.0f}/{cross - own:.0f} |" in report
  for plot in ("fig5_finetune.png", "gp_heatmap.png", "predictions_maxvit_ball_single.png"):
    assert (workdir / "plots" / plot).stat().st_size > 1000, plot

  before = _eval_files(workdir)
  metrics = {p.relative_to(workdir): p.read_text() for p in (workdir / "cells").rglob("metrics.jsonl")}
  # Moved as a whole (run dirs and records store relative paths), it finds every cell done.
  moved = Path(shutil.move(workdir, workdir.parent / "moved"))
  second = _sweep(shared, spec_path, moved)
  assert second.returncode == 0, second.stderr[-3000:]
  assert _eval_files(moved) == before  # nothing evaluated again
  assert {p: (moved / p).read_text() for p in metrics} == metrics  # nothing trained again
  assert (moved / "plots" / "predictions_maxvit_ball_single.png").stat().st_size > 1000


def test_kill_9_mid_sweep_loses_nothing_finished(shared):
  spec_path = _write_spec(shared["base"] / "kill")
  workdir = shared["base"] / "kill" / "run"
  log = shared["base"] / "kill" / "sweep.log"
  with log.open("w") as out:  # a file: a pipe nobody reads would block the sweep when full
    proc = subprocess.Popen(_sweep_args(spec_path, workdir), env=shared["env"], stdout=out,
                            stderr=subprocess.STDOUT)
  deadline = time.time() + 600
  while time.time() < deadline and not list((workdir / "evals").rglob("*.json")):
    time.sleep(0.2)
  assert proc.poll() is None, log.read_text()[-3000:]
  os.kill(proc.pid, signal.SIGKILL)
  proc.wait()
  finished = _eval_files(workdir)
  assert finished
  rerun = _sweep(shared, spec_path, workdir)
  assert rerun.returncode == 0, rerun.stderr[-3000:]
  after = _eval_files(workdir)
  assert {k: after[k] for k in finished} == finished  # finished cells were not recomputed
  assert len(_records(workdir)) == 5


def test_failed_cell_is_recorded_and_the_rest_goes_on(shared):
  # 100 fine-tuning examples from a split of 8: that cell fails, the others finish.
  raw = json.loads(json.dumps(SPEC["experiments"]))
  raw["train"][1]["sizes"] = {"default": [4, 100]}
  spec_path = _write_spec(shared["base"] / "fail", experiments=raw)
  workdir = shared["base"] / "fail" / "run"
  result = _sweep(shared, spec_path, workdir)
  assert result.returncode == 1
  assert "1 cell(s) failed" in result.stderr
  failure = json.loads(
    (workdir / "failed" / "maxvit/finetune/ball_quintuple_n100.json").read_text()
  )
  assert "max_train_examples=100" in failure["error"]
  assert len(_records(workdir)) == 5  # every evaluation that did not need the failed cell


def test_dry_run_plan_and_slurm_script(shared, tmp_path, monkeypatch):
  spec_path = Path(__file__).resolve().parents[1] / "sweeps" / "zero_shot.yaml"
  monkeypatch.setenv("CLOUDGRIPPER_MANUAL_DIR", str(tmp_path / "raw"))
  out = subprocess.run(
    [
      sys.executable,
      "-m",
      "vot_jax.sweep",
      str(spec_path),
      "--dry-run",
      "--only",
      "maxvit/scratch/cube_*",
      "--workdir",
      str(tmp_path),
    ],
    env=dict(shared["env"], CLOUDGRIPPER_MANUAL_DIR=str(tmp_path / "raw")),
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert out.returncode == 0, out.stderr[-3000:]
  lines = out.stdout.splitlines()
  # 4 self-evaluations, 3 Table I zero-shots and cube -> icosahedron of Table II.
  assert lines[0].startswith("sweep zero_shot: 4 train cells, 8 evaluations")
  assert sum(line.startswith("train maxvit/scratch/cube_") for line in lines) == 4
  assert "PFLOP" in lines[2] and lines[-1].startswith("total ")

  script = tmp_path / "array.sbatch"
  assert (
    sweep.main(
      [
        str(spec_path),
        "--emit-slurm",
        str(script),
        "--shards",
        "6",
        "--workdir",
        str(tmp_path / "w"),
      ]
    )
    == 0
  )
  text = script.read_text()
  assert "#SBATCH --array=0-5" in text and "#SBATCH --gpus-per-node=8" in text
  assert "--shard ${SLURM_ARRAY_TASK_ID}/6" in text


def test_dry_run_refuses_an_unset_variable(tmp_path, capsys, monkeypatch):
  monkeypatch.delenv("ANY_UNSET", raising=False)
  raw = json.loads(json.dumps(SPEC))
  raw["data"] = {"data_dir": "${ANY_UNSET}/tfds", "manual_dir": "raw"}
  path = tmp_path / "unset.yaml"
  path.write_text(yaml.safe_dump(raw))
  assert sweep.main([str(path), "--dry-run"]) == 2
  err = capsys.readouterr().err
  assert "data.data_dir: environment variable ANY_UNSET is not set" in err
  assert "set it to the prepared datasets" in err


def test_bad_spec_exits_2_naming_the_key(tmp_path, capsys):
  path = tmp_path / "bad.yaml"
  raw = json.loads(json.dumps(SPEC))
  raw["training"]["epochz"] = 1
  path.write_text(yaml.safe_dump(raw))
  assert sweep.main([str(path)]) == 2
  assert "training.epochz: unknown key" in capsys.readouterr().err


def test_two_processes_share_a_sweep_without_running_a_cell_twice(shared):
  spec_path = _write_spec(shared["base"] / "pair")
  workdir = shared["base"] / "pair" / "run"
  both = run_side_by_side([(_sweep_args(spec_path, workdir), shared["env"])] * 2)
  assert [p.returncode for p in both] == [0, 0], [p.stderr[-2000:] for p in both]
  timings = list((workdir / "cells").rglob("sweep_timing.json"))
  assert len(timings) == 3
  for path in timings:
    assert len(json.loads(path.read_text())["runs"]) == 1, path  # trained by one process
  records = _records(workdir)
  assert len(records) == 5 and len({r["eval_id"] for r in records}) == 5


# --------------------------------------------------------------------------
# Cell identities: an edited spec recomputes what changed; a moved started cell resumes.

# Two groups from scratch and a fine-tune of one of them, on SPEC's recordings.
SPEC2 = {
  **SPEC,
  "name": "mini2",
  "experiments": {
    "train": [
      {"name": "scratch", "subsets": ["ball_single"]},
      {"name": "other", "subsets": ["ball_double"]},
      {
        "name": "finetune",
        "from": "scratch",
        "epochs": 2,
        "subsets": {"ball_single": "ball_quintuple"},
        "sizes": {"default": [4]},
      },
    ],
    "eval": [
      {"train": "scratch", "self": True, "pairs": [["ball_single", "ball_quintuple"]]},
      {"train": "other", "self": True},
      {"train": "finetune", "self": True},
    ],
  },
}
TUNED = "maxvit/finetune/ball_quintuple_n4"


@pytest.fixture(scope="module")
def finished2(shared):
  """(spec path, workdir) of a finished SPEC2 sweep; tests copy the workdir."""
  spec_path = _write_spec(shared["base"] / "two", experiments=SPEC2["experiments"], name="mini2")
  workdir = shared["base"] / "two" / "run"
  result = _sweep(shared, spec_path, workdir)
  assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
  assert len(_records(workdir)) == 4
  return spec_path, workdir


def _cell_files(workdir: Path) -> dict[str, str]:
  """Each cell's metric lines (their wall times say when each step ran) and result."""
  return {str(p.relative_to(workdir)): p.read_text() for pattern in ("metrics.jsonl", "result.json")
          for p in (workdir / "cells").rglob(pattern)}


def _by_cell(files: dict[str, str], cell: str) -> dict[str, str]:
  return {k: v for k, v in files.items() if k.startswith(f"cells/{cell}/")}


def test_an_edited_setting_recomputes_its_cells_and_keeps_the_rest(shared, finished2, tmp_path):
  spec_path, original = finished2
  workdir = tmp_path / "run"
  shutil.copytree(original, workdir)
  before, records_before = _cell_files(workdir), {r["eval_id"]: r for r in _records(workdir)}
  raw = yaml.safe_load(spec_path.read_text())
  raw["experiments"]["train"][0]["epochs"] = 2  # scratch: 1 -> 2 epochs
  edited = tmp_path / "spec.yaml"
  edited.write_text(yaml.safe_dump(raw))

  rerun = _sweep(shared, edited, workdir)
  assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
  assert ("cell maxvit/scratch/ball_single: the spec changed what it computes (epochs: 1 -> 2)"
          in rerun.stdout + rerun.stderr)
  after = _cell_files(workdir)
  # Kept: the other group's cell and its evaluation, byte for byte.
  assert _by_cell(after, "maxvit/other") == _by_cell(before, "maxvit/other") != {}
  records = {r["eval_id"]: r for r in _records(workdir)}
  other = "maxvit/other/ball_double/on/ball_double"
  assert records[other] == records_before[other]
  # Recomputed: the edited cell and the fine-tune that starts from it, and their evaluations.
  for cell in ("maxvit/scratch/ball_single", TUNED):
    assert _by_cell(after, cell) != _by_cell(before, cell), cell
  scratch = records["maxvit/scratch/ball_single/on/ball_single"]
  assert scratch["steps"] == 4 and records_before[scratch["eval_id"]]["steps"] == 2
  tuned = records[f"{TUNED}/on/ball_quintuple"]
  assert tuned["params_sha256"] != records_before[tuned["eval_id"]]["params_sha256"]
  # results.jsonl and the report hold only what the spec says now.
  assert sorted(records) == sorted(records_before)
  assert all(r["train_key"] != records_before[r["eval_id"]]["train_key"]
             for r in records.values() if r["eval_id"] != other)
  assert f"| {scratch['pe']:.0f}/-- |" in (workdir / "report.md").read_text()

  # Back to the spec as it was: the cells it names now are recomputed, never the edited ones
  # reported under it.
  back = _sweep(shared, spec_path, workdir, "--report-only")
  assert back.returncode == 0, back.stderr[-3000:]
  assert {r["eval_id"] for r in _records(workdir)} == {other}


def test_a_moved_started_fine_tune_resumes(shared, finished2, tmp_path):
  spec_path, original = finished2
  shutil.copytree(original, tmp_path / "old")
  whole = {r["eval_id"]: r for r in _records(tmp_path / "old")}
  # The fine-tune as a kill right after its first checkpoint leaves it: no result, no
  # final variables, no later checkpoint, no evaluation record.
  cell = tmp_path / "old" / "cells" / TUNED
  for path in (cell / "result.json", tmp_path / "old" / "evals" / f"{TUNED}/on/ball_quintuple.json"):
    path.unlink()
  shutil.rmtree(cell / "variables")
  shutil.rmtree(cell / "checkpoints" / "2")
  first_step = (cell / "metrics.jsonl").read_text().splitlines()[0]
  others = {k: v for k, v in _cell_files(tmp_path / "old").items() if TUNED not in k}
  moved = tmp_path / "new"
  os.rename(tmp_path / "old", moved)

  rerun = _sweep(shared, spec_path, moved)
  assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
  assert "computing it again" not in rerun.stdout + rerun.stderr
  cell = moved / "cells" / TUNED
  # Resumed at step 2, not restarted: step 1's line (its wall time) is the one from before.
  lines = (cell / "metrics.jsonl").read_text().splitlines()
  assert lines[0] == first_step
  assert [r["step"] for x in lines if "loss" in (r := json.loads(x))] == [1, 2]
  tuned = {r["eval_id"]: r for r in _records(moved)}[f"{TUNED}/on/ball_quintuple"]
  assert tuned["params_sha256"] == whole[tuned["eval_id"]]["params_sha256"]
  assert {k: v for k, v in _cell_files(moved).items() if TUNED not in k} == others
