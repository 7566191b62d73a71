"""PE and GP, evaluation over whole test splits, and the evaluate CLI on a trained run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import MINI_SIZE, MINI_STRIDE

from vot_jax import data, evaluate, parallel
from vot_jax.rundir import RunDir


@pytest.fixture(scope="module")
def trained(mini, tiny_run, tmp_path_factory):
  """A copy of the shared tiny run on ball_single: these tests write eval records into it."""
  workdir = Path(shutil.copytree(tiny_run[0], tmp_path_factory.mktemp("evaluate") / "run"))
  return {"raw": mini.raw, "data": mini.data, "workdir": workdir, "result": tiny_run[1]}


def test_prediction_error_is_the_reference_formula():
  rng = np.random.default_rng(0)
  pred = rng.normal(0.3, 0.5, (6, 12, 16)).astype(np.float32)
  label = (rng.random((6, 12, 16)) < 0.3).astype(np.float32)
  by_hand = [np.mean((255 * label[i] - 255 * pred[i]) ** 2) for i in range(6)]
  np.testing.assert_allclose(evaluate.per_video_error(pred, label), by_hand, rtol=1e-5)
  np.testing.assert_allclose(evaluate.prediction_error(pred, label), np.mean(by_hand), rtol=1e-5)
  mask = np.array([1, 1, 0, 1, 0, 0], np.float32)
  np.testing.assert_allclose(
    evaluate.prediction_error(pred, label, mask),
    np.mean([by_hand[i] for i in (0, 1, 3)]),
    rtol=1e-5,
  )
  # A perfect prediction scores 0; predicting 0 everywhere scores 255^2 x occupied fraction.
  assert float(evaluate.prediction_error(label, label)) == 0.0
  np.testing.assert_allclose(
    evaluate.prediction_error(jnp.zeros_like(label), label), 255.0**2 * label.mean(), rtol=1e-5
  )


def test_evaluate_cli_matches_the_training_run(trained, capsys):
  w = trained["workdir"]
  argv = ["--workdir", str(w), "--subset", "ball_single", "--data-dir", str(trained["data"])]
  assert evaluate.main(argv) == 0
  line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert line["pe"] == pytest.approx(trained["result"]["pe"], rel=1e-6)
  assert line["num_videos"] == 5 and line["subset"] == "ball_single"
  saved = np.load(w / "eval" / "ball_single.npz")
  assert saved["pred"].shape == saved["label"].shape == (5, 12, 16)
  assert list(saved["id"]) == sorted(saved["id"], key=lambda s: int(s.split("_")[-1][:-4]))
  np.testing.assert_allclose(saved["error"].mean(), line["pe"], rtol=1e-5)


def test_a_run_is_evaluated_on_the_frames_it_trained_on(mini, tmp_path):
  # Trained on frames 0 and 25 of the 50 (records built at that stride by the command);
  # evaluation must read those records, not the mini records that sit beside them.
  result = mini.train_result(tmp_path / "run", "--frame-stride", "25", "--epochs", "1")
  assert RunDir(tmp_path / "run").read_config()["frame_stride"] == 25
  source = data.open_split("ball_single", "test", image_size=MINI_SIZE,
                           data_dir=str(mini.data), frame_stride=25)
  assert np.asarray(source[0]["video"]).shape[0] == 2
  line = evaluate.evaluate_workdir(str(tmp_path / "run"), "ball_single",
                                   data_dir=str(mini.data))
  assert line["pe"] == pytest.approx(result["pe"], rel=1e-6)


def test_every_test_video_counts_once_whatever_the_batch(trained):
  mesh = parallel.make_mesh()
  model, variables, config = evaluate.load_trained(trained["workdir"], mesh)
  assert config["variant"] == "swin" and model.image_size == MINI_SIZE
  source = data.open_split("ball_single", "test", image_size=MINI_SIZE,
                           data_dir=str(trained["data"]), frame_stride=MINI_STRIDE)
  mean = np.zeros((12, 16), np.float32)
  whole = evaluate.evaluate(model, variables, source, 8, mesh, train_mean=mean)  # 5 + 3 padding
  single = evaluate.evaluate(model, variables, source, 1, mesh, train_mean=mean)
  assert whole["num_videos"] == single["num_videos"] == 5
  np.testing.assert_allclose(whole["error"], single["error"], rtol=1e-4)
  np.testing.assert_allclose(whole["pe"], np.mean(single["error"]), rtol=1e-5)
  assert list(whole["id"]) == [source[i]["id"].decode() for i in range(5)]


def test_every_evaluation_scores_the_constants_beside_the_model(trained):
  run = trained["workdir"]
  train = data.open_split("ball_single", "train", image_size=MINI_SIZE,
                          data_dir=str(trained["data"]), frame_stride=MINI_STRIDE)
  test = data.open_split("ball_single", "test", image_size=MINI_SIZE,
                         data_dir=str(trained["data"]), frame_stride=MINI_STRIDE)
  mean = np.mean([train[i]["label"] for i in range(len(train))], axis=0)
  labels = np.stack([test[i]["label"] for i in range(len(test))]).astype(np.float64)
  pe_of = lambda grid: float(np.mean((255 * labels - 255 * grid) ** 2))  # noqa: E731
  np.testing.assert_allclose(np.load(run / "train_label_mean.npy"), mean, rtol=1e-6)
  for record in (trained["result"], json.loads((run / "eval" / "ball_single.json").read_text())):
    assert record["pe_zeros"] == pytest.approx(pe_of(0.0), rel=1e-5)
    assert record["pe_train_mean"] == pytest.approx(pe_of(mean), rel=1e-5)
    assert record["skill"] == pytest.approx(1 - record["pe"] / record["pe_train_mean"])
  assert pe_of(mean) < pe_of(0.0)  # the mean grid is the stronger constant


def test_evaluate_another_subset_builds_its_data(trained, capsys, tmp_path):
  w = trained["workdir"]
  argv = [
    "--workdir",
    str(w),
    "--subset",
    "ball_double",
    "--data-dir",
    str(tmp_path / "data"),  # not the shared one: this test builds into it
    "--manual-dir",
    str(trained["raw"]),
  ]
  assert evaluate.main(argv) == 0
  line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert line["subset"] == "ball_double" and line["trained_on"] == "ball_single"
  assert json.loads((w / "eval" / "ball_double.json").read_text())["pe"] == line["pe"]
  assert all("Double" in i for i in np.load(w / "eval" / "ball_double.npz")["id"])


def test_unfinished_or_missing_workdir_is_a_clear_error(tmp_path, capsys):
  assert evaluate.main(["--workdir", str(tmp_path), "--subset", "ball_single"]) == 2
  assert "config.json: no such file" in capsys.readouterr().err
  (tmp_path / "config.json").write_text(json.dumps({"variant": "swin"}))
  with pytest.raises(ValueError, match=r"not a vot_jax\.train config"):
    evaluate.load_trained(tmp_path)
  config = {
    "variant": "swin",
    "preset": "tiny",
    "precision": "float32",
    "subset": "ball_single",
    "batch_size": 4,
  }
  (tmp_path / "config.json").write_text(json.dumps({"config": config}))
  with pytest.raises(FileNotFoundError, match="has not finished training"):
    evaluate.load_trained(tmp_path)
