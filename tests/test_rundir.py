"""The run-directory format: config.json round trip, relative paths, identity checks,
old files that say `model`, eval records."""

import json
import shutil

import numpy as np
import pytest

from vot_jax.config import TrainConfig
from vot_jax.rundir import RunDir, WorkdirMismatchError


def _config(workdir, **changes) -> TrainConfig:
  return TrainConfig(**{"workdir": str(workdir), "variant": "swin", "preset": "tiny", **changes})


def test_config_round_trip_with_relative_paths_survives_a_move(tmp_path):
  src, dst = tmp_path / "sweep" / "cells" / "a", tmp_path / "sweep" / "cells" / "b"
  src.mkdir(parents=True)
  run = RunDir(dst)
  run.path.mkdir()
  run.write_config(_config(dst, init_from=str(src)))
  saved = json.loads(run.config_file.read_text())
  assert saved["config"]["init_from"] == "../a" and saved["identity"]["init_from"] == "../a"
  assert "workdir" not in saved["config"]
  read = run.read_config()
  assert read["init_from"] == str(src) and read["workdir"] == str(dst)
  assert read["variant"] == "swin"

  moved = tmp_path / "elsewhere"
  shutil.move(tmp_path / "sweep", moved)
  here = RunDir(moved / "cells" / "b")
  here.check_identity(_config(here.path, init_from=str(moved / "cells" / "a")))  # same run
  with pytest.raises(WorkdirMismatchError, match=r"init_from: workdir has '\.\./a'"):
    here.check_identity(_config(here.path, init_from=str(tmp_path / "other")))


def test_identity_mismatch_names_the_fields(tmp_path):
  run = RunDir(tmp_path)
  run.check_identity(_config(tmp_path))  # no config.json yet: anything goes
  run.write_config(_config(tmp_path))
  run.check_identity(_config(tmp_path, epochs=7, workers=3))  # operational changes only
  with pytest.raises(WorkdirMismatchError, match=r"lr: workdir has 1e-05, this run 0\.001"):
    run.check_identity(_config(tmp_path, lr=1e-3))
  run.config_file.write_text("{torn")
  with pytest.raises(WorkdirMismatchError, match=r"not valid JSON.*--overwrite"):
    run.check_identity(_config(tmp_path))


def test_old_config_that_says_model_still_reads_and_resumes(tmp_path):
  ours = _config(tmp_path)
  identity = {("model" if k == "variant" else k): v for k, v in ours.identity().items()}
  config = {"model": "swin", "preset": "tiny", "precision": "float32",
            "subset": "ball_single", "batch_size": 4, "workdir": "/old/absolute/path"}
  (tmp_path / "config.json").write_text(json.dumps({"identity": identity, "config": config}))
  run = RunDir(tmp_path)
  assert run.read_config()["variant"] == "swin"
  assert run.read_config()["workdir"] == str(tmp_path)  # where it is, not where it was
  run.check_identity(ours)
  with pytest.raises(WorkdirMismatchError, match="variant: workdir has 'swin'"):
    run.check_identity(_config(tmp_path, variant="maxvit"))


def test_missing_or_foreign_config_is_a_clear_error(tmp_path):
  run = RunDir(tmp_path)
  with pytest.raises(FileNotFoundError, match=r"config\.json: no such file"):
    run.read_config()
  run.config_file.write_text(json.dumps({"model": "swin"}))
  with pytest.raises(ValueError, match=r"not a vot_jax\.train config \(missing variant"):
    run.read_config()


def test_results_and_eval_records(tmp_path):
  run = RunDir(tmp_path)
  assert run.read_result() is None and not run.finished()
  run.result_file.write_text('{"steps": 8')  # cut short by a kill: not finished
  assert run.read_result() is None
  run.write_result({"steps": 8})
  assert run.read_result() == {"steps": 8}
  assert not run.finished()  # no final variables yet
  run.variables_dir.mkdir()
  assert run.finished()
  assert run.read_eval("ball_double") is None
  arrays = {"pred": np.zeros((2, 12, 16), np.float32), "id": np.asarray(["a", "b"])}
  run.write_eval("ball_double", {"pe": 1.0}, arrays)
  assert run.read_eval("ball_double") == {"pe": 1.0}
  back = run.load_eval_arrays("ball_double")
  assert list(back["id"]) == ["a", "b"] and back["pred"].shape == (2, 12, 16)
  assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["ball_double.json",
                                                                    "ball_double.npz"]
